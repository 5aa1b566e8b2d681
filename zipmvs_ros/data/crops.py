"""Random crops of full-size training samples, so training sees inference-scale pixels.

A crop keeps the camera: the reference window is cut from the full image and the principal
point shifted by the window's corner; each source gets its own window of the same size, centred
where the reference window's centre point (at the window's median GT depth) projects into it,
so the sources still see what the reference window sees. Disparities, blur and texture stay at
the full image's pixel scale. :class:`data.training_set.CropAugmentDataset` adds a random rescale
(a window of size hw / f cut with :func:`random_crop`, then :func:`resize_sample` to hw).

Samples are the dicts of :mod:`zipmvs_ros.data.training_set`.
"""
from __future__ import annotations

import numpy as np
import torch
from torch.nn import functional as F

from zipmvs_ros.errors import ConfigError

#: A reference window must hold at least this share of valid GT pixels (else it is redrawn).
MIN_VALID_SHARE: float = 0.3
_TRIES: int = 8


def resize_sample(sample: dict[str, torch.Tensor], hw: tuple[int, int]) -> dict[str, torch.Tensor]:
    """Resize every view to ``hw`` (images bilinear, antialiased when shrinking; GT nearest; K
    scaled per axis)."""
    _, _, h, w = sample["images"].shape
    nh, nw = int(hw[0]), int(hw[1])
    if (nh, nw) == (h, w):
        return sample
    out = dict(sample)
    out["images"] = F.interpolate(sample["images"], size=(nh, nw), mode="bilinear", align_corners=False,
                                  antialias=nh < h or nw < w).clamp(0.0, 1.0)
    sx, sy = nw / w, nh / h
    K = sample["intrinsics"].clone()
    # Pixel centres at integers: x' = (x + 0.5) * s - 0.5.
    K[:, 0, 0] *= sx
    K[:, 0, 2] = (K[:, 0, 2] + 0.5) * sx - 0.5
    K[:, 1, 1] *= sy
    K[:, 1, 2] = (K[:, 1, 2] + 0.5) * sy - 0.5
    out["intrinsics"] = K
    depth = F.interpolate(sample["depth_gt"][None, None], size=(nh, nw), mode="nearest")[0, 0]
    out["depth_gt"] = depth
    out["mask"] = depth > 0
    return out


def _source_corner(sample: dict[str, torch.Tensor], view: int, center_xy: tuple[float, float], depth: float,
                   hw: tuple[int, int]) -> tuple[int, int]:
    """Top-left corner (y0, x0) of the window in ``view`` centred on the projected point."""
    K = sample["intrinsics"].double()
    poses = sample["world_T_cam"].double()
    ray = torch.linalg.inv(K[0]) @ torch.tensor([center_xy[0], center_xy[1], 1.0], dtype=torch.float64)
    world = poses[0] @ torch.cat([ray * depth, torch.ones(1, dtype=torch.float64)])
    cam = torch.linalg.inv(poses[view]) @ world
    _, _, h, w = sample["images"].shape
    if cam[2] <= 1e-6:
        x, y = center_xy
    else:
        uv = K[view] @ cam[:3]
        x, y = float(uv[0] / uv[2]), float(uv[1] / uv[2])
    y0 = int(round(y - (hw[0] - 1) / 2.0))
    x0 = int(round(x - (hw[1] - 1) / 2.0))
    return min(max(y0, 0), h - hw[0]), min(max(x0, 0), w - hw[1])


def random_crop(sample: dict[str, torch.Tensor], hw: tuple[int, int], rng: np.random.Generator) -> dict[str, torch.Tensor]:
    """Cut an (H, W) = ``hw`` window from every view (see the module docstring).

    Args:
        sample: full-size sample, images (V, 3, Hf, Wf) with Hf >= H and Wf >= W.
        hw: window size.
        rng: random generator (reference window position).

    Returns:
        A sample of size ``hw`` with shifted intrinsics and the same depth bracket.
    """
    v, _, h, w = sample["images"].shape
    ch, cw = int(hw[0]), int(hw[1])
    if ch > h or cw > w:
        raise ConfigError(f"crop {ch}x{cw} is larger than the sample {h}x{w}")
    mask = sample["mask"]
    best: tuple[float, int, int] = (-1.0, 0, 0)
    for _ in range(_TRIES):
        y0, x0 = int(rng.integers(0, h - ch + 1)), int(rng.integers(0, w - cw + 1))
        share = float(mask[y0 : y0 + ch, x0 : x0 + cw].float().mean())
        if share > best[0]:
            best = (share, y0, x0)
        if share >= MIN_VALID_SHARE:
            break
    _, y0, x0 = best
    window_depth = sample["depth_gt"][y0 : y0 + ch, x0 : x0 + cw]
    valid = window_depth[window_depth > 0]
    depth = float(valid.median()) if valid.numel() else float(torch.sqrt(sample["depth_min"] * sample["depth_max"]))
    center = (x0 + (cw - 1) / 2.0, y0 + (ch - 1) / 2.0)
    corners = [(y0, x0)] + [_source_corner(sample, i, center, depth, (ch, cw)) for i in range(1, v)]
    images = torch.stack([sample["images"][i, :, cy : cy + ch, cx : cx + cw] for i, (cy, cx) in enumerate(corners)])
    K = sample["intrinsics"].clone()
    for i, (cy, cx) in enumerate(corners):
        K[i, 0, 2] -= cx
        K[i, 1, 2] -= cy
    out = dict(sample)
    out.update(
        images=images.contiguous(),
        intrinsics=K,
        depth_gt=sample["depth_gt"][y0 : y0 + ch, x0 : x0 + cw].contiguous(),
        mask=mask[y0 : y0 + ch, x0 : x0 + cw].contiguous(),
    )
    return out
