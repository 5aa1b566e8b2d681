"""Synthetic multi-view stereo samples and camera sequences with exact ground-truth depth.

Public API (other modules code against these):

* :class:`SceneSample`, :func:`make_sample` — one reference view plus best-first source views.
* :func:`render_sequence` — a continuous camera trajectory through one scene (e.g. for a bag).
* :data:`HELDOUT_SEEDS`, :func:`is_heldout`, :func:`training_seeds` — the seed split.

Everything is a pure function of the seed: scenes, cameras, lighting and sensor noise are drawn
from ``numpy.random.default_rng(seed)``. Families: "space" (ISS-like station on a black
background, NaN depth there), "ground" (robot in a walled yard), "object" (DTU-like tabletop);
"mixed" picks one of them from ``seed % 3``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.render import Scene, ViewLighting, render_view
from zipmvs_ros.data.scenes import (
    Placement, build_ground, build_object, build_space, pose, random_unit, rotation,
)
from zipmvs_ros.data.textures import PhotoLibrary

FAMILIES: tuple[str, ...] = ("space", "ground", "object")
MOTIONS: tuple[str, ...] = ("orbit", "forward", "sideways")
#: Seeds reserved for evaluation; never returned by :func:`training_seeds`.
HELDOUT_SEEDS: range = range(1_000_000, 1_000_500)
FRAME_PERIOD_NS: int = 200_000_000  #: stamp spacing of rendered sequences (0.2 s)
DEPTH_MARGIN: float = 0.05  #: relative margin of the depth bracket around the GT depth
MIN_VALID_FRACTION: float = 0.1  #: a reference view must see at least this much surface


def is_heldout(seed: int) -> bool:
    """True when ``seed`` belongs to the held-out evaluation split."""
    return int(seed) in HELDOUT_SEEDS


def training_seeds(n: int, start: int = 0) -> list[int]:
    """``n`` consecutive non-negative seeds from ``start``, skipping :data:`HELDOUT_SEEDS`."""
    if n < 0 or start < 0:
        raise ConfigError(f"training_seeds needs n >= 0 and start >= 0, got n={n}, start={start}")
    out: list[int] = []
    s = int(start)
    while len(out) < n:
        if is_heldout(s):
            s = HELDOUT_SEEDS.stop
            continue
        out.append(s)
        s += 1
    return out


@dataclass(frozen=True)
class SceneSample:
    """One MVS training/evaluation sample.

    Attributes:
        frames: reference view first, then the source views ordered best-first (smallest
            baseline first). Every frame carries ``depth_gt`` (float32, NaN where invalid).
        depth_min, depth_max: bracket of the reference view's GT depth with a 5% margin.
        family: "space", "ground" or "object".
        seed: the seed it was generated from.
    """

    frames: list[Frame]
    depth_min: float
    depth_max: float
    family: str
    seed: int


# ------------------------------------------------------------------------------------------------
# cameras
# ------------------------------------------------------------------------------------------------

def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """world_T_cam (4, 4) of an optical-frame camera (x right, y down, z forward) at ``eye``."""
    z = np.asarray(target, dtype=np.float64) - np.asarray(eye, dtype=np.float64)
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        x = np.cross(z, np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return pose(np.stack([x, y, z], axis=1), eye)


def make_intrinsics(rng: np.random.Generator, hw: tuple[int, int]) -> np.ndarray:
    """Pinhole K (3, 3) with fx = fy in [0.8, 1.2] x width and a near-central principal point."""
    h, w = hw
    f = rng.uniform(0.8, 1.2) * w
    K = np.array([[f, 0.0, (w - 1) / 2 + rng.normal(0, 0.01 * w)],
                  [0.0, f, (h - 1) / 2 + rng.normal(0, 0.01 * h)],
                  [0.0, 0.0, 1.0]])
    return K


def _orbit(center: np.ndarray, radius: float, axis: np.ndarray, start: np.ndarray, angles: np.ndarray,
           target: np.ndarray) -> list[np.ndarray]:
    """Cameras on a circle about ``axis`` through ``center``, looking at ``target``."""
    e = start - axis * np.dot(start, axis)
    e /= np.linalg.norm(e)
    f = np.cross(axis, e)
    return [look_at(center + radius * (np.cos(a) * e + np.sin(a) * f), target, axis) for a in angles]


def _linear(p0: np.ndarray, direction: np.ndarray, steps: np.ndarray, forward: np.ndarray,
            up: np.ndarray) -> list[np.ndarray]:
    """Cameras at p0 + s * direction with a fixed optical axis ``forward``."""
    return [look_at(p0 + s * direction, p0 + s * direction + forward, up) for s in steps]


def _space_cameras(rng: np.random.Generator, pl: Placement, motion: str, n: int, frac: float
                   ) -> list[np.ndarray]:
    dist = pl.radius * rng.uniform(1.05, 1.5)
    axis = random_unit(rng)
    start = random_unit(rng)
    target = pl.center + rng.normal(0.0, 0.05 * pl.radius, 3)
    k = np.arange(n, dtype=np.float64)
    if motion == "orbit":
        return _orbit(pl.center, dist, axis, start, rng.uniform(0, 2 * np.pi) + frac * k, target)
    e = start - axis * np.dot(start, axis)
    e /= np.linalg.norm(e)
    if motion == "sideways":
        tangent = np.cross(axis, e)
        steps = (k - (n - 1) / 2) * frac * dist
        return _linear(pl.center + dist * e, tangent, steps, target - (pl.center + dist * e), axis)
    far = dist * 1.3
    step = min(frac * far, (far - 1.05 * pl.radius) / max(n - 1, 1))
    return _linear(pl.center + far * e, -e, k * step, target - (pl.center + far * e), axis)


def _ground_rig(rng: np.random.Generator, motion: str, n: int, frac: float) -> list[np.ndarray]:
    height = rng.uniform(0.5, 1.5)
    pitch = rng.uniform(np.deg2rad(5.0), np.deg2rad(20.0))
    yaw = rng.uniform(0, 2 * np.pi)
    heading = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    up = np.array([0.0, 0.0, 1.0])
    depth = min(height / np.tan(pitch), 6.0)
    k = np.arange(n, dtype=np.float64)
    if motion == "orbit":
        center = np.array([0.0, 0.0, 0.0])
        r = rng.uniform(2.5, 4.0)
        target = center + np.array([0.0, 0.0, 0.3])
        angles = yaw + frac * k
        return _orbit(center + np.array([0, 0, height]), r, up, heading, angles, target)
    step = frac * depth
    steps = (k - (n - 1) / 2) * step
    if motion == "forward":
        look = heading * np.cos(pitch) - up * np.sin(pitch)
    else:
        side = np.cross(up, heading) * rng.choice([-1.0, 1.0])
        look = side * np.cos(pitch) - up * np.sin(pitch)
    return _linear(np.array([0.0, 0.0, height]), heading, steps, look, up)


def _object_cameras(rng: np.random.Generator, pl: Placement, motion: str, n: int, frac: float
                    ) -> list[np.ndarray]:
    dist = rng.uniform(0.55, 0.9)
    elev = rng.uniform(np.deg2rad(25.0), np.deg2rad(55.0))
    theta = rng.uniform(0, 2 * np.pi)
    up = np.array([0.0, 0.0, 1.0])
    target = pl.center + rng.normal(0.0, 0.02, 3)
    k = np.arange(n, dtype=np.float64)
    if motion == "orbit":
        z = dist * np.sin(elev)
        return _orbit(pl.center + np.array([0, 0, z]), dist * np.cos(elev), up, np.array([1.0, 0.0, 0.0]),
                      theta + frac * k, target)
    eye = pl.center + dist * np.array([np.cos(elev) * np.cos(theta), np.cos(elev) * np.sin(theta), np.sin(elev)])
    if motion == "sideways":
        tangent = np.array([-np.sin(theta), np.cos(theta), 0.0])
        return _linear(eye, tangent, (k - (n - 1) / 2) * frac * dist, target - eye, up)
    back = (eye - pl.center) / dist
    far = pl.center + back * dist * 1.3
    step = min(frac * dist, (dist * 1.3 - 0.45) / max(n - 1, 1))
    return _linear(far, -back, k * step, target - far, up)


def _build(rng: np.random.Generator, photos: PhotoLibrary, family: str, motion: str, n: int, frac: float
           ) -> tuple[Scene, list[np.ndarray]]:
    """Scene plus ``n`` camera poses along the trajectory."""
    if family == "space":
        scene, pl = build_space(rng, photos)
        return scene, _space_cameras(rng, pl, motion, n, frac)
    if family == "ground":
        cams = _ground_rig(rng, motion, n, frac)
        centers = np.stack([T[:3, 3] for T in cams])
        forward = np.stack([T[:3, 2] for T in cams])
        scene, _ = build_ground(rng, photos, centers, forward)
        return scene, cams
    scene, pl = build_object(rng, photos)
    return scene, _object_cameras(rng, pl, motion, n, frac)


def _check(family: str, hw: tuple[int, int], n: int, motion: str | None = None) -> None:
    if family not in FAMILIES:
        raise ConfigError(f"unknown family {family!r}; use one of {FAMILIES + ('mixed',)}")
    if motion is not None and motion not in MOTIONS:
        raise ConfigError(f"unknown motion {motion!r}; use one of {MOTIONS}")
    if len(hw) != 2 or min(int(hw[0]), int(hw[1])) < 8:
        raise ConfigError(f"hw must be (H, W) with both >= 8, got {hw}")
    if n < 2:
        raise ConfigError(f"need at least 2 views, got {n}")


def _resolve_family(seed: int, family: str) -> str:
    return FAMILIES[int(seed) % len(FAMILIES)] if family == "mixed" else family


def _jitter(rng: np.random.Generator, T: np.ndarray, pos_sigma: float, rot_sigma: float) -> np.ndarray:
    out = T.copy()
    out[:3, 3] += rng.normal(0.0, pos_sigma, 3)
    out[:3, :3] = rotation(random_unit(rng), rng.normal(0.0, rot_sigma)) @ T[:3, :3]
    return out


def _bracket(depths: list[np.ndarray]) -> tuple[float, float]:
    vals = np.concatenate([d[np.isfinite(d)] for d in depths])
    return float(vals.min() * (1.0 - DEPTH_MARGIN)), float(vals.max() * (1.0 + DEPTH_MARGIN))


def make_sample(seed: int, family: str = "mixed", hw: tuple[int, int] = (256, 320),
                n_views: int = 5) -> SceneSample:
    """Render one multi-view sample.

    Args:
        seed: determines everything (scene, cameras, lighting, noise).
        family: "space", "ground", "object" or "mixed" (chosen as FAMILIES[seed % 3]).
        hw: (H, W) image size.
        n_views: reference plus ``n_views - 1`` sources.

    Returns:
        SceneSample whose frames are the reference (middle of the trajectory) then the sources
        sorted by distance along the trajectory (best first); images (H, W, 3) uint8, depth_gt
        (H, W) float32 with NaN where no surface is hit.
    """
    fam = _resolve_family(seed, family)
    _check(fam, hw, n_views)
    hw = (int(hw[0]), int(hw[1]))
    rng = np.random.default_rng(int(seed))
    photos = PhotoLibrary()
    motion = {"space": ["orbit", "orbit", "sideways"], "ground": ["forward", "sideways", "orbit"],
              "object": ["orbit", "orbit", "sideways"]}[fam][int(rng.integers(0, 3))]
    ref = n_views // 2
    order = sorted(range(n_views), key=lambda k: (abs(k - ref), k))
    for _attempt in range(8):
        frac = rng.uniform(0.05, 0.15)
        scene, poses = _build(rng, photos, fam, motion, n_views, frac)
        K = make_intrinsics(rng, hw)
        step = float(np.linalg.norm(poses[1][:3, 3] - poses[0][:3, 3]))
        frames: list[Frame] = []
        for slot, k in enumerate(order):
            T = _jitter(rng, poses[k], 0.1 * step, 0.003)
            sun = rotation(random_unit(rng), rng.normal(0.0, 0.05)) @ scene.sun
            light = ViewLighting(sun=sun, gain=rng.uniform(0.85, 1.15), noise_sigma=rng.uniform(0.002, 0.008))
            image, depth = render_view(scene, K, T, hw, light, rng)
            if slot == 0 and np.isfinite(depth).mean() < MIN_VALID_FRACTION:
                break  # reference sees too little: draw another scene
            frames.append(Frame(image=image, K=K, world_T_cam=T, stamp_ns=k * FRAME_PERIOD_NS,
                                frame_id="camera_optical_frame", name=f"{slot:08d}", depth_gt=depth))
        if len(frames) == n_views:
            break
    else:
        raise ConfigError(f"seed {seed} ({fam}) gave no reference view with enough surface; use another seed")
    d_min, d_max = _bracket([frames[0].depth_gt])
    return SceneSample(frames=frames, depth_min=d_min, depth_max=d_max, family=fam, seed=int(seed))


def render_sequence(seed: int, family: str, n_frames: int, hw: tuple[int, int],
                    motion: str = "orbit") -> tuple[list[Frame], float, float]:
    """Render a continuous camera trajectory through one scene.

    Args:
        seed: determines the scene, trajectory, lighting and noise.
        family: "space", "ground", "object" or "mixed".
        n_frames: number of frames (>= 2).
        hw: (H, W).
        motion: "orbit", "forward" or "sideways".

    Returns:
        frames: in time order, ``stamp_ns`` spaced 0.2 s, each with ``depth_gt`` (NaN invalid);
            neighbouring frames are 2-5% of the scene depth apart, the light is fixed and the
            exposure drifts slowly.
        depth_min, depth_max: bracket of the GT depth over all frames (5% margin).
    """
    fam = _resolve_family(seed, family)
    _check(fam, hw, n_frames, motion)
    hw = (int(hw[0]), int(hw[1]))
    rng = np.random.default_rng(int(seed))
    photos = PhotoLibrary()
    frac = rng.uniform(0.02, 0.05)
    scene, poses = _build(rng, photos, fam, motion, n_frames, frac)
    K = make_intrinsics(rng, hw)
    phase = rng.uniform(0, 2 * np.pi)
    noise = rng.uniform(0.002, 0.006)
    frames = []
    for k, T in enumerate(poses):
        light = ViewLighting(sun=scene.sun, gain=1.0 + 0.08 * np.sin(0.15 * k + phase), noise_sigma=noise)
        image, depth = render_view(scene, K, T, hw, light, rng)
        frames.append(Frame(image=image, K=K, world_T_cam=T, stamp_ns=k * FRAME_PERIOD_NS,
                            frame_id="camera_optical_frame", name=f"{k:08d}", depth_gt=depth))
    if not any(np.isfinite(f.depth_gt).any() for f in frames):
        raise ConfigError(f"seed {seed} ({fam}, {motion}) sees no surface in any frame; use another seed")
    d_min, d_max = _bracket([f.depth_gt for f in frames])
    return frames, d_min, d_max
