"""Take the per-channel mean out of the level-1 (and level-3) features by editing biases.

Why: the group-wise correlation of features f = m + δ is m·m + m·(δ_0 + δ_i) + δ_0·δ_i. Trained
as shipped (d461594), the level-1 features carry channel means 2.4 times their spatial spread,
nearly the same on every image (docs/precision.md, session 14); the term m·δ_i(warped), which
follows the source's texture, drowns the aligned term δ_0·δ_i, and the level-1 cost does not peak
at the true depth (``training.cost_profile``). Removing m makes it peak there.

How: level-1 features are ``up(up(out1(x3)) + (out1∘lateral2)(x2)) + (out1∘lateral1)(x1)``
(``FeaturePyramid.forward``), so shifting ``lateral1.bias`` by δ shifts them by ``out1.W δ`` and
nothing else (levels 2 and 3 do not read lateral1). δ is the least-norm solution of
``out1.W δ = -m``. GDS at level 1 reads the same features; its first layers' biases absorb
``+W m`` so that it sees what it saw before (exact for its 1x1 convolutions and, for the 3x3
offset convolution, everywhere but the one-pixel border its zero padding touches). The level-1
regulariser then receives a different cost and must be retrained (and its BatchNorm statistics
re-estimated), which is the caller's job.

Level 3 has the same defect at half the strength (channel means about equal to the spread), but
its features are ``out3(x3)`` of a ReLU'd map through a bias-free 1x1 conv (PatchmatchNet's), so
no existing bias reaches them: :func:`with_coarse_feature_bias` rebuilds the network with
``ZipMVSConfig.coarse_feature_bias`` (out3 gains a zero bias, 64 weights) and
:func:`remove_level3_feature_mean` sets it to minus the mean. Only the level-3 correlation reads
those features: the view-weight network and the level-3 regulariser then need retraining.
"""
from __future__ import annotations

from dataclasses import replace
from typing import Iterable

import torch

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.zipmvs import ZipMVS


def feature_means(model: ZipMVS, images: Iterable[torch.Tensor]) -> dict[int, torch.Tensor]:
    """Average over ``images`` of every level's per-channel spatial feature mean.

    Args:
        images: (3, H, W) or (1, 3, H, W) tensors in [0, 1] (reference images of training samples).

    Returns:
        {level: (C_level,) mean feature vector} for levels 1, 2, 3.
    """
    sums: dict[int, torch.Tensor] = {}
    count = 0
    with torch.no_grad():
        for image in images:
            batch = image if image.dim() == 4 else image.unsqueeze(0)
            for level, feat in model.fpn(batch).items():
                m = feat.mean(dim=(0, 2, 3))
                sums[level] = sums[level] + m if level in sums else m
            count += 1
    if count == 0:
        raise ConfigError("feature mean: no images given")
    return {level: s / count for level, s in sorted(sums.items())}


def with_coarse_feature_bias(model: ZipMVS) -> ZipMVS:
    """A copy of ``model`` whose config has ``coarse_feature_bias`` (out3's bias zero, so the
    same function); ``model`` itself if it has it already."""
    if model.config.coarse_feature_bias:
        return model
    widened = ZipMVS(replace(model.config, coarse_feature_bias=True))
    state = model.state_dict()
    state["fpn.out3.bias"] = torch.zeros(widened.fpn.out3.out_channels, dtype=model.fpn.out3.weight.dtype)
    widened.load_state_dict(state, strict=True)
    widened.use_cpu_kernels = model.use_cpu_kernels
    return widened.to(model.fpn.out3.weight.device).train(model.training)


def remove_level3_feature_mean(model: ZipMVS, mean: torch.Tensor) -> None:
    """Edit ``model`` in place so its level-3 features are ``f - mean``; needs out3's bias
    (:func:`with_coarse_feature_bias`). mean: (C3,)."""
    out3 = model.fpn.out3
    if out3.bias is None:
        raise ConfigError("level-3 features have no bias to edit: build the model with coarse_feature_bias "
                          "(with_coarse_feature_bias)")
    if mean.shape != out3.bias.shape:
        raise ConfigError(f"level-3 feature mean must have shape {tuple(out3.bias.shape)}, got {tuple(mean.shape)}")
    with torch.no_grad():
        out3.bias -= mean.to(out3.bias.dtype)


def remove_level1_feature_mean(model: ZipMVS, mean: torch.Tensor) -> float:
    """Edit ``model`` in place so its level-1 features are ``f - mean`` (module docstring).

    Args:
        mean: (C1,) the level-1 entry of :func:`feature_means`.

    Returns:
        The residual ||out1.W δ + mean|| (0 up to rounding when out1.W has full row rank).
    """
    fpn = model.fpn
    w_out = fpn.out1.weight[:, :, 0, 0]  # (C1, C3)
    if mean.shape != (w_out.shape[0],):
        raise ConfigError(f"level-1 feature mean must have shape ({w_out.shape[0]},), got {tuple(mean.shape)}")
    if fpn.lateral1.bias is None:
        raise ConfigError("the feature pyramid's lateral1 has no bias to edit")
    mean = mean.to(w_out.dtype)
    with torch.no_grad():
        delta = torch.linalg.pinv(w_out) @ (-mean)
        fpn.lateral1.bias += delta
        if "1" in model.gds:
            gds = model.gds["1"]
            channels = mean.shape[0]
            gds.offset_conv.bias += gds.offset_conv.weight[:, :channels].sum(dim=(2, 3)) @ mean
            gds.init_x.bias += gds.init_x.weight[:, :channels, 0, 0] @ mean
            gds.gate_x.bias += gds.gate_x.weight[:, :channels, 0, 0] @ mean
        return float((w_out @ delta + mean).norm())


__all__ = ["feature_means", "remove_level1_feature_mean", "with_coarse_feature_bias",
           "remove_level3_feature_mean"]
