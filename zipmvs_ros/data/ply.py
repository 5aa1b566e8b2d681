"""PLY point-cloud files: a binary little-endian writer and a small reader.

Written files hold one ``vertex`` element with ``x y z`` (float32), optionally ``nx ny nz``
(float32) and ``red green blue`` (uchar), in that order. Writes are atomic: the file is written
to a temporary name in the target directory, flushed to disk and renamed over the target, so a
reader never sees a half-written cloud.

The reader accepts ``binary_little_endian``, ``binary_big_endian`` and ``ascii`` files whose
vertex element has scalar properties; elements before ``vertex`` must have scalar properties
too (they are skipped), elements after it are ignored.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

import numpy as np

from zipmvs_ros.core.atomic_io import atomic_write_bytes
from zipmvs_ros.errors import InputError

LOGGER = logging.getLogger(__name__)

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_FORMATS = {"binary_little_endian": "<", "binary_big_endian": ">", "ascii": None}


@dataclass
class PlyCloud:
    """A point cloud read from a PLY file.

    Attributes:
        xyz: (N, 3) float32 positions.
        rgb: (N, 3) uint8 colours, or None when the file has none.
        normals: (N, 3) float32 normals, or None when the file has none.
    """

    xyz: np.ndarray
    rgb: np.ndarray | None = None
    normals: np.ndarray | None = None


def _check_cloud(xyz: np.ndarray, rgb: np.ndarray | None,
                 normals: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
    pts = np.asarray(xyz)
    if pts.ndim != 2 or pts.shape[1] != 3 or not np.issubdtype(pts.dtype, np.number):
        raise InputError(f"xyz must be a numeric (N, 3) array, got {pts.shape} {pts.dtype}")
    cols = None
    if rgb is not None:
        cols = np.asarray(rgb)
        if cols.shape != pts.shape or cols.dtype != np.uint8:
            raise InputError(f"rgb must be (N, 3) uint8 like xyz {pts.shape}, got {cols.shape} {cols.dtype}")
    nrm = None
    if normals is not None:
        nrm = np.asarray(normals)
        if nrm.shape != pts.shape or not np.issubdtype(nrm.dtype, np.number):
            raise InputError(f"normals must be numeric (N, 3) like xyz {pts.shape}, got {nrm.shape}")
    return pts, cols, nrm


def write_ply(path: str | os.PathLike[str], xyz: np.ndarray, rgb: np.ndarray | None = None,
              normals: np.ndarray | None = None) -> Path:
    """Write a binary little-endian PLY point cloud atomically.

    Args:
        path: target file; its directory must exist.
        xyz: (N, 3) positions (stored as float32).
        rgb: optional (N, 3) uint8 colours.
        normals: optional (N, 3) normals (stored as float32).

    Returns:
        The path written.
    """
    pts, cols, nrm = _check_cloud(xyz, rgb, normals)
    target = Path(path)
    if not target.parent.is_dir():
        raise InputError(f"cannot write {target}: directory {target.parent} does not exist")
    fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if nrm is not None:
        fields += [("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4")]
    if cols is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    table = np.empty(pts.shape[0], dtype=np.dtype(fields))
    table["x"], table["y"], table["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if nrm is not None:
        table["nx"], table["ny"], table["nz"] = nrm[:, 0], nrm[:, 1], nrm[:, 2]
    if cols is not None:
        table["red"], table["green"], table["blue"] = cols[:, 0], cols[:, 1], cols[:, 2]
    type_names = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", "comment written by zipmvs_ros",
              f"element vertex {pts.shape[0]}"]
    header += [f"property {type_names[t]} {name}" for name, t in fields]
    header.append("end_header")
    payload = ("\n".join(header) + "\n").encode("ascii") + table.tobytes()

    atomic_write_bytes(target, payload)
    LOGGER.debug("wrote %d points to %s", pts.shape[0], target)
    return target


@dataclass
class _Element:
    name: str
    count: int
    props: list[tuple[str, str]]  # (name, numpy type code); list properties are rejected
    has_list: bool = False


def _parse_header(fh: BinaryIO) -> tuple[str | None, list[_Element]]:
    """Read the header lines; return the byte-order prefix (None for ascii) and the elements."""
    if fh.readline().strip() != b"ply":
        raise InputError("not a PLY file: missing 'ply' magic line")
    fmt: str | None = "missing"
    elements: list[_Element] = []
    while True:
        raw = fh.readline()
        if not raw:
            raise InputError("PLY header ends without 'end_header'")
        words = raw.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            if len(words) < 2 or words[1] not in _FORMATS:
                raise InputError(f"unsupported PLY format line: {raw!r}")
            fmt = _FORMATS[words[1]]
        elif words[0] == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise InputError(f"malformed PLY element line: {raw!r}")
            elements.append(_Element(words[1], int(words[2]), []))
        elif words[0] == "property":
            if not elements:
                raise InputError("PLY property before any element")
            if len(words) >= 2 and words[1] == "list":
                elements[-1].has_list = True
                continue
            if len(words) != 3 or words[1] not in _PLY_TYPES:
                raise InputError(f"unsupported PLY property line: {raw!r}")
            elements[-1].props.append((words[2], _PLY_TYPES[words[1]]))
        else:
            raise InputError(f"unexpected PLY header line: {raw!r}")
    if fmt == "missing":
        raise InputError("PLY header has no 'format' line")
    return fmt, elements


def _columns(table: np.ndarray, names: tuple[str, str, str]) -> np.ndarray | None:
    fields = table.dtype.names or ()
    present = [n in fields for n in names]
    if not any(present):
        return None
    if not all(present):
        raise InputError(f"PLY vertex has only some of the properties {names}")
    return np.stack([table[n] for n in names], axis=1)


def read_ply(path: str | os.PathLike[str]) -> PlyCloud:
    """Read the vertex positions, colours and normals of a PLY file.

    Args:
        path: PLY file (binary either endianness, or ascii).

    Returns:
        A :class:`PlyCloud`; rgb / normals are None when the file lacks them.
    """
    source = Path(path)
    if not source.is_file():
        raise InputError(f"PLY file {source} does not exist")
    with source.open("rb") as fh:
        order, elements = _parse_header(fh)
        table = None
        for elem in elements:
            if elem.has_list:
                if elem.name == "vertex":
                    raise InputError("PLY vertex element with list properties is not supported")
                raise InputError(f"PLY element '{elem.name}' before vertex has list properties")
            if order is None:
                dtype = np.dtype([(n, t) for n, t in elem.props])
            else:
                dtype = np.dtype([(n, order + t) for n, t in elem.props])
            if elem.name != "vertex":
                if order is None:
                    for _ in range(elem.count):
                        fh.readline()
                else:
                    fh.seek(dtype.itemsize * elem.count, os.SEEK_CUR)
                continue
            if order is None:
                nprop = len(elem.props)
                rows = [fh.readline().decode("ascii", errors="replace").split()[:nprop]
                        for _ in range(elem.count)]
                for i, row in enumerate(rows):
                    if len(row) < nprop:
                        raise InputError(f"PLY ascii vertex {i} has {len(row)} values, expected {nprop}")
                try:
                    text = np.array(rows, dtype=str).reshape(elem.count, nprop)
                    table = np.empty(elem.count, dtype=dtype)
                    for k, (name, code) in enumerate(elem.props):
                        table[name] = text[:, k].astype(np.float64).astype(code)
                except ValueError as exc:
                    raise InputError(f"PLY ascii vertex data of {source} is not numeric: {exc}") from exc
            else:
                data = fh.read(dtype.itemsize * elem.count)
                if len(data) != dtype.itemsize * elem.count:
                    raise InputError(f"PLY file {source} is truncated: vertex data ends early")
                table = np.frombuffer(data, dtype=dtype)
            break
    if table is None:
        raise InputError(f"PLY file {source} has no vertex element")
    xyz = _columns(table, ("x", "y", "z"))
    if xyz is None:
        raise InputError(f"PLY file {source} has no x y z vertex properties")
    rgb = _columns(table, ("red", "green", "blue"))
    if rgb is not None and rgb.dtype != np.uint8:
        raise InputError(f"PLY colours must be uchar, got {rgb.dtype}")
    normals = _columns(table, ("nx", "ny", "nz"))
    return PlyCloud(xyz=xyz.astype(np.float32),
                    rgb=None if rgb is None else np.ascontiguousarray(rgb),
                    normals=None if normals is None else normals.astype(np.float32))
