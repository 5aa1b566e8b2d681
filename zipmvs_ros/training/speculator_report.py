"""Does GDS's speculative hypothesis help? Statistics of the speculated depth against GT.

For levels 2 and 1, on valid GT pixels (at the level's resolution, nearest-resampled):

* ``moved``: median |spec - depth_up| / depth_up, how far the speculation leaves its input depth
  (the previous level's depth, upsampled);
* ``spec_abs_rel`` / ``input_abs_rel``: mean relative error of the speculated and of the input
  depth, and ``spec_closer``: share of pixels where the speculation is nearer GT than the input;
* ``spec_nearest``: share of pixels where the speculative hypothesis is the nearest of the level's
  hypotheses to GT (1 / n_hypotheses if it were a random one of them);
* ``spec_probability``: mean probability the regulariser gives the speculative hypothesis.

And end to end (``"final"``): the full-resolution output's abs rel and share within 2 % of GT, as
trained and with every GDS module's speculation replaced by its input depth
(:func:`speculation_replaced_by_input`: the fifth hypothesis is then a copy of the upsampled
previous depth, everything else unchanged). The difference is what the *learned* speculation adds
over a hypothesis placed at the previous estimate.
"""
from __future__ import annotations

from contextlib import contextmanager
from typing import Iterable, Iterator

import numpy as np
import torch
from torch.nn import functional as F

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.training.metrics import depth_metrics
from zipmvs_ros.model.zipmvs import ZipMVS

_KEYS = ("moved", "spec_abs_rel", "input_abs_rel", "spec_closer", "spec_nearest", "spec_probability")


@contextmanager
def speculation_replaced_by_input(model: ZipMVS) -> Iterator[None]:
    """Within the block, each GDS module's speculative depth is its input depth (the previous
    level's upsampled depth); candidates and direction probabilities are left as computed.
    Forward hooks, removed on exit."""

    def copy_input(_module: torch.nn.Module, args: tuple[torch.Tensor, ...], output: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        return (args[1],) + tuple(output[1:])

    handles = [module.register_forward_hook(copy_input) for module in model.gds.values()]
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


def _flat(depth: torch.Tensor) -> np.ndarray:
    """(n,) float64 pixels of a (1, ..., H, W) depth map, for pooling over samples."""
    return depth.detach().cpu().double().numpy().ravel()


def _level_stats(level_out: object, depth_up: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> dict[str, list[np.ndarray]]:
    spec = level_out.speculative  # type: ignore[attr-defined]
    hyps = level_out.hypotheses  # type: ignore[attr-defined]
    prob = level_out.probability  # type: ignore[attr-defined]
    spec_index = (hyps - spec).abs().argmin(dim=1, keepdim=True)  # where the spec sits after sorting
    nearest = (hyps - gt).abs().argmin(dim=1, keepdim=True)
    spec_err = (spec - gt).abs() / gt
    up_err = (depth_up - gt).abs() / gt
    m = valid
    return {
        "moved": [((spec - depth_up).abs() / depth_up)[m].numpy()],
        "spec_abs_rel": [spec_err[m].numpy()],
        "input_abs_rel": [up_err[m].numpy()],
        "spec_closer": [(spec_err < up_err)[m].float().numpy()],
        "spec_nearest": [(nearest == spec_index)[m].float().numpy()],
        "spec_probability": [torch.gather(prob, 1, spec_index)[m].numpy()],
    }


def speculator_report(model: ZipMVS, samples: Iterable[dict[str, torch.Tensor]], device: str = "cpu") -> dict[str, dict[str, float]]:
    """Speculation statistics (module docstring) pooled over ``samples`` (training-set dicts).

    Returns:
        {"level2": {...}, "level1": {...}} with the keys of the module docstring, plus
        "hypotheses" (per-pixel hypothesis count) and "pixels"; "final": abs_rel, within_2pct,
        abs_rel_input_copy, within_2pct_input_copy and pixels (full resolution).
    """
    if not model.config.use_gds:
        raise ConfigError("the model has no GDS (use_gds=False)")
    model.eval()
    pooled: dict[int, dict[str, list[np.ndarray]]] = {2: {k: [] for k in _KEYS}, 1: {k: [] for k in _KEYS}}
    final: dict[str, list[np.ndarray]] = {"learned": [], "input_copy": [], "gt": []}
    with torch.inference_mode():
        for sample in samples:
            batch = {k: v.unsqueeze(0).to(device) for k, v in sample.items()}
            inputs = (batch["images"], batch["intrinsics"], batch["world_T_cam"].double(), batch["depth_min"], batch["depth_max"])
            out = model(*inputs)
            final["gt"].append(_flat(batch["depth_gt"]))
            final["learned"].append(_flat(out.depth))
            with speculation_replaced_by_input(model):
                final["input_copy"].append(_flat(model(*inputs).depth))
            for level in (2, 1):
                lvl = out.levels[level]
                size = tuple(lvl.depth.shape[2:])
                prev = out.levels[level + 1].depth
                depth_up = F.interpolate(prev, size=size, mode="bilinear", align_corners=False).cpu()
                gt = F.interpolate(batch["depth_gt"][:, None].float(), size=size, mode="nearest").cpu()
                valid = gt > 0
                cpu_level = type(lvl)(**{k: (v.cpu() if isinstance(v, torch.Tensor) else v) for k, v in vars(lvl).items()})
                for key, values in _level_stats(cpu_level, depth_up, gt.clamp_min(1e-6), valid).items():
                    pooled[level][key].extend(values)
    report: dict[str, dict[str, float]] = {}
    for level, stats in pooled.items():
        arrays = {k: np.concatenate(v) if v else np.zeros(0) for k, v in stats.items()}
        if arrays["moved"].size == 0:
            raise ConfigError("no valid GT pixel in the samples")
        entry = {k: float(np.median(a)) if k == "moved" else float(np.mean(a)) for k, a in arrays.items()}
        entry["hypotheses"] = float(model.config.hypotheses_at(level))
        entry["pixels"] = float(arrays["moved"].size)
        report[f"level{level}"] = entry
    # Pooled over the samples' pixels, as ``trainer.evaluate_dataset`` scores a validation set.
    gt = np.concatenate(final["gt"])
    learned, copied = (depth_metrics(np.concatenate(final[k]), gt) for k in ("learned", "input_copy"))
    report["final"] = {
        "abs_rel": learned["abs_rel"],
        "within_2pct": learned["within_2pct"],
        "abs_rel_input_copy": copied["abs_rel"],
        "within_2pct_input_copy": copied["within_2pct"],
        "pixels": float(learned["n_valid"]),
    }
    return report
