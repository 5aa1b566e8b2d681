"""numpy <-> sensor_msgs/PointCloud2 (no sensor_msgs_py on PyPI, so packed here).

Written layout (what RViz and PCL read as ``pcl::PointXYZRGB``): fields ``x, y, z`` FLOAT32 at
offsets 0, 4, 8 and ``rgb`` FLOAT32 at offset 12 whose four bytes are the uint32 ``0x00RRGGBB``;
``point_step`` 16, ``row_step = point_step * width``, little-endian. Unorganised clouds have
``height`` 1; organised clouds keep the (H, W) pixel grid with NaN for missing points.
``is_dense`` is True exactly when every point is finite.
"""
from __future__ import annotations

import array

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField

from zipmvs_ros.errors import InputError
from zipmvs_ros.ros.conversions import make_header

POINT_STEP = 16
XYZRGB_DTYPE = np.dtype({"names": ["x", "y", "z", "rgb"], "formats": ["<f4", "<f4", "<f4", "<u4"],
                         "offsets": [0, 4, 8, 12], "itemsize": POINT_STEP})

_FIELD_TYPES = {
    PointField.INT8: "i1", PointField.UINT8: "u1", PointField.INT16: "i2", PointField.UINT16: "u2",
    PointField.INT32: "i4", PointField.UINT32: "u4", PointField.FLOAT32: "f4", PointField.FLOAT64: "f8",
}


class MalformedCloudError(InputError):
    """A PointCloud2's fields, steps and data length do not agree."""


def pack_rgb(rgb: np.ndarray) -> np.ndarray:
    """(..., 3) uint8 RGB -> (...) uint32 ``0x00RRGGBB``."""
    rgb = np.asarray(rgb)
    if rgb.shape[-1:] != (3,) or rgb.dtype != np.uint8:
        raise InputError(f"colours must be (..., 3) uint8 RGB, got {rgb.shape} {rgb.dtype}")
    c = rgb.astype(np.uint32)
    return (c[..., 0] << 16) | (c[..., 1] << 8) | c[..., 2]


def unpack_rgb(rgb_field: np.ndarray) -> np.ndarray:
    """(...) packed rgb field (float32 bit pattern or uint32) -> (..., 3) uint8 RGB."""
    f = np.ascontiguousarray(rgb_field)
    if f.dtype.itemsize != 4 or f.dtype.kind not in "fiu":
        raise InputError(f"packed rgb must be a 4-byte numeric field, got {f.dtype}")
    # Reinterpret the bits in the field's own byte order, then convert to native uint32.
    u = f.view(f.dtype.str[0] + "u4").astype(np.uint32)
    return np.stack([(u >> 16) & 0xFF, (u >> 8) & 0xFF, u & 0xFF], axis=-1).astype(np.uint8)


def xyzrgb_fields() -> list[PointField]:
    """The four PointFields of the written layout."""
    return [
        PointField(name="x", offset=0, datatype=PointField.FLOAT32, count=1),
        PointField(name="y", offset=4, datatype=PointField.FLOAT32, count=1),
        PointField(name="z", offset=8, datatype=PointField.FLOAT32, count=1),
        PointField(name="rgb", offset=12, datatype=PointField.FLOAT32, count=1),
    ]


def points_to_pointcloud2(points: np.ndarray, colors: np.ndarray | None = None, stamp_ns: int = 0,
                          frame_id: str = "", drop_invalid: bool = True) -> PointCloud2:
    """Pack points (and colours) into a PointCloud2.

    Args:
        points: (N, 3) unorganised or (H, W, 3) organised float coordinates in ``frame_id``.
        colors: RGB uint8 of the same leading shape, or None for white.
        stamp_ns: header stamp; use the source image's stamp.
        frame_id: header frame id.
        drop_invalid: for (N, 3) input, drop points with a NaN/Inf coordinate so the cloud is dense.
            Organised clouds always keep every point.

    Returns:
        PointCloud2 in the layout of the module docstring.
    """
    pts = np.asarray(points)
    if pts.ndim not in (2, 3) or pts.shape[-1] != 3:
        raise InputError(f"points must be (N, 3) or (H, W, 3), got shape {pts.shape}")
    if pts.dtype.kind != "f":
        raise InputError(f"points must be a float array, got {pts.dtype}")
    if colors is None:
        packed = np.full(pts.shape[:-1], 0x00FFFFFF, np.uint32)
    else:
        if np.shape(colors)[:-1] != pts.shape[:-1]:
            raise InputError(f"colours {np.shape(colors)} do not match points {pts.shape}")
        packed = pack_rgb(colors)
    finite = np.all(np.isfinite(pts), axis=-1)
    if pts.ndim == 2:
        if drop_invalid:
            pts, packed, finite = pts[finite], packed[finite], finite[finite]
        height, width = 1, pts.shape[0]
    else:
        height, width = pts.shape[:2]
    cloud = np.empty(height * width, XYZRGB_DTYPE)
    flat = pts.reshape(-1, 3).astype(np.float32)
    cloud["x"], cloud["y"], cloud["z"] = flat[:, 0], flat[:, 1], flat[:, 2]
    cloud["rgb"] = packed.reshape(-1)
    msg = PointCloud2(header=make_header(stamp_ns, frame_id), height=height, width=width,
                      fields=xyzrgb_fields(), is_bigendian=False, point_step=POINT_STEP,
                      row_step=POINT_STEP * width, is_dense=bool(np.all(finite)))
    msg.data = array.array("B", cloud.tobytes())
    return msg


def cloud_dtype(msg: PointCloud2) -> np.dtype:
    """Structured dtype of one point of ``msg`` (its fields at their offsets, itemsize point_step)."""
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        base = _FIELD_TYPES.get(int(f.datatype))
        if base is None:
            raise MalformedCloudError(f"field {f.name!r} has unknown PointField datatype {f.datatype}")
        if f.name in names:
            raise MalformedCloudError(f"field {f.name!r} appears twice")
        count = max(int(f.count), 1)
        fmt = np.dtype(order + base) if count == 1 else np.dtype((order + base, (count,)))
        if f.offset + fmt.itemsize > msg.point_step:
            raise MalformedCloudError(
                f"field {f.name!r} (offset {f.offset}, {fmt.itemsize} bytes) overruns point_step {msg.point_step}"
            )
        names.append(f.name)
        formats.append(fmt)
        offsets.append(int(f.offset))
    return np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": int(msg.point_step)})


def pointcloud2_to_array(msg: PointCloud2) -> np.ndarray:
    """Read a PointCloud2 into a flat structured array of ``height * width`` points (row-major).

    Honours field offsets, ``point_step``, ``row_step`` padding and ``is_bigendian``; values keep
    the message's byte order (compare with ``==``; use ``.astype`` for native order).
    """
    h, w, step = int(msg.height), int(msg.width), int(msg.row_step)
    dt = cloud_dtype(msg)
    if step < w * dt.itemsize:
        raise MalformedCloudError(f"row_step {step} < width {w} x point_step {dt.itemsize}")
    buf = np.frombuffer(msg.data, dtype=np.uint8)
    if buf.size < h * step:
        raise MalformedCloudError(f"cloud data has {buf.size} bytes, height {h} x row_step {step} needs {h * step}")
    if h * w == 0:
        return np.empty(0, dt)
    rows = np.ascontiguousarray(buf[: h * step].reshape(h, step)[:, : w * dt.itemsize])
    return rows.view(dt).reshape(h * w)


def pointcloud2_to_xyz_rgb(msg: PointCloud2) -> tuple[np.ndarray, np.ndarray | None]:
    """(N, 3) float32 xyz and (N, 3) uint8 RGB (None without an rgb field) of a PointCloud2."""
    arr = pointcloud2_to_array(msg)
    names = arr.dtype.names or ()
    missing = [n for n in ("x", "y", "z") if n not in names]
    if missing:
        raise MalformedCloudError(f"cloud lacks fields {missing}")
    xyz = np.stack([arr[n].astype(np.float32) for n in ("x", "y", "z")], axis=1)
    return xyz, unpack_rgb(arr["rgb"]) if "rgb" in names else None
