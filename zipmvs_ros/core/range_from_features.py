"""Scene depth range from image features triangulated with the known camera poses (no network).

For a reference frame and some source frames whose poses are known:

1. ORB corners and descriptors of every frame (OpenCV), on a grey image whose long side is at
   most ``max_dim`` pixels; a :class:`FeatureCache` keeps them per frame stamp.
2. Reference-source matches: mutual nearest neighbours in Hamming distance with Lowe's ratio
   test, then only matches within ``max_epipolar_px`` of the epipolar line that the two poses
   predict (the poses are trusted, so no RANSAC is needed).
3. ``cv2.triangulatePoints`` with both projection matrices. A point counts when it lies in front
   of both cameras, reprojects within ``max_reprojection_px`` in both, and the two rays meet at an
   angle of at least ``min_parallax_deg`` (smaller angles give depths dominated by noise).
4. The depths of the counted points along the reference optical axis give the range: the
   ``low_percentile`` divided by ``1 + margin`` and the ``high_percentile`` multiplied by
   ``1 + far_margin``, and the median as the scene depth. Fewer than ``min_points`` points: no
   estimate (None).
5. Far points are the ones the parallax test removes (a forward-moving camera sees them near its
   focus of expansion), so the counted points can end well short of the scene. When more than
   ``low_parallax_share`` of the matches that pass the epipolar, in-front and reprojection checks
   fail only the parallax test, the far bound uses ``far_margin_low_parallax`` instead (the shipped
   ground-robot bag: about half of them, GT reaching 3x the counted points' 98th percentile; the
   handheld 7-Scenes and space bags: almost none). A wider far bound is not free: on the held-back
   7-Scenes bag twice the 98th percentile (the earlier rule everywhere) cost the node's maps 0.006
   abs rel against 1.5 times it, with no GT pixel beyond either (docs/node.md, "Benchmark").

Works the same whatever the network's weights; it fails only on textureless images or when the
poses have no baseline.
"""
from __future__ import annotations

import dataclasses
import math
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from zipmvs_ros.core.camera import invert_pose
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.errors import ConfigError


@dataclass(frozen=True)
class FeatureRangeConfig:
    """Settings of the feature triangulation (see the module docstring).

    Attributes:
        max_features: ORB features per frame (>= 10).
        max_dim: long side (px) of the image the features are found on (>= 64).
        ratio: Lowe's ratio test threshold, in (0, 1].
        max_epipolar_px: largest distance of a match from its epipolar line (px at ``max_dim``).
        max_reprojection_px: largest reprojection error of a triangulated point (px).
        min_parallax_deg: smallest angle between the two rays of a point (degrees, > 0).
        min_points: fewest counted points that give an estimate (>= 3).
        low_percentile, high_percentile: percentiles of the point depths that bound the range.
        margin: relative widening of the low percentile (divided by ``1 + margin``), >= 0.
        far_margin: relative widening of the high percentile (multiplied by ``1 + far_margin``), >= 0.
        low_parallax_share: share of otherwise good matches failing only the parallax test above
            which ``far_margin_low_parallax`` replaces ``far_margin`` (in [0, 1]).
        far_margin_low_parallax: the far widening then (>= 0).
        min_baseline_ratio: a source whose camera-centre distance is below this share of the median
            depth of its points gives no points (>= 0): with so little baseline, pose noise dominates.
    """

    max_features: int = 1000
    max_dim: int = 640
    ratio: float = 0.8
    max_epipolar_px: float = 2.0
    max_reprojection_px: float = 2.0
    min_parallax_deg: float = 0.5
    min_points: int = 15
    low_percentile: float = 2.0
    high_percentile: float = 98.0
    margin: float = 0.5
    far_margin: float = 0.5
    low_parallax_share: float = 0.1
    far_margin_low_parallax: float = 1.0
    min_baseline_ratio: float = 0.04

    def __post_init__(self) -> None:
        if self.max_features < 10:
            raise ConfigError(f"max_features must be >= 10, got {self.max_features}")
        if self.max_dim < 64:
            raise ConfigError(f"feature max_dim must be >= 64, got {self.max_dim}")
        if not 0.0 < self.ratio <= 1.0:
            raise ConfigError(f"ratio must be in (0, 1], got {self.ratio}")
        for name in ("max_epipolar_px", "max_reprojection_px", "min_parallax_deg"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ConfigError(f"{name} must be a positive number, got {value}")
        if self.min_points < 3:
            raise ConfigError(f"min_points must be >= 3, got {self.min_points}")
        if not 0.0 <= self.low_percentile < 50.0 < self.high_percentile <= 100.0:
            raise ConfigError("need 0 <= low_percentile < 50 < high_percentile <= 100, got "
                              f"{self.low_percentile}, {self.high_percentile}")
        if not (math.isfinite(self.min_baseline_ratio) and self.min_baseline_ratio >= 0):
            raise ConfigError(f"min_baseline_ratio must be >= 0, got {self.min_baseline_ratio}")
        if not 0.0 <= self.low_parallax_share <= 1.0:
            raise ConfigError(f"low_parallax_share must be in [0, 1], got {self.low_parallax_share}")
        for name in ("margin", "far_margin", "far_margin_low_parallax"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0):
                raise ConfigError(f"{name} must be >= 0, got {value}")


@dataclass(frozen=True)
class FeatureRange:
    """A depth range found by triangulation.

    Attributes:
        depth_min, depth_max: the range (percentiles with the margin), scene units.
        median: median depth of the counted points (the scene depth).
        points: number of counted points.
        low, high: the percentiles before the margin (NaN when not known).
        baseline: largest camera-centre distance to a source that gave points (NaN when not known).
        low_parallax: share of the matches passing the other checks that failed only the parallax
            test (NaN when not known); above ``low_parallax_share`` the far bound got the wider margin.
    """

    depth_min: float
    depth_max: float
    median: float
    points: int
    low: float = float("nan")
    high: float = float("nan")
    baseline: float = float("nan")
    low_parallax: float = float("nan")


@dataclass
class Features:
    """ORB features of one frame at a reduced size.

    Attributes:
        xy: (N, 2) float64 pixel positions in the *frame's* pixel coordinates.
        descriptors: (N, 32) uint8 ORB descriptors (None when N is 0).
    """

    xy: np.ndarray
    descriptors: np.ndarray | None


def _orb(config: FeatureRangeConfig) -> cv2.ORB:
    return cv2.ORB_create(nfeatures=config.max_features, fastThreshold=10)


def detect_features(frame: Frame, config: FeatureRangeConfig, orb: cv2.ORB | None = None) -> Features:
    """ORB features of ``frame`` found on its grey image scaled to at most ``config.max_dim``."""
    grey = cv2.cvtColor(frame.image, cv2.COLOR_RGB2GRAY)
    h, w = grey.shape
    scale = min(1.0, config.max_dim / max(h, w))
    if scale < 1.0:
        grey = cv2.resize(grey, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    keypoints, desc = (orb or _orb(config)).detectAndCompute(grey, None)
    if not keypoints or desc is None:
        return Features(np.zeros((0, 2)), None)
    xy = np.array([kp.pt for kp in keypoints], dtype=np.float64)
    # Pixel centres at integers on both sizes: x_full = (x_small + 0.5) / s - 0.5.
    sx, sy = grey.shape[1] / w, grey.shape[0] / h
    xy = np.stack([(xy[:, 0] + 0.5) / sx - 0.5, (xy[:, 1] + 0.5) / sy - 0.5], axis=1)
    return Features(xy, desc)


def match_features(a: Features, b: Features, ratio: float) -> np.ndarray:
    """(M, 2) int indices (into ``a``, into ``b``) of mutual nearest neighbours passing the ratio test."""
    if a.descriptors is None or b.descriptors is None or len(a.xy) < 2 or len(b.xy) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    ab = matcher.knnMatch(a.descriptors, b.descriptors, k=2)
    ba = matcher.knnMatch(b.descriptors, a.descriptors, k=1)
    back = {m[0].queryIdx: m[0].trainIdx for m in ba if m}
    pairs = [(m[0].queryIdx, m[0].trainIdx) for m in ab
             if len(m) == 2 and m[0].distance <= ratio * m[1].distance and back.get(m[0].trainIdx) == m[0].queryIdx]
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def _projection(frame: Frame) -> np.ndarray:
    """(3, 4) K [R | t] mapping world points to the frame's pixels."""
    cam_T_world = invert_pose(frame.world_T_cam)
    return frame.K @ cam_T_world[:3, :]


def _epipolar_distance(ref: Frame, src: Frame, xy_ref: np.ndarray, xy_src: np.ndarray) -> np.ndarray:
    """(M,) distance (px) of each source point from the epipolar line of its reference point."""
    src_T_ref = invert_pose(src.world_T_cam) @ ref.world_T_cam
    R, t = src_T_ref[:3, :3], src_T_ref[:3, 3]
    tx = np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])
    F = np.linalg.inv(src.K).T @ tx @ R @ np.linalg.inv(ref.K)
    ones = np.ones((len(xy_ref), 1))
    lines = np.hstack([xy_ref, ones]) @ F.T  # (M, 3) lines in the source image
    num = np.abs(np.sum(lines * np.hstack([xy_src, ones]), axis=1))
    return num / np.maximum(np.hypot(lines[:, 0], lines[:, 1]), 1e-12)


def triangulate_pair(ref: Frame, src: Frame, f_ref: Features, f_src: Features,
                     config: FeatureRangeConfig) -> np.ndarray:
    """Depths (along the reference optical axis) of the reference-source matches that pass every check.

    Returns:
        (P,) float64 positive depths, scene units (empty when nothing passes).
    """
    return _triangulate(ref, src, f_ref, f_src, config)[0]


def _triangulate(ref: Frame, src: Frame, f_ref: Features, f_src: Features,
                 config: FeatureRangeConfig) -> tuple[np.ndarray, int]:
    """:func:`triangulate_pair`'s depths and the number of matches that failed only the parallax test."""
    pairs = match_features(f_ref, f_src, config.ratio)
    if len(pairs) == 0:
        return np.zeros(0), 0
    xy_r, xy_s = f_ref.xy[pairs[:, 0]], f_src.xy[pairs[:, 1]]
    scale = max(ref.hw) / min(config.max_dim, max(ref.hw))  # thresholds are in reduced-image pixels
    keep = _epipolar_distance(ref, src, xy_r, xy_s) <= config.max_epipolar_px * scale
    if not keep.any():
        return np.zeros(0), 0
    xy_r, xy_s = xy_r[keep], xy_s[keep]
    X = cv2.triangulatePoints(_projection(ref), _projection(src), xy_r.T.copy(), xy_s.T.copy())
    with np.errstate(divide="ignore", invalid="ignore"):
        world = (X[:3] / X[3]).T  # (P, 3)
    ok = np.isfinite(world).all(axis=1)
    depths = np.full(len(world), np.nan)
    err_max = np.zeros(len(world))
    for frame, xy in ((ref, xy_r), (src, xy_s)):
        cam_T_world = invert_pose(frame.world_T_cam)
        pts = world @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
        ok &= pts[:, 2] > 0
        with np.errstate(divide="ignore", invalid="ignore"):
            proj = pts @ frame.K.T
            uv = proj[:, :2] / proj[:, 2:3]
        err_max = np.maximum(err_max, np.linalg.norm(uv - xy, axis=1))
        if frame is ref:
            depths = pts[:, 2]
    ok &= err_max <= config.max_reprojection_px * scale
    ray_r = world - ref.world_T_cam[:3, 3]
    ray_s = world - src.world_T_cam[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        cos = np.sum(ray_r * ray_s, axis=1) / (np.linalg.norm(ray_r, axis=1) * np.linalg.norm(ray_s, axis=1))
    ok &= np.isfinite(depths)
    wide = np.degrees(np.arccos(np.clip(np.nan_to_num(cos, nan=1.0), -1.0, 1.0))) >= config.min_parallax_deg
    return depths[ok & wide], int(np.count_nonzero(ok & ~wide))


def range_from_depths(depths: np.ndarray, config: FeatureRangeConfig,
                      low_parallax: float = float("nan")) -> FeatureRange | None:
    """Robust range of point depths (percentiles and margins; None when fewer than ``min_points``).

    Args:
        depths: (P,) point depths; non-finite and non-positive ones are ignored.
        low_parallax: share of matches that failed only the parallax test (NaN: not known, taken as 0).
    """
    d = np.asarray(depths, dtype=np.float64)
    d = d[np.isfinite(d) & (d > 0)]
    if d.size < config.min_points:
        return None
    lo, med, hi = np.percentile(d, [config.low_percentile, 50.0, config.high_percentile])
    far = config.far_margin_low_parallax if low_parallax > config.low_parallax_share else config.far_margin
    return FeatureRange(float(lo / (1.0 + config.margin)), float(hi * (1.0 + far)), float(med),
                        int(d.size), float(lo), float(hi), low_parallax=float(low_parallax))


class FeatureCache:
    """ORB features of recent frames by stamp and name (bounded, oldest out), and the range of a reference.

    Args:
        config: triangulation settings.
        max_frames: most frames whose features are kept (>= 2).
    """

    def __init__(self, config: FeatureRangeConfig, max_frames: int = 32) -> None:
        if max_frames < 2:
            raise ConfigError(f"max_frames must be >= 2, got {max_frames}")
        self.config = config
        self.max_frames = int(max_frames)
        self._orb = _orb(config)
        self._features: OrderedDict[tuple[int, str], Features] = OrderedDict()

    def features(self, frame: Frame) -> Features:
        """Features of ``frame`` (computed once per stamp)."""
        key = (frame.stamp_ns, frame.name)  # offline frames may share stamp 0 but not names
        cached = self._features.get(key)
        if cached is not None:
            self._features.move_to_end(key)
            return cached
        feats = detect_features(frame, self.config, self._orb)
        self._features[key] = feats
        while len(self._features) > self.max_frames:
            self._features.popitem(last=False)
        return feats

    def clear(self) -> None:
        """Forget every frame (e.g. when time jumps back)."""
        self._features.clear()

    def depths(self, ref: Frame, sources: Sequence[Frame]) -> np.ndarray:
        """(P,) depths in ``ref`` of the features triangulated against every source."""
        f_ref = self.features(ref)
        parts = [triangulate_pair(ref, src, f_ref, self.features(src), self.config)
                 for src in sources if (src.stamp_ns, src.name) != (ref.stamp_ns, ref.name)]
        return np.concatenate(parts) if parts else np.zeros(0)

    def depth_range(self, ref: Frame, sources: Sequence[Frame]) -> FeatureRange | None:
        """Depth range of ``ref`` from its matches with ``sources`` (None: too few points), with the
        largest baseline of a source that gave points."""
        f_ref = self.features(ref)
        parts, baseline, flat = [], float("nan"), 0
        for src in sources:
            if (src.stamp_ns, src.name) == (ref.stamp_ns, ref.name):
                continue
            d, n_flat = _triangulate(ref, src, f_ref, self.features(src), self.config)
            b = float(np.linalg.norm(src.world_T_cam[:3, 3] - ref.world_T_cam[:3, 3]))
            if d.size and b >= self.config.min_baseline_ratio * float(np.median(d)):
                parts.append(d)
                flat += n_flat
                baseline = b if not np.isfinite(baseline) else max(baseline, b)
        counted = sum(p.size for p in parts)
        share = flat / (flat + counted) if counted else float("nan")
        found = range_from_depths(np.concatenate(parts) if parts else np.zeros(0), self.config, share)
        return None if found is None else dataclasses.replace(found, baseline=baseline)


def estimate_frame_ranges(frames: Sequence[Frame], config: FeatureRangeConfig | None = None,
                          neighbours: int = 4) -> list[FeatureRange | None]:
    """Range of every frame of a recorded sequence, triangulated against its nearest frames in order.

    Args:
        frames: the sequence (input order is assumed to follow the camera's path).
        config: triangulation settings (default :class:`FeatureRangeConfig`).
        neighbours: frames on each side used as sources (>= 1).

    Returns:
        One :class:`FeatureRange` (or None where too few points were found) per frame.
    """
    if neighbours < 1:
        raise ConfigError(f"neighbours must be >= 1, got {neighbours}")
    cfg = config or FeatureRangeConfig()
    cache = FeatureCache(cfg, max_frames=max(2, len(frames)))
    out: list[FeatureRange | None] = []
    for i, ref in enumerate(frames):
        idx = [j for j in range(i - neighbours, i + neighbours + 1) if 0 <= j < len(frames) and j != i]
        out.append(cache.depth_range(ref, [frames[j] for j in idx]))
    return out
