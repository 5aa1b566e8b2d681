"""Do the photographs agree with their GT depth and poses? A hand-crafted sweep, no network.

For every reference pixel with GT depth and some texture, the source image is warped at inverse
depths 1/d = (1/d_gt)(1 + s k), k = -K..K, and compared with the reference by windowed normalised
cross-correlation (NCC) of grey values. Where images, poses, intrinsics and GT are consistent the
NCC curve peaks at k = 0 (Middlebury: the mean curve of a pair peaks within 0.1 % of GT). A pair
whose mean curve peaks elsewhere says that the photographs put the surface there: a matcher that
reads them, however good, lands that far from GT. That is a ceiling of the data on "within 2 %",
which the depth-to-depth check (:func:`data.sevenscenes.view_set_gt_agreement`) does not see:
it compares GT maps through the poses, never the images.

Per (reference, source) pair, :func:`ncc_sweep` gives the mean curve, its peak offset (vertex of a
parabola through the top three points, in relative inverse depth), its sharpness (the peak minus
the mean of the curve at +-3 steps) and the share of pixels whose own NCC maximum lies within one
step of GT.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from zipmvs_ros.core.camera import backproject, invert_pose
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.errors import InputError

#: Relative inverse-depth step of the sweep and steps each side of GT.
STEP: float = 0.01
STEPS: int = 15
#: NCC window (pixels) and the least standard deviation of grey values (0-1) in it that counts as texture.
WINDOW: int = 7
MIN_TEXTURE: float = 0.02
#: The sweep's sharpness is the peak minus the mean of the curve this many steps either side.
SHARPNESS_STEPS: int = 3


@dataclass
class NccSweep:
    """One pair's sweep. ``offsets`` and ``mean_curve`` have shape (2 * steps + 1,)."""

    offsets: np.ndarray  # relative inverse-depth offsets s * k
    mean_curve: np.ndarray  # mean NCC over the pixels kept
    peak_offset: float  # where the mean curve peaks (relative inverse depth; 0 = at GT)
    sharpness: float  # peak minus the curve's mean at +-SHARPNESS_STEPS
    pixel_argmax_within_one: float  # share of kept pixels whose own maximum is within one step of GT
    pixels: int  # pixels kept: GT, texture, inside the source at every offset
    baseline: float  # source camera centre's distance from the reference's (pose units)


def _grey(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0


def _box(x: np.ndarray, window: int) -> np.ndarray:
    return cv2.boxFilter(x, -1, (window, window), normalize=True, borderType=cv2.BORDER_REFLECT)


def windowed_ncc(a: np.ndarray, b: np.ndarray, window: int = WINDOW) -> np.ndarray:
    """NCC of two (H, W) float32 images over ``window`` x ``window`` neighbourhoods. Returns (H, W)."""
    ma, mb = _box(a, window), _box(b, window)
    va, vb = _box(a * a, window) - ma * ma, _box(b * b, window) - mb * mb
    return (_box(a * b, window) - ma * mb) / np.sqrt(np.maximum(va * vb, 1e-8))


def ncc_sweep(ref: Frame, src: Frame, step: float = STEP, steps: int = STEPS, window: int = WINDOW,
              min_texture: float = MIN_TEXTURE) -> NccSweep:
    """Sweep ``src`` around the reference's GT depth (module docstring).

    Raises:
        InputError: the reference has no GT depth, the images differ in size, or no pixel has GT,
            texture and a view into the source at every offset.
    """
    if ref.depth_gt is None:
        raise InputError(f"{ref.name}: the reference has no GT depth to sweep around")
    if ref.image.shape != src.image.shape:
        raise InputError(f"{ref.name} / {src.name}: images differ in size {ref.image.shape} vs {src.image.shape}")
    if steps < SHARPNESS_STEPS or not 0 < step * steps < 1:
        raise InputError(f"sweep needs steps >= {SHARPNESS_STEPS} and 0 < step * steps < 1, got {step} x {steps}")
    g0, gs = _grey(ref.image), _grey(src.image)
    h, w = g0.shape
    gt = np.asarray(ref.depth_gt, dtype=np.float64)
    valid = np.isfinite(gt) & (gt > 0)
    texture = np.sqrt(np.maximum(_box(g0 * g0, window) - _box(g0, window) ** 2, 0.0)) > min_texture
    rays = backproject(np.ones((h, w)), ref.K).reshape(-1, 3).T  # (3, H*W), z = 1
    src_T_ref = invert_pose(src.world_T_cam) @ np.asarray(ref.world_T_cam, dtype=np.float64)
    inv_gt = 1.0 / np.where(valid, gt, 1.0).reshape(-1)
    margin = window // 2
    keep = valid & texture
    curves = []
    offsets = step * np.arange(-steps, steps + 1)
    for offset in offsets:
        points = src_T_ref[:3, :3] @ (rays / (inv_gt * (1.0 + offset))) + src_T_ref[:3, 3:4]
        z = points[2]
        uvw = src.K @ points
        u = (uvw[0] / np.maximum(z, 1e-9)).reshape(h, w)
        v = (uvw[1] / np.maximum(z, 1e-9)).reshape(h, w)
        keep &= (z.reshape(h, w) > 0) & (u >= margin) & (u < w - 1 - margin) & (v >= margin) & (v < h - 1 - margin)
        warped = cv2.remap(gs, u.astype(np.float32), v.astype(np.float32), cv2.INTER_LINEAR)
        curves.append(windowed_ncc(g0, warped, window))
    pixels = int(keep.sum())
    if pixels == 0:
        raise InputError(f"{ref.name} / {src.name}: no pixel with GT and texture sees the source at every offset")
    per_pixel = np.stack(curves)[:, keep]  # (2 steps + 1, pixels)
    mean_curve = per_pixel.mean(axis=1)
    j = int(np.clip(mean_curve.argmax(), 1, 2 * steps - 1))
    y0, y1, y2 = mean_curve[j - 1], mean_curve[j], mean_curve[j + 1]
    curvature = y0 - 2.0 * y1 + y2
    # The vertex lies between the outer two of the three points (a flat top could put it anywhere).
    vertex = float(np.clip(0.5 * (y0 - y2) / curvature, -1.0, 1.0)) if curvature < 0 else 0.0
    sharpness = mean_curve.max() - 0.5 * (mean_curve[steps - SHARPNESS_STEPS] + mean_curve[steps + SHARPNESS_STEPS])
    argmax = per_pixel.argmax(axis=0) - steps
    return NccSweep(
        offsets=offsets, mean_curve=mean_curve, peak_offset=float(offsets[j] + vertex * step),
        sharpness=float(sharpness), pixel_argmax_within_one=float((np.abs(argmax) <= 1).mean()), pixels=pixels,
        baseline=float(np.linalg.norm(src_T_ref[:3, 3])),
    )


def view_set_photometric_agreement(frames: list[Frame], step: float = STEP, steps: int = STEPS) -> list[NccSweep]:
    """:func:`ncc_sweep` of the reference ``frames[0]`` against each source ``frames[1:]``."""
    if len(frames) < 2:
        raise InputError("a view set needs a reference and at least one source")
    return [ncc_sweep(frames[0], src, step, steps) for src in frames[1:]]


def summarise(pairs: list[NccSweep], clip: float = 0.15) -> dict[str, float]:
    """Pooled numbers of a list of pairs: median |peak offset|, the share of pairs whose peak is
    within 1 / 2 % of GT, the sharpness-weighted mean |peak offset| (offsets clipped at ``clip``,
    the sweep's reach), mean sharpness and the pixel share whose own maximum is within one step."""
    if not pairs:
        raise InputError("no pairs to summarise")
    off = np.abs(np.array([p.peak_offset for p in pairs]))
    sharp = np.array([max(p.sharpness, 0.0) for p in pairs])
    weighted = float(np.sum(sharp * np.minimum(off, clip)) / sharp.sum()) if sharp.sum() > 0 else float("nan")
    return {"pairs": len(pairs), "median_abs_peak_offset": float(np.median(off)),
            "pairs_peak_within_1pct": float((off < 0.01).mean()), "pairs_peak_within_2pct": float((off < 0.02).mean()),
            "sharpness_weighted_abs_peak_offset": weighted, "mean_sharpness": float(sharp.mean()),
            "pixel_argmax_within_one_step": float(np.average([p.pixel_argmax_within_one for p in pairs],
                                                             weights=[p.pixels for p in pairs]))}
