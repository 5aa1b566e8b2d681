"""A Microsoft 7-Scenes RGB-D sequence as posed multi-view stereo problems.

Layout: ``frame-NNNNNN.color.jpg``, ``frame-NNNNNN.depth.png`` (uint16 mm, 0 and 65535 = no
depth), ``frame-NNNNNN.pose.txt`` (4x4 camera -> world, metres) and ``camera-intrinsics.txt``
(3x3 K of the **depth** camera). The colour images have their own intrinsics: a
``colour-intrinsics.txt`` beside the frames, else :data:`COLOUR_K` (measured on the shipped
sequence); depth maps are resampled onto the colour pixel grid (:func:`register_depth`). Sources of a reference are chosen by baseline and overlap
(:func:`rank_sources`); the depth bracket of a reference is its GT's robust range widened by
``RANGE_MARGIN`` (Kinect depth holes and edge misregistration make exact extremes unreliable).
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from zipmvs_ros.core.camera import depth_agreement
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.mvsnet_format import read_image
from zipmvs_ros.data.view_set import ViewSet
from zipmvs_ros.errors import InputError

RANGE_MARGIN: float = 0.2  #: bracket = [p1 / (1 + m), p99 * (1 + m)] of the reference's GT depth
#: Preferred baseline as a share of the reference's median depth, and the accepted band.
TARGET_BASELINE: float = 0.08
BASELINE_BAND: tuple[float, float] = (0.02, 0.3)
#: Intrinsics of the 7-Scenes colour camera at 640x480, measured here: the release's single
#: camera-intrinsics.txt (f = 585, c = (320, 240)) fits its depth maps, but reprojecting colour
#: through GT depth between frames 20 positions apart (12 pairs of the shared sequence) gives a
#: mean NCC of 0.809 with it, 0.898 with the standard Kinect colour focal length 525 and 0.908
#: with this K (f and c fitted on 12 other pairs 10 positions apart). Depth and colour share
#: the optical centre here (a 1-2 cm offset did not generalise between the pair sets).
COLOUR_K: np.ndarray = np.array([[520.0, 0.0, 310.0], [0.0, 520.0, 234.0], [0.0, 0.0, 1.0]])
_FRAME = re.compile(r"frame-(\d+)\.color\.(jpg|png)$")


@dataclass(frozen=True)
class SevenScenesSequence:
    """Index of one sequence folder: frame numbers (sorted), intrinsics and poses."""

    root: Path
    numbers: list[int]
    K: np.ndarray  # (3, 3) colour camera: the K of every Frame and of the registered depth
    K_depth: np.ndarray  # (3, 3) depth camera (camera-intrinsics.txt)
    poses: np.ndarray  # (N, 4, 4) camera -> world

    @property
    def name(self) -> str:
        return self.root.name

    def _path(self, number: int, suffix: str) -> Path:
        return self.root / f"frame-{number:06d}.{suffix}"

    def depth(self, index: int) -> np.ndarray:
        """(H, W) float32 depth in metres of frame ``index`` (position in ``numbers``) on the colour
        image's pixel grid (:func:`register_depth`), NaN unknown."""
        return register_depth(self.raw_depth(index), self.K_depth, self.K)

    def raw_depth(self, index: int) -> np.ndarray:
        """(H, W) float32 depth in metres as recorded, on the depth camera's grid, NaN unknown."""
        import cv2

        path = self._path(self.numbers[index], "depth.png")
        raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
        if raw is None or raw.dtype != np.uint16:
            raise InputError(f"{path}: missing or not a 16-bit depth PNG")
        depth = raw.astype(np.float32) / 1000.0
        depth[(raw == 0) | (raw == 65535)] = np.nan
        return depth

    def frame(self, index: int, with_depth: bool = False) -> Frame:
        """Frame ``index`` (position in ``numbers``) with its pose, optionally its GT depth."""
        number = self.numbers[index]
        path = self._path(number, "color.jpg")
        if not path.is_file():
            path = self._path(number, "color.png")
        return Frame(read_image(path), self.K, self.poses[index], name=f"{number:06d}", frame_id=self.name,
                     depth_gt=self.depth(index) if with_depth else None)


def register_depth(depth: np.ndarray, K_depth: np.ndarray, K_colour: np.ndarray) -> np.ndarray:
    """Resample a depth map from the depth camera's pixel grid onto the colour camera's.

    The two cameras share optical centre and axes, so the map between their pixels is affine and
    depth values are unchanged; each colour pixel takes its nearest depth pixel (no blending
    across depth edges), NaN where it falls outside the depth image.

    Args:
        depth: (H, W) float32 depth, NaN unknown.
        K_depth, K_colour: (3, 3) intrinsics.
    Returns:
        (H, W) float32 depth on the colour grid.
    """
    import cv2

    if np.allclose(K_depth, K_colour):
        return depth
    colour_to_depth = (K_depth @ np.linalg.inv(K_colour))[:2]
    h, w = depth.shape
    return cv2.warpAffine(depth, colour_to_depth, (w, h), flags=cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"))


def _read_matrix(path: Path, shape: tuple[int, int]) -> np.ndarray:
    try:
        m = np.loadtxt(path, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read a {shape[0]}x{shape[1]} matrix ({exc})") from exc
    if m.shape != shape or not np.isfinite(m).all():
        raise InputError(f"{path}: expected a finite {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    return m


def _orthonormalise(pose: np.ndarray) -> np.ndarray:
    """Nearest rotation (SVD) for the rotation block: the files carry rotations whose rows are
    orthonormal only to about 1e-3 (tracker drift and printing)."""
    u, _, vt = np.linalg.svd(pose[:3, :3])
    out = pose.copy()
    out[:3, :3] = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    out[3] = (0.0, 0.0, 0.0, 1.0)
    return out


def open_sequence(root: str | Path) -> SevenScenesSequence:
    """Index a sequence folder (frames with colour, depth and pose); colour intrinsics from
    ``colour-intrinsics.txt`` when present, else :data:`COLOUR_K`."""
    root = Path(root)
    if not root.is_dir():
        raise InputError(f"{root}: not a folder")
    numbers = sorted(int(m.group(1)) for p in root.iterdir() if (m := _FRAME.match(p.name)))
    numbers = [n for n in numbers if (root / f"frame-{n:06d}.pose.txt").is_file()]
    if len(numbers) < 2:
        raise InputError(f"{root}: fewer than 2 frames with frame-NNNNNN.color.jpg and .pose.txt")
    K_depth = _read_matrix(root / "camera-intrinsics.txt", (3, 3))
    colour_path = root / "colour-intrinsics.txt"
    K = _read_matrix(colour_path, (3, 3)) if colour_path.is_file() else COLOUR_K.copy()
    poses = np.stack([_orthonormalise(_read_matrix(root / f"frame-{n:06d}.pose.txt", (4, 4))) for n in numbers])
    return SevenScenesSequence(root, numbers, K, K_depth, poses)


def rank_sources(seq: SevenScenesSequence, ref: int, candidates: list[int], depth: np.ndarray,
                 n_points: int = 400) -> list[tuple[int, float]]:
    """Score candidate sources of reference ``ref`` (positions in the sequence), best first.

    A source scores the share of (subsampled) reference GT points that land inside it in front
    of the camera, times a baseline term that peaks at TARGET_BASELINE of the median depth;
    sources outside BASELINE_BAND score 0 and are dropped.
    """
    h, w = depth.shape
    ys, xs = np.nonzero(np.isfinite(depth))
    if xs.size == 0:
        return []
    pick = np.linspace(0, xs.size - 1, min(n_points, xs.size)).astype(int)
    z = depth[ys[pick], xs[pick]].astype(np.float64)
    rays = np.linalg.inv(seq.K) @ np.stack([xs[pick], ys[pick], np.ones_like(z)])
    pts_ref = np.vstack([rays * z, np.ones_like(z)])
    world = seq.poses[ref] @ pts_ref
    median = float(np.median(z))
    scored = []
    for c in candidates:
        baseline = float(np.linalg.norm(seq.poses[c][:3, 3] - seq.poses[ref][:3, 3])) / median
        if not BASELINE_BAND[0] <= baseline <= BASELINE_BAND[1]:
            continue
        cam = np.linalg.inv(seq.poses[c]) @ world
        front = cam[2] > 1e-3
        uv = (seq.K @ cam[:3])[:2] / np.where(front, cam[2], 1.0)
        inside = front & (uv[0] >= 0) & (uv[0] <= w - 1) & (uv[1] >= 0) & (uv[1] <= h - 1)
        score = float(inside.mean()) * float(np.exp(-0.5 * (np.log(baseline / TARGET_BASELINE) / 0.7) ** 2))
        if score > 0:
            scored.append((c, score))
    return sorted(scored, key=lambda t: -t[1])


def depth_bracket(depth: np.ndarray) -> tuple[float, float]:
    """Robust (d_min, d_max) of a GT depth map, widened by RANGE_MARGIN."""
    valid = depth[np.isfinite(depth)]
    if valid.size < 100:
        raise InputError(f"only {valid.size} pixels with GT depth")
    lo, hi = np.percentile(valid, [1, 99])
    return float(lo / (1.0 + RANGE_MARGIN)), float(hi * (1.0 + RANGE_MARGIN))


def spread_sources(seq: SevenScenesSequence, ranked: list[int], need: int, median_depth: float) -> list[int]:
    """Greedy pick of ``need`` sources from ``ranked`` (best first) that are not near-duplicates
    of each other: a candidate's rank weight (1 / (1 + rank)) is multiplied by
    1 - exp(-(b / TARGET_BASELINE)^2), b its smallest camera-centre distance to a source already
    picked as a share of the reference's median depth."""
    rank = {c: r for r, c in enumerate(ranked)}
    nearest = {c: np.inf for c in ranked}  # b of every candidate (inf before the first pick)
    chosen: list[int] = []
    for _ in range(need):
        pick = max((c for c in ranked if c not in chosen),
                   key=lambda c: (1.0 - float(np.exp(-(nearest[c] / TARGET_BASELINE) ** 2))) / (1 + rank[c]))
        chosen.append(pick)
        for c in ranked:
            nearest[c] = min(nearest[c], float(np.linalg.norm(seq.poses[c][:3, 3] - seq.poses[pick][:3, 3])) / median_depth)
    return sorted(chosen, key=rank.__getitem__)


def load_view_set(seq: SevenScenesSequence, ref: int, n_views: int, window: tuple[int, int] = (5, 20),
                  pool: int = 0, rng: np.random.Generator | None = None, spread: bool = True,
                  allowed: set[int] | None = None) -> ViewSet:
    """Reference ``ref`` with ``n_views - 1`` sources from positions ref ± window[0]..window[1].

    Args:
        pool: 0 takes the best sources; k > 0 draws them at random among the k best (training).
        rng: random generator for the draw (required when pool > 0).
        spread: with pool 0, skip near-duplicate sources (:func:`spread_sources`) rather than
            taking the ``n_views - 1`` best, which on a slow stretch of video are often adjacent
            frames on one side of the reference.
        allowed: only these positions may be sources (e.g. the frames of a bag); None: any.
    """
    lo, hi = window
    candidates = [ref + s * d for d in range(lo, hi + 1) for s in (-1, 1) if 0 <= ref + s * d < len(seq.numbers)
                  and (allowed is None or ref + s * d in allowed)]
    ref_frame = seq.frame(ref, with_depth=True)
    ranked = [c for c, _ in rank_sources(seq, ref, candidates, ref_frame.depth_gt)]
    need = n_views - 1
    if len(ranked) < need:
        raise InputError(f"{seq.name} frame {seq.numbers[ref]}: {len(ranked)} usable sources < {need}")
    if pool > 0:
        if rng is None:
            raise InputError("load_view_set: pool > 0 needs an rng")
        choice = rng.choice(min(pool, len(ranked)), size=need, replace=False)
        chosen = [ranked[int(i)] for i in sorted(choice)]
    elif spread:
        chosen = spread_sources(seq, ranked, need, float(np.nanmedian(ref_frame.depth_gt)))
    else:
        chosen = ranked[:need]
    d_min, d_max = depth_bracket(ref_frame.depth_gt)
    frames = [ref_frame] + [seq.frame(c) for c in chosen]
    return ViewSet(f"sevenscenes/{seq.name}/{ref_frame.name}", "sevenscenes", seq.name, frames, d_min, d_max)


def split_positions(n_frames: int, val_fraction: float = 0.2, gap: int = 20) -> tuple[list[int], list[int]]:
    """Training and validation reference positions: the last ``val_fraction`` of the sequence is
    validation; ``gap`` positions before it are dropped so no training reference or source
    (at most window[1] = 20 positions away) sees the validation block's views."""
    n_val = max(1, int(round(n_frames * val_fraction)))
    start = n_frames - n_val
    return list(range(0, max(0, start - gap))), list(range(start, n_frames))


def heldback_positions(seq: SevenScenesSequence) -> list[int]:
    """Positions of the held-back (validation) block: the last 20 % (:func:`split_positions`)."""
    return split_positions(len(seq.numbers))[1]


def stream_frames(seq: SevenScenesSequence, positions: list[int], hz: float, start_ns: int,
                  hw: tuple[int, int] | None = None, frame_id: str = "camera_optical_frame") -> list[Frame]:
    """Frames at ``positions`` as a camera stream: stamped ``start_ns + i / hz`` in order, no GT.

    Args:
        hw: (H, W) to resize the images to (K scaled with them; None keeps 640x480).
        frame_id: header frame of the camera topics.
    Returns:
        One :class:`Frame` per position, ``name`` the 7-Scenes frame number (6 digits).
    """
    import cv2

    from zipmvs_ros.core.camera import scale_intrinsics

    if not hz > 0:
        raise InputError(f"hz must be > 0, got {hz}")
    if not positions or min(positions) < 0 or max(positions) >= len(seq.numbers):
        raise InputError(f"positions must be in 0..{len(seq.numbers) - 1}, got {positions[:1]}..{positions[-1:]}")
    out = []
    for i, pos in enumerate(positions):
        frame = seq.frame(pos)
        if hw is not None and tuple(hw) != frame.hw:
            image = cv2.resize(frame.image, (hw[1], hw[0]), interpolation=cv2.INTER_AREA)
            frame = Frame(image, scale_intrinsics(frame.K, frame.hw, hw), frame.world_T_cam, name=frame.name)
        frame.stamp_ns = int(start_ns + round(i * 1e9 / hz))
        frame.frame_id = frame_id
        out.append(frame)
    return out


def view_set_gt_agreement(seq: SevenScenesSequence, view_set: ViewSet) -> np.ndarray:
    """The reference's GT depth against each source's own GT (:func:`core.camera.depth_agreement`,
    sources looked up in ``seq`` by frame number): how consistent depth and poses are across
    the views the network is given, a ceiling that no network output can pass.

    Returns:
        (n,) relative differences over all sources, concatenated.
    """
    ref = view_set.frames[0]
    if ref.depth_gt is None:
        raise InputError(f"{view_set.key}: the reference has no GT depth")
    index = {number: i for i, number in enumerate(seq.numbers)}
    parts = []
    for src in view_set.frames[1:]:
        number = int(src.name)
        if number not in index:
            raise InputError(f"{view_set.key}: source {src.name} is not a frame of {seq.root}")
        parts.append(depth_agreement(ref.depth_gt, ref.K, ref.world_T_cam, seq.depth(index[number]), src.K,
                                     src.world_T_cam))
    return np.concatenate(parts) if parts else np.zeros(0)
