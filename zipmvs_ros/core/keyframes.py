"""Keyframe admission and MVSNet-style source-view selection.

View score (after MVSNet, Yao et al. 2018, eq. 1, with the sparse SfM points replaced by the
reference view's pixels lifted to the scene depth): sample a grid of reference pixels, back-project
them to the depth ``d`` (a fronto-parallel plane), and for every point ``X`` that projects inside
the source image (in front of it) score the triangulation angle ``theta`` between the rays from
both camera centres with a piecewise Gaussian::

    G(theta) = exp(-(theta - theta0)^2 / (2 sigma1^2))   theta <= theta0
               exp(-(theta - theta0)^2 / (2 sigma2^2))   theta >  theta0

(theta0 = 5 deg, sigma1 = 1 deg, sigma2 = 10 deg). The score is the sum of G over the visible
points divided by the number of grid points, i.e. frustum overlap x mean angle score: in [0, 1].
The baseline enters through the angle: no baseline gives theta = 0 and G = exp(-12.5) ~ 4e-6,
which ``min_score`` filters out.
"""
from __future__ import annotations

import enum
import logging
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from zipmvs_ros.core.camera import invert_pose
from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.poses import rotation_angle_deg

LOG = logging.getLogger(__name__)

THETA0_DEG = 5.0
SIGMA1_DEG = 1.0
SIGMA2_DEG = 10.0


def angle_score(theta_deg: np.ndarray, theta0_deg: float = THETA0_DEG, sigma1_deg: float = SIGMA1_DEG,
                sigma2_deg: float = SIGMA2_DEG) -> np.ndarray:
    """MVSNet's piecewise Gaussian of the triangulation angle (degrees in, (...) scores in (0, 1])."""
    theta = np.asarray(theta_deg, dtype=np.float64)
    sigma = np.where(theta <= theta0_deg, sigma1_deg, sigma2_deg)
    return np.exp(-((theta - theta0_deg) ** 2) / (2.0 * sigma**2))


def _check_depth(depth: float) -> float:
    d = float(depth)
    if not np.isfinite(d) or d <= 0.0:
        raise InputError(f"scene depth must be a finite positive number, got {depth}")
    return d


def _grid_world_points(ref: Frame, depth: float, grid_hw: tuple[int, int]) -> np.ndarray:
    """(3, N) world points of a grid of reference pixels lifted to z = depth."""
    d = _check_depth(depth)
    gh, gw = int(grid_hw[0]), int(grid_hw[1])
    if gh < 1 or gw < 1:
        raise ConfigError(f"grid_hw must be positive, got {grid_hw}")
    h, w = ref.hw
    # Pixel centres of a gh x gw grid of equal cells covering the image.
    us = (np.arange(gw) + 0.5) * w / gw - 0.5
    vs = (np.arange(gh) + 0.5) * h / gh - 0.5
    u, v = np.meshgrid(us, vs)
    pix = np.stack([u.ravel(), v.ravel(), np.ones(u.size)], axis=0)
    pts_ref = np.linalg.solve(ref.K, pix) * d
    return ref.world_T_cam[:3, :3] @ pts_ref + ref.world_T_cam[:3, 3:4]


def _visible(src: Frame, world_pts: np.ndarray) -> np.ndarray:
    """(N,) bool: which (3, N) world points project in front of and inside ``src``'s image."""
    src_T_world = invert_pose(src.world_T_cam)
    pts = src_T_world[:3, :3] @ world_pts + src_T_world[:3, 3:4]
    proj = src.K @ pts
    in_front = pts[2] > 1e-9 * np.linalg.norm(pts, axis=0)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = proj[0] / proj[2]
        v = proj[1] / proj[2]
    h, w = src.hw
    return in_front & (u >= -0.5) & (u < w - 0.5) & (v >= -0.5) & (v < h - 0.5)


def frustum_overlap(ref: Frame, src: Frame, depth: float, grid_hw: tuple[int, int] = (12, 16)) -> float:
    """Fraction of a grid of reference pixels, lifted to ``depth``, that ``src`` sees (in [0, 1])."""
    pts = _grid_world_points(ref, depth, grid_hw)
    return float(np.mean(_visible(src, pts)))


def view_score(ref: Frame, src: Frame, depth: float, grid_hw: tuple[int, int] = (12, 16)) -> float:
    """Score ``src`` as a source view for ``ref`` (see the module docstring).

    Args:
        ref: reference frame.
        src: candidate source frame.
        depth: scene depth in the reference view (same units as the poses), > 0.
        grid_hw: (rows, cols) of reference pixels sampled, spread evenly over the image.

    Returns:
        Score in [0, 1]: frustum overlap x mean angle score of the visible points; 0 when
        ``src`` sees nothing of the reference view at ``depth``.
    """
    pts = _grid_world_points(ref, depth, grid_hw)
    vis = _visible(src, pts)
    if not np.any(vis):
        return 0.0
    ray_ref = pts[:, vis] - ref.world_T_cam[:3, 3:4]
    ray_src = pts[:, vis] - src.world_T_cam[:3, 3:4]
    cos = np.sum(ray_ref * ray_src, axis=0) / (np.linalg.norm(ray_ref, axis=0) * np.linalg.norm(ray_src, axis=0))
    theta = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    return float(np.sum(angle_score(theta)) / vis.size)


def pair_scores(
    frames: Sequence[Frame],
    depth: float | Sequence[float],
    n_src: int | None = 10,
    grid_hw: tuple[int, int] = (12, 16),
) -> list[list[tuple[int, float]]]:
    """Source ranking for every frame of an offline set (the content of an MVSNet ``pair.txt``).

    Args:
        frames: the views, indexed 0..N-1.
        depth: one scene depth for all views, or one per view (e.g. each view's median depth).
        n_src: keep at most this many sources per view (None = all with a positive score).
        grid_hw: reference pixel grid of :func:`view_score`.

    Returns:
        For each view i, a list of (j, score) with j != i, score > 0, best first (ties: lower j first).
    """
    n = len(frames)
    if np.ndim(depth) == 0:
        depths = [float(depth)] * n  # type: ignore[arg-type]
    else:
        depths = [float(x) for x in depth]  # type: ignore[union-attr]
        if len(depths) != n:
            raise InputError(f"got {len(depths)} depths for {n} frames")
    if n_src is not None and n_src < 0:
        raise ConfigError(f"n_src must be >= 0, got {n_src}")
    out: list[list[tuple[int, float]]] = []
    for i, ref in enumerate(frames):
        scored = [(j, view_score(ref, src, depths[i], grid_hw)) for j, src in enumerate(frames) if j != i]
        scored = sorted((s for s in scored if s[1] > 0.0), key=lambda s: (-s[1], s[0]))
        out.append(scored if n_src is None else scored[:n_src])
    return out


#: Pose-distance source choice (:func:`baseline_score`): preferred camera-centre distance as a share
#: of the scene depth, its accepted band, the log-width of the preference and the largest rotation.
TARGET_BASELINE = 0.08
BASELINE_BAND = (0.02, 0.3)
BASELINE_LOG_SIGMA = 0.7
MAX_ROTATION_DEG = 30.0
SELECTIONS = ("buffer", "score")


def baseline_score(ref: Frame, src: Frame, depth: float, grid_hw: tuple[int, int] = (12, 16)) -> float:
    """Pose-distance score of ``src`` as a source for ``ref`` (a keyframe buffer's choice, no angles).

    ``b`` = camera-centre distance / ``depth``; 0 outside :data:`BASELINE_BAND` or when the relative
    rotation exceeds :data:`MAX_ROTATION_DEG`, else frustum overlap at ``depth`` x
    ``exp(-0.5 (ln(b / TARGET_BASELINE) / BASELINE_LOG_SIGMA)^2)`` x ``exp(-0.5 (rotation / MAX_ROTATION_DEG)^2)``.
    The preferred baseline is the one the offline tools use on 7-Scenes (``data/sevenscenes.py``),
    where the network was validated. In [0, 1].
    """
    d = _check_depth(depth)
    b = float(np.linalg.norm(ref.world_T_cam[:3, 3] - src.world_T_cam[:3, 3])) / d
    rot = rotation_angle_deg(ref.world_T_cam[:3, :3].T @ src.world_T_cam[:3, :3])
    if not BASELINE_BAND[0] <= b <= BASELINE_BAND[1] or rot > MAX_ROTATION_DEG:
        return 0.0
    overlap = frustum_overlap(ref, src, d, grid_hw)
    return float(overlap * np.exp(-0.5 * (np.log(b / TARGET_BASELINE) / BASELINE_LOG_SIGMA) ** 2)
                 * np.exp(-0.5 * (rot / MAX_ROTATION_DEG) ** 2))


class KeyframePacer:
    """Keyframe rate matched to the inference rate when the network is the bottleneck.

    Called at every admitted keyframe with its arrival time and the median inference time: while
    keyframes come faster than one inference, the admission thresholds' scale grows by ``step``
    (at most ``max_scale``); while they come slower it shrinks back towards 1. Keyframes that the
    newest-wins worker would drop unprocessed are then not made; ``max_scale`` keeps them close
    enough to serve as sources (the buffer's optimal baseline is 8 % of the scene depth) and any
    motion past the scaled threshold still makes one, so new views stay covered.
    """

    def __init__(self, max_scale: float = 2.0, step: float = 1.25) -> None:
        if not (np.isfinite(max_scale) and max_scale >= 1.0) or not step > 1.0:
            raise ConfigError(f"need max_scale >= 1 and step > 1, got {max_scale}, {step}")
        self.max_scale = float(max_scale)
        self.step = float(step)
        self.scale = 1.0
        self._last_s: float | None = None

    def admitted(self, now_s: float, inference_s: float) -> float:
        """Record a keyframe admitted at ``now_s`` (monotonic s); returns the new threshold scale."""
        if self._last_s is not None and np.isfinite(inference_s):
            if now_s - self._last_s < inference_s:
                self.scale = min(self.max_scale, self.scale * self.step)
            else:
                self.scale = max(1.0, self.scale / self.step)
        self._last_s = now_s
        return self.scale

    def reset(self) -> None:
        self.scale = 1.0
        self._last_s = None


class Reason(enum.Enum):
    """Why :meth:`KeyframeBuffer.add` admitted or rejected a frame."""

    FIRST = "first keyframe"
    TRANSLATION = "moved far enough"
    ROTATION = "turned far enough"
    TOO_CLOSE = "too close to the last keyframe"
    DUPLICATE_STAMP = "stamp already held"
    RESET = "time went backwards: buffer restarted"


@dataclass(frozen=True)
class Admission:
    """Outcome of :meth:`KeyframeBuffer.add`.

    Attributes:
        admitted: whether the frame became a keyframe.
        reason: why.
        translation_ratio: camera-centre distance to the last keyframe / scene depth (NaN if none).
        rotation_deg: rotation angle to the last keyframe (NaN if none).
        evicted: the keyframe dropped to make room, if any.
    """

    admitted: bool
    reason: Reason
    translation_ratio: float = float("nan")
    rotation_deg: float = float("nan")
    evicted: Frame | None = None


class KeyframeBuffer:
    """Bounded set of keyframes with motion-based admission.

    A frame is admitted when, against the last keyframe, ``|c - c_last| / scene_depth >
    min_translation_ratio`` or the relative rotation exceeds ``min_rotation_deg``. A frame whose
    stamp equals a held keyframe's is rejected; a stamp older than the last keyframe's (looping
    bag) clears the buffer and starts again with that frame (logged, counted in ``resets``).

    Eviction when more than ``max_size`` keyframes are held:

    * ``"oldest"`` (default): drop the oldest keyframe. Right for a camera that keeps exploring.
    * ``"redundant"``: drop the keyframe (never the newest) closest to any other keyframe in the
      admission metric ``max(translation_ratio / min_translation_ratio, rotation / min_rotation_deg)``;
      ties go to the oldest. Keeps a spread-out set when the camera revisits places (orbits).
    """

    def __init__(
        self,
        max_size: int = 8,
        min_translation_ratio: float = 0.1,
        min_rotation_deg: float = 10.0,
        initial_scene_depth: float = 2.0,
        eviction: str = "oldest",
    ) -> None:
        """Args:
            max_size: most keyframes held (>= 2).
            min_translation_ratio: translation / scene depth that makes a new keyframe (> 0).
            min_rotation_deg: rotation (degrees) that makes a new keyframe (> 0).
            initial_scene_depth: scene depth used until :meth:`set_scene_depth` is called.
            eviction: "oldest" or "redundant" (see the class docstring).
        """
        if max_size < 2:
            raise ConfigError(f"max_size must be >= 2, got {max_size}")
        if not min_translation_ratio > 0 or not min_rotation_deg > 0:
            raise ConfigError(
                "min_translation_ratio and min_rotation_deg must be > 0, "
                f"got {min_translation_ratio}, {min_rotation_deg}"
            )
        if eviction not in ("oldest", "redundant"):
            raise ConfigError(f"eviction must be 'oldest' or 'redundant', got {eviction!r}")
        self.max_size = int(max_size)
        self.min_translation_ratio = float(min_translation_ratio)
        self.min_rotation_deg = float(min_rotation_deg)
        self.eviction = eviction
        self._scene_depth = _check_depth(initial_scene_depth)
        self._frames: list[Frame] = []
        self.resets = 0
        self.threshold_scale = 1.0  # both admission thresholds are multiplied by this (KeyframePacer)

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def keyframes(self) -> list[Frame]:
        """Held keyframes, oldest first (a copy of the list)."""
        return list(self._frames)

    @property
    def scene_depth(self) -> float:
        """Current scene depth estimate."""
        return self._scene_depth

    def set_scene_depth(self, depth: float) -> None:
        """Update the scene depth estimate (e.g. the median of the last depth map)."""
        self._scene_depth = _check_depth(depth)

    def clear(self) -> None:
        """Drop every keyframe."""
        self._frames.clear()

    def motion(self, a: Frame, b: Frame, depth: float | None = None) -> tuple[float, float]:
        """(translation / scene depth, rotation in degrees) between two frames."""
        d = self._scene_depth if depth is None else _check_depth(depth)
        trans = float(np.linalg.norm(a.world_T_cam[:3, 3] - b.world_T_cam[:3, 3])) / d
        rot = rotation_angle_deg(a.world_T_cam[:3, :3].T @ b.world_T_cam[:3, :3])
        return trans, rot

    def add(self, frame: Frame, scene_depth: float | None = None) -> Admission:
        """Offer a frame; admit it as a keyframe when it moved enough.

        Args:
            frame: candidate frame (its stamp_ns identifies it).
            scene_depth: if given, becomes the scene depth estimate before deciding.

        Returns:
            :class:`Admission` describing the decision.
        """
        if scene_depth is not None:
            self.set_scene_depth(scene_depth)
        if not self._frames:
            self._frames.append(frame)
            return Admission(True, Reason.FIRST)
        last = self._frames[-1]
        if frame.stamp_ns < last.stamp_ns:
            LOG.warning(
                "frame stamp %d ns is older than the last keyframe (%d ns): looping bag or restarted "
                "source, clearing %d keyframes", frame.stamp_ns, last.stamp_ns, len(self._frames),
            )
            self._frames = [frame]
            self.resets += 1
            return Admission(True, Reason.RESET)
        if any(k.stamp_ns == frame.stamp_ns for k in self._frames):
            return Admission(False, Reason.DUPLICATE_STAMP)
        trans, rot = self.motion(last, frame)
        if trans > self.min_translation_ratio * self.threshold_scale:
            reason = Reason.TRANSLATION
        elif rot > self.min_rotation_deg * self.threshold_scale:
            reason = Reason.ROTATION
        else:
            return Admission(False, Reason.TOO_CLOSE, trans, rot)
        self._frames.append(frame)
        evicted = self._evict() if len(self._frames) > self.max_size else None
        return Admission(True, reason, trans, rot, evicted)

    def _evict(self) -> Frame:
        if self.eviction == "oldest":
            return self._frames.pop(0)
        n = len(self._frames)
        dist = np.full((n, n), np.inf)
        for i in range(n):
            for j in range(i + 1, n):
                t, r = self.motion(self._frames[i], self._frames[j])
                dist[i, j] = dist[j, i] = max(t / self.min_translation_ratio, r / self.min_rotation_deg)
        nearest = dist[:-1].min(axis=1)  # the newest keyframe is never evicted
        victim = int(np.flatnonzero(nearest <= nearest.min() * (1.0 + 1e-9))[0])
        return self._frames.pop(victim)

    def select_sources(self, ref: Frame, n_src: int, min_score: float = 1e-3,
                       depth: float | None = None, grid_hw: tuple[int, int] = (12, 16),
                       selection: str = "score") -> list[Frame]:
        """Best source keyframes for ``ref``, best first.

        Args:
            ref: reference frame (a keyframe or the current frame); keyframes with its stamp are skipped.
            n_src: most sources returned (>= 1).
            min_score: candidates scoring at or below this are dropped.
            depth: scene depth to score at (default: the buffer's estimate).
            grid_hw: reference pixel grid of the scores.
            selection: "score" (:func:`view_score`, MVSNet's triangulation angle) or "buffer"
                (:func:`baseline_score`, pose distance around an optimal baseline).

        Returns:
            Up to ``n_src`` keyframes, sorted by decreasing score (ties: newer first). Fewer (even none)
            when not enough keyframes see the reference view with a useful baseline.
        """
        return [k for k, _ in self.scored_sources(ref, n_src, min_score, depth, grid_hw, selection)]

    def scored_sources(self, ref: Frame, n_src: int, min_score: float = 1e-3, depth: float | None = None,
                       grid_hw: tuple[int, int] = (12, 16), selection: str = "score") -> list[tuple[Frame, float]]:
        """:meth:`select_sources` with each source's score: (keyframe, score) pairs, best first."""
        if n_src < 1:
            raise ConfigError(f"n_src must be >= 1, got {n_src}")
        if selection not in SELECTIONS:
            raise ConfigError(f"selection must be one of {SELECTIONS}, got {selection!r}")
        d = self._scene_depth if depth is None else _check_depth(depth)
        score = baseline_score if selection == "buffer" else view_score
        scored = [(score(ref, k, d, grid_hw), k.stamp_ns, k) for k in self._frames if k.stamp_ns != ref.stamp_ns]
        scored = [s for s in scored if s[0] > min_score]
        scored.sort(key=lambda s: (-s[0], -s[1]))
        return [(s[2], s[0]) for s in scored[:n_src]]


class KeyframeLookahead:
    """Keyframes held back until later keyframes exist, so their sources can come from both sides.

    A live node sees only the past; an offline tool picks sources before and after the reference.
    Holding each keyframe until ``future`` more keyframes were admitted gives the node the same
    choice at the cost of that many keyframe intervals of latency. A keyframe is also released
    when the stream has moved on ``wait_s`` (by image stamps) without giving it enough later
    keyframes (the camera stopped), and when no frame at all arrived for ``wait_s`` (wall clock:
    the stream paused or ended), so nothing waits for ever.
    """

    def __init__(self, future: int, wait_s: float) -> None:
        if future < 0 or not (np.isfinite(wait_s) and wait_s >= 0.0):
            raise ConfigError(f"need future >= 0 and a finite wait_s >= 0, got {future}, {wait_s}")
        self.future = int(future)
        self.wait_ns = int(round(wait_s * 1e9))
        self.wait_s = float(wait_s)
        self._held: deque[tuple[Frame, object, int]] = deque()  # (frame, payload, its number), oldest first
        self._added = 0  # keyframes added so far: those after number n are self._added - 1 - n

    def __len__(self) -> int:
        return len(self._held)

    def add(self, frame: Frame, payload: object = None) -> None:
        """A new keyframe (with anything the caller needs back at release, e.g. its arrival time)."""
        self._held.append((frame, payload, self._added))
        self._added += 1

    def release(self, last_stamp_ns: int, idle_s: float) -> list[tuple[Frame, object]]:
        """The keyframes due, oldest first (removed from the holder).

        Args:
            last_stamp_ns: stamp of the newest frame seen (keyframe or not).
            idle_s: seconds since that frame arrived.
        """
        out: list[tuple[Frame, object]] = []
        while self._held:
            frame, payload, number = self._held[0]
            later = self._added - 1 - number
            if later < self.future and last_stamp_ns - frame.stamp_ns <= self.wait_ns and idle_s <= self.wait_s:
                break
            self._held.popleft()
            out.append((frame, payload))
        return out

    def clear(self) -> None:
        self._held.clear()
