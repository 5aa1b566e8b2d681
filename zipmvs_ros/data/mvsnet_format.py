"""Read and write the MVSNet / DTU folder layout.

Layout of one scene folder::

    images/00000000.jpg | .png        RGB images (8-digit view id)
    cams/00000000_cam.txt             camera file, see below
    pair.txt                          view selection, see below
    depth_gt/00000000.pfm | .npy      optional ground-truth depth (``depth/`` is accepted too)

Camera file::

    extrinsic
    r11 r12 r13 t1          4x4 cam_T_world (world -> camera), as MVSNet writes it
    ...
    <blank>
    intrinsic
    fx 0 cx                 3x3 K at the image's resolution
    ...
    <blank>
    d_min d_interval [n [d_max]]   or   d_min d_max

Depth-line rule (``read_cam_file``):

* 4 values ``d_min d_interval n d_max``: d_max is used as written.
* 3 values ``d_min d_interval n``: d_max = d_min + (n - 1) * d_interval.
* 2 values ``a b``: if ``b > a`` they are ``d_min d_max`` (PatchmatchNet-style converted sets);
  otherwise ``d_min d_interval`` with MVSNet's 192 planes, d_max = d_min + 191 * d_interval.
  (A real interval is never larger than d_min unless d_max > 192 * d_min, which no MVS set has;
  :func:`write_cam_file` refuses to write such an ambiguous line.)

pair.txt: the number of views, then per view a line with its id and a line
``n id0 score0 id1 score1 ...`` (best sources first).

Ground-truth depth: float32 z-depth at the image's resolution (a map of another size is resized
with nearest neighbour to the image). Values <= 0, NaN or inf are invalid and become NaN in
``Frame.depth_gt``. The writer stores invalid depth as 0 (the MVSNet convention).
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

from zipmvs_ros.core.camera import invert_pose, validate_intrinsics, validate_pose
from zipmvs_ros.errors import InputError
from zipmvs_ros.core.frame import Frame

if TYPE_CHECKING:
    from zipmvs_ros.data.synthetic import SceneSample

LOG = logging.getLogger(__name__)

MVSNET_PLANES: int = 192  #: plane count implied by a two-value ``d_min d_interval`` line
DEPTH_FORMS: tuple[str, ...] = ("min_max", "min_interval", "min_interval_n_max")
IMAGE_EXTS: tuple[str, ...] = (".jpg", ".png", ".jpeg")


@dataclass(frozen=True)
class CamFile:
    """Contents of one ``*_cam.txt``: K (3, 3), cam_T_world (4, 4), and the depth range."""

    K: np.ndarray
    cam_T_world: np.ndarray
    depth_min: float
    depth_max: float


@dataclass(frozen=True)
class MVSNetScene:
    """An MVSNet scene folder, indexed by view id.

    Attributes:
        root: the folder.
        view_ids: ids listed in pair.txt, in file order.
        pairs: view id -> [(source id, score), ...] best first.
    """

    root: Path
    view_ids: list[int]
    pairs: dict[int, list[tuple[int, float]]]

    def image_path(self, view_id: int) -> Path:
        """Path of the image of ``view_id`` (jpg, png or jpeg)."""
        for ext in IMAGE_EXTS:
            p = self.root / "images" / f"{view_id:08d}{ext}"
            if p.exists():
                return p
        raise InputError(f"no image for view {view_id} in {self.root / 'images'} (expected {view_id:08d}.jpg|png)")

    def cam_path(self, view_id: int) -> Path:
        """Path of the camera file of ``view_id``."""
        return self.root / "cams" / f"{view_id:08d}_cam.txt"

    def depth_path(self, view_id: int) -> Path | None:
        """Path of the GT depth of ``view_id`` or None when there is none."""
        for folder in ("depth_gt", "depth"):
            for ext in (".pfm", ".npy"):
                p = self.root / folder / f"{view_id:08d}{ext}"
                if p.exists():
                    return p
        return None


# ------------------------------------------------------------------------------------------------
# PFM
# ------------------------------------------------------------------------------------------------

def read_pfm(path: str | Path) -> np.ndarray:
    """Read a PFM file as float32 (H, W) or (H, W, 3), top row first."""
    path = Path(path)
    with open(path, "rb") as fh:
        header = fh.readline().strip()
        if header not in (b"PF", b"Pf"):
            raise InputError(f"{path}: not a PFM file (header {header[:10]!r}, expected PF or Pf)")
        channels = 3 if header == b"PF" else 1
        dims = fh.readline().decode("ascii", "replace").split()
        while not dims:
            dims = fh.readline().decode("ascii", "replace").split()
        try:
            width, height = int(dims[0]), int(dims[1])
            scale = float(fh.readline().decode("ascii", "replace").strip())
        except (ValueError, IndexError) as exc:
            raise InputError(f"{path}: malformed PFM size/scale lines ({exc})") from exc
        data = np.frombuffer(fh.read(), dtype="<f4" if scale < 0 else ">f4")
    expected = width * height * channels
    if data.size != expected:
        raise InputError(f"{path}: PFM holds {data.size} floats, header says {width}x{height}x{channels}")
    shape = (height, width, 3) if channels == 3 else (height, width)
    return np.flipud(data.reshape(shape)).astype(np.float32)


def write_pfm(path: str | Path, array: np.ndarray) -> None:
    """Write a float (H, W) or (H, W, 3) array as little-endian PFM."""
    a = np.asarray(array, dtype=np.float32)
    if not (a.ndim == 2 or (a.ndim == 3 and a.shape[2] == 3)):
        raise InputError(f"write_pfm needs (H, W) or (H, W, 3), got {a.shape}")
    header = b"PF\n" if a.ndim == 3 else b"Pf\n"
    with open(path, "wb") as fh:
        fh.write(header)
        fh.write(f"{a.shape[1]} {a.shape[0]}\n".encode("ascii"))
        fh.write(b"-1\n")
        fh.write(np.ascontiguousarray(np.flipud(a)).astype("<f4").tobytes())


# ------------------------------------------------------------------------------------------------
# cam files
# ------------------------------------------------------------------------------------------------

def _numbers(path: Path, lineno: int, line: str, count: int | None = None) -> list[float]:
    try:
        vals = [float(x) for x in line.split()]
    except ValueError as exc:
        raise InputError(f"{path}:{lineno}: expected numbers, got {line.strip()!r}") from exc
    if count is not None and len(vals) != count:
        raise InputError(f"{path}:{lineno}: expected {count} numbers, got {len(vals)} in {line.strip()!r}")
    return vals


def parse_depth_line(values: Sequence[float], where: str = "depth line") -> tuple[float, float]:
    """(d_min, d_max) from a cam file's depth values under the rule in the module docstring."""
    v = [float(x) for x in values]
    if len(v) == 4:
        d_min, d_max = v[0], v[3]
    elif len(v) == 3:
        d_min, d_max = v[0], v[0] + (v[2] - 1.0) * v[1]
    elif len(v) == 2:
        d_min, d_max = (v[0], v[1]) if v[1] > v[0] else (v[0], v[0] + (MVSNET_PLANES - 1) * v[1])
    else:
        raise InputError(f"{where}: expected 2, 3 or 4 depth values, got {len(v)}")
    if not (np.isfinite(d_min) and np.isfinite(d_max) and 0.0 < d_min < d_max):
        raise InputError(f"{where}: invalid depth range d_min={d_min}, d_max={d_max} (need 0 < d_min < d_max)")
    return d_min, d_max


def read_cam_file(path: str | Path) -> CamFile:
    """Parse an MVSNet camera file (see the module docstring); errors name the file and line."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise InputError(f"cannot read camera file {path}: {exc}") from exc
    content = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip()]

    def find(word: str) -> int:
        for k, (_, ln) in enumerate(content):
            if ln.strip().lower() == word:
                return k
        raise InputError(f"{path}: no '{word}' line")

    ke = find("extrinsic")
    ki = find("intrinsic")
    if ki < ke + 5:
        raise InputError(f"{path}:{content[ki][0]}: 'intrinsic' must follow the 4 extrinsic rows")
    ext = np.array([_numbers(path, *content[ke + 1 + r], count=4) for r in range(4)])
    if len(content) < ki + 4:
        raise InputError(f"{path}: intrinsic needs 3 rows of 3 numbers, file ends early")
    K = np.array([_numbers(path, *content[ki + 1 + r], count=3) for r in range(3)])
    try:
        K = validate_intrinsics(K)
        cam_T_world = validate_pose(ext, "extrinsic")
    except InputError as exc:
        raise InputError(f"{path}: {exc}") from exc
    if len(content) <= ki + 4:
        raise InputError(f"{path}: missing depth line after the intrinsic matrix")
    lineno, line = content[ki + 4]
    d_min, d_max = parse_depth_line(_numbers(path, lineno, line), where=f"{path}:{lineno}")
    return CamFile(K=K, cam_T_world=cam_T_world, depth_min=d_min, depth_max=d_max)


def format_depth_line(d_min: float, d_max: float, form: str) -> str:
    """The depth line for (d_min, d_max) in ``form`` (one of DEPTH_FORMS)."""
    if not (0.0 < d_min < d_max):
        raise InputError(f"invalid depth range d_min={d_min}, d_max={d_max} (need 0 < d_min < d_max)")
    interval = (d_max - d_min) / (MVSNET_PLANES - 1)
    if form == "min_max":
        return f"{d_min:.9g} {d_max:.9g}"
    if form == "min_interval":
        if interval > d_min:
            raise InputError(f"d_min {d_min:g} with interval {interval:g} would read back as 'd_min d_max'; "
                             "write it as 'min_max' or 'min_interval_n_max'")
        return f"{d_min:.9g} {interval:.9g}"
    if form == "min_interval_n_max":
        return f"{d_min:.9g} {interval:.9g} {MVSNET_PLANES} {d_max:.9g}"
    raise InputError(f"unknown depth-line form {form!r}; use one of {DEPTH_FORMS}")


def write_cam_file(path: str | Path, K: np.ndarray, world_T_cam: np.ndarray, d_min: float, d_max: float,
                   form: str = "min_max") -> None:
    """Write an MVSNet camera file (extrinsic = cam_T_world)."""
    K = validate_intrinsics(K)
    cam_T_world = invert_pose(validate_pose(world_T_cam))
    rows = ["extrinsic"] + [" ".join(f"{x:.12g}" for x in r) for r in cam_T_world] + [""]
    rows += ["intrinsic"] + [" ".join(f"{x:.12g}" for x in r) for r in K] + [""]
    rows.append(format_depth_line(float(d_min), float(d_max), form))
    Path(path).write_text("\n".join(rows) + "\n")


# ------------------------------------------------------------------------------------------------
# pair.txt
# ------------------------------------------------------------------------------------------------

def read_numbered_lines(path: Path, what: str) -> list[tuple[int, str]]:
    """Non-empty lines of a text file with their 1-based line numbers; InputError if unreadable or empty."""
    try:
        lines = [(i + 1, ln) for i, ln in enumerate(path.read_text().splitlines()) if ln.strip()]
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"cannot read {what} {path}: {exc}") from exc
    if not lines:
        raise InputError(f"{path}: empty {what}")
    return lines


def read_pair_file(path: str | Path) -> tuple[list[int], dict[int, list[tuple[int, float]]]]:
    """Parse pair.txt into (view ids in file order, {view id: [(source id, score), ...]})."""
    path = Path(path)
    lines = read_numbered_lines(path, "pair file")
    try:
        n = int(lines[0][1].strip())
    except ValueError as exc:
        raise InputError(f"{path}:{lines[0][0]}: first line must be the number of views") from exc
    if len(lines) < 1 + 2 * n:
        raise InputError(f"{path}: header says {n} views but the file has lines for {(len(lines) - 1) // 2}")
    ids: list[int] = []
    pairs: dict[int, list[tuple[int, float]]] = {}
    for k in range(n):
        ln_id, line_id = lines[1 + 2 * k]
        ln_src, line_src = lines[2 + 2 * k]
        try:
            vid = int(line_id.strip())
        except ValueError as exc:
            raise InputError(f"{path}:{ln_id}: expected a view id, got {line_id.strip()!r}") from exc
        tok = line_src.split()
        try:
            m = int(tok[0])
            srcs = [(int(tok[1 + 2 * j]), float(tok[2 + 2 * j])) for j in range(m)]
        except (ValueError, IndexError) as exc:
            raise InputError(f"{path}:{ln_src}: expected 'n id score ...' with n pairs, "
                             f"got {line_src.strip()!r}") from exc
        if len(tok) != 1 + 2 * m:
            raise InputError(f"{path}:{ln_src}: {len(tok) - 1} values for {m} (id, score) pairs")
        ids.append(vid)
        pairs[vid] = srcs
    return ids, pairs


def write_pair_file(path: str | Path, pairs: dict[int, list[tuple[int, float]]]) -> None:
    """Write pair.txt from {view id: [(source id, score), ...]} (best first)."""
    out = [str(len(pairs))]
    for vid, srcs in pairs.items():
        out.append(str(int(vid)))
        out.append(" ".join([str(len(srcs))] + [f"{int(s)} {float(sc):.4f}" for s, sc in srcs]))
    Path(path).write_text("\n".join(out) + "\n")


def compute_pairs(frames: Sequence[Frame], n_best: int = 10, n_points: int = 600,
                  theta0_deg: float = 5.0, sigma1: float = 1.0, sigma2: float = 10.0,
                  ) -> dict[int, list[tuple[int, float]]]:
    """MVSNet-style view-selection scores from GT depth (or the camera centres if there is none).

    For view i, points sampled from its valid depth are scored against view j by
    ``exp(-(theta - theta0)^2 / (2 sigma^2))`` (sigma1 below theta0, sigma2 above; theta = angle
    between the rays to the two camera centres, degrees), counting only points that project
    inside view j in front of it. Returns {i: [(j, score), ...]} best first, at most n_best.
    """
    centers = [f.world_T_cam[:3, 3] for f in frames]
    rng = np.random.default_rng(0)
    pairs: dict[int, list[tuple[int, float]]] = {}
    for i, fi in enumerate(frames):
        pts: np.ndarray
        if fi.depth_gt is not None and np.isfinite(fi.depth_gt).any():
            d = np.asarray(fi.depth_gt, dtype=np.float64)
            v, u = np.nonzero(np.isfinite(d) & (d > 0))
            pick = rng.choice(u.size, size=min(n_points, u.size), replace=False)
            u, v = u[pick], v[pick]
            z = d[v, u]
            xc = np.stack([(u - fi.K[0, 2]) / fi.K[0, 0] * z, (v - fi.K[1, 2]) / fi.K[1, 1] * z, z], 1)
            pts = xc @ fi.world_T_cam[:3, :3].T + fi.world_T_cam[:3, 3]
        else:
            # No depth: score by the camera axis point at the median distance to the other cameras.
            dist = np.median([np.linalg.norm(centers[i] - c) for j, c in enumerate(centers) if j != i] or [1.0])
            pts = (fi.world_T_cam[:3, 3] + fi.world_T_cam[:3, 2] * 5.0 * dist)[None, :]
        scores = []
        for j, fj in enumerate(frames):
            if j == i:
                continue
            cam = (pts - fj.world_T_cam[:3, 3]) @ fj.world_T_cam[:3, :3]
            zj = cam[:, 2]
            with np.errstate(divide="ignore", invalid="ignore"):
                uj = fj.K[0, 0] * cam[:, 0] / zj + fj.K[0, 2]
                vj = fj.K[1, 1] * cam[:, 1] / zj + fj.K[1, 2]
            h, w = fj.hw
            inside = (zj > 0) & (uj >= -0.5) & (uj <= w - 0.5) & (vj >= -0.5) & (vj <= h - 0.5)
            a = pts[inside] - centers[i]
            b = pts[inside] - centers[j]
            norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
            cosang = np.einsum("ij,ij->i", a, b) / np.maximum(norms, 1e-12)
            theta = np.degrees(np.arccos(np.clip(cosang, -1.0, 1.0)))
            sig = np.where(theta <= theta0_deg, sigma1, sigma2)
            scores.append((j, float(np.sum(np.exp(-((theta - theta0_deg) ** 2) / (2 * sig ** 2))))))
        scores.sort(key=lambda x: -x[1])
        pairs[i] = scores[:n_best]
    return pairs


# ------------------------------------------------------------------------------------------------
# images, depth, frames
# ------------------------------------------------------------------------------------------------

def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as (H, W, 3) uint8 RGB."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise InputError(f"cannot read image {path} (missing or not an image)")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_image(path: str | Path, image: np.ndarray) -> None:
    """Write (H, W, 3) uint8 RGB as jpg (quality 95) or png, chosen by the suffix."""
    import cv2

    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if str(path).lower().endswith((".jpg", ".jpeg")) else []
    if not cv2.imwrite(str(path), cv2.cvtColor(np.asarray(image, dtype=np.uint8), cv2.COLOR_RGB2BGR), params):
        raise InputError(f"cannot write image {path}")


def resize_nearest(depth: np.ndarray, hw: tuple[int, int]) -> np.ndarray:
    """Nearest-neighbour resize (H, W) -> hw under the pixel-centre convention of core.camera."""
    h0, w0 = depth.shape
    h, w = hw
    rows = np.clip(np.rint((np.arange(h) + 0.5) * h0 / h - 0.5), 0, h0 - 1).astype(np.int64)
    cols = np.clip(np.rint((np.arange(w) + 0.5) * w0 / w - 0.5), 0, w0 - 1).astype(np.int64)
    return depth[rows[:, None], cols[None, :]]


def read_depth(path: str | Path) -> np.ndarray:
    """Read a .pfm or .npy GT depth as (H, W) float32 with NaN where invalid (<= 0, NaN, inf)."""
    path = Path(path)
    if path.suffix == ".npy":
        d = np.load(path, allow_pickle=False)
    elif path.suffix == ".pfm":
        d = read_pfm(path)
    else:
        raise InputError(f"{path}: depth must be .pfm or .npy")
    d = np.asarray(d, dtype=np.float32)
    if d.ndim == 3 and d.shape[2] == 1:
        d = d[:, :, 0]
    if d.ndim != 2:
        raise InputError(f"{path}: depth must be (H, W), got {d.shape}")
    return np.where(np.isfinite(d) & (d > 0), d, np.nan).astype(np.float32)


def open_scene(root: str | Path) -> MVSNetScene:
    """Index an MVSNet scene folder (reads pair.txt; images are loaded by :func:`load_view`)."""
    root = Path(root)
    if not (root / "pair.txt").exists():
        raise InputError(f"{root}: no pair.txt; not an MVSNet scene folder (images/, cams/, pair.txt)")
    ids, pairs = read_pair_file(root / "pair.txt")
    return MVSNetScene(root=root, view_ids=ids, pairs=pairs)


def load_view(scene: MVSNetScene, view_id: int, load_depth: bool = True) -> tuple[Frame, tuple[float, float]]:
    """Load one view as a Frame (with depth_gt when present) plus its (d_min, d_max)."""
    cam = read_cam_file(scene.cam_path(view_id))
    image = read_image(scene.image_path(view_id))
    depth = None
    if load_depth:
        dp = scene.depth_path(view_id)
        if dp is not None:
            depth = read_depth(dp)
            if depth.shape != image.shape[:2]:
                LOG.debug("resizing depth %s %s to image %s", dp, depth.shape, image.shape[:2])
                depth = resize_nearest(depth, image.shape[:2])
    frame = Frame(image=image, K=cam.K, world_T_cam=invert_pose(cam.cam_T_world), frame_id="camera_optical_frame",
                  name=f"{view_id:08d}", depth_gt=depth)
    return frame, (cam.depth_min, cam.depth_max)


def load_mvsnet_scene(root: str | Path, load_depth: bool = True
                      ) -> tuple[list[Frame], list[tuple[float, float]], dict[int, list[tuple[int, float]]]]:
    """Load a whole scene folder.

    Returns:
        frames: one per view id of pair.txt, in file order (``frame.name`` is the 8-digit id).
        depth_ranges: (d_min, d_max) per frame.
        pairs: {view id: [(source id, score), ...]} best first.
    """
    scene = open_scene(root)
    frames, ranges = [], []
    for vid in scene.view_ids:
        f, r = load_view(scene, vid, load_depth)
        frames.append(f)
        ranges.append(r)
    return frames, ranges, scene.pairs


def write_mvsnet_scene(root: str | Path, frames: Sequence[Frame],
                       depth_ranges: Sequence[tuple[float, float]] | tuple[float, float] | None = None,
                       pairs: dict[int, list[tuple[int, float]]] | None = None, depth_form: str = "min_max",
                       image_ext: str = ".png", depth_ext: str | None = ".pfm") -> Path:
    """Write frames as an MVSNet scene folder (view id = position in ``frames``).

    Args:
        root: folder to create (may exist).
        frames: the views.
        depth_ranges: one (d_min, d_max) for all views, one per view, or None to take each view's
            from its depth_gt (5% margin).
        pairs: view selection; None computes it with :func:`compute_pairs`.
        depth_form: depth-line form, one of DEPTH_FORMS.
        image_ext: ".png" (lossless) or ".jpg".
        depth_ext: ".pfm", ".npy" or None (no depth written); frames without depth_gt are skipped.

    Returns:
        The root path.
    """
    root = Path(root)
    if image_ext not in IMAGE_EXTS:
        raise InputError(f"image_ext must be one of {IMAGE_EXTS}, got {image_ext!r}")
    if depth_ext not in (".pfm", ".npy", None):
        raise InputError(f"depth_ext must be '.pfm', '.npy' or None, got {depth_ext!r}")
    n = len(frames)
    if depth_ranges is None:
        ranges = []
        for f in frames:
            if f.depth_gt is None or not np.isfinite(f.depth_gt).any():
                raise InputError(f"frame {f.name!r} has no depth_gt; pass depth_ranges explicitly")
            d = f.depth_gt[np.isfinite(f.depth_gt) & (f.depth_gt > 0)]
            ranges.append((float(d.min()) * 0.95, float(d.max()) * 1.05))
    elif len(depth_ranges) == 2 and np.isscalar(depth_ranges[0]):
        ranges = [(float(depth_ranges[0]), float(depth_ranges[1]))] * n  # type: ignore[arg-type]
    else:
        ranges = [(float(a), float(b)) for a, b in depth_ranges]  # type: ignore[misc]
        if len(ranges) != n:
            raise InputError(f"{len(ranges)} depth ranges for {n} frames")
    for sub in ("images", "cams"):
        (root / sub).mkdir(parents=True, exist_ok=True)
    for i, f in enumerate(frames):
        write_image(root / "images" / f"{i:08d}{image_ext}", f.image)
        write_cam_file(root / "cams" / f"{i:08d}_cam.txt", f.K, f.world_T_cam, *ranges[i], form=depth_form)
        if depth_ext is not None and f.depth_gt is not None:
            (root / "depth_gt").mkdir(exist_ok=True)
            d = np.where(np.isfinite(f.depth_gt) & (f.depth_gt > 0), f.depth_gt, 0.0).astype(np.float32)
            if depth_ext == ".pfm":
                write_pfm(root / "depth_gt" / f"{i:08d}.pfm", d)
            else:
                np.save(root / "depth_gt" / f"{i:08d}.npy", d)
    write_pair_file(root / "pair.txt", compute_pairs(frames) if pairs is None else pairs)
    return root


def write_sample(root: str | Path, sample: "SceneSample", depth_form: str = "min_max", image_ext: str = ".png",
                 depth_ext: str | None = ".pfm") -> Path:
    """Write a synthetic SceneSample as an MVSNet folder.

    View 0 is the reference with the sample's (depth_min, depth_max) and its sources in the
    sample's best-first order; the other views get ranges from their own GT depth and
    :func:`compute_pairs` sources.
    """
    frames = sample.frames
    pairs = compute_pairs(frames)
    n = len(frames)
    pairs[0] = [(j, float(n - j)) for j in range(1, n)]
    ranges = []
    for i, f in enumerate(frames):
        if i == 0:
            ranges.append((sample.depth_min, sample.depth_max))
        else:
            d = f.depth_gt[np.isfinite(f.depth_gt)] if f.depth_gt is not None else np.empty(0)
            ranges.append((float(d.min()) * 0.95, float(d.max()) * 1.05) if d.size else
                          (sample.depth_min, sample.depth_max))
    return write_mvsnet_scene(root, frames, ranges, pairs, depth_form, image_ext, depth_ext)
