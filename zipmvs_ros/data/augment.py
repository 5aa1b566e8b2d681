"""Photometric augmentation, drawn independently per view (real cameras differ frame to frame).

Per view: exposure gain, gamma, per-channel colour gain, optional Gaussian blur and additive
sensor noise. Geometry (K, poses, GT) is untouched.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch.nn import functional as F


@dataclass(frozen=True)
class PhotometricAugment:
    """Ranges of the per-view draws (uniform)."""

    gain: tuple[float, float] = (0.7, 1.3)
    gamma: tuple[float, float] = (0.8, 1.25)
    colour: tuple[float, float] = (0.9, 1.1)
    blur_probability: float = 0.25
    blur_sigma: tuple[float, float] = (0.3, 1.2)
    noise_sigma: tuple[float, float] = (0.0, 0.02)

    def __call__(self, images: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
        """images (V, 3, H, W) in [0, 1] -> augmented (V, 3, H, W) in [0, 1]."""
        views = []
        for img in images:
            x = img.clamp(0.0, 1.0) ** float(rng.uniform(*self.gamma))
            scale = float(rng.uniform(*self.gain)) * torch.tensor(rng.uniform(*self.colour, size=3), dtype=x.dtype)
            x = x * scale.view(3, 1, 1)
            if rng.random() < self.blur_probability:
                x = gaussian_blur(x, float(rng.uniform(*self.blur_sigma)))
            sigma = float(rng.uniform(*self.noise_sigma))
            if sigma > 0:
                noise = torch.from_numpy(rng.standard_normal(size=tuple(x.shape)).astype(np.float32)).to(x.dtype)
                x = x + sigma * noise
            views.append(x.clamp(0.0, 1.0))
        return torch.stack(views)


def gaussian_blur(image: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian blur of a (C, H, W) image (radius 3 sigma, reflect padding)."""
    radius = max(1, int(np.ceil(3.0 * sigma)))
    t = torch.arange(-radius, radius + 1, dtype=image.dtype)
    kernel = torch.exp(-0.5 * (t / sigma) ** 2)
    kernel = kernel / kernel.sum()
    c = image.shape[0]
    x = F.pad(image[None], (radius, radius, radius, radius), mode="reflect")
    x = F.conv2d(x, kernel.view(1, 1, 1, -1).expand(c, 1, 1, -1), groups=c)
    x = F.conv2d(x, kernel.view(1, 1, -1, 1).expand(c, 1, -1, 1), groups=c)
    return x[0]
