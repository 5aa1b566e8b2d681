"""Where is precision lost? Per-stage accuracy and the counterfactuals that say which stage caps it.

For each sample (a training-set dict with GT depth) the network runs as trained and with one
input replaced, and every depth map is compared with GT at the input resolution (each level's
depth nearest-upsampled, as ``zipmvs-eval`` scores the refined output):

* ``stages``: share within 1 / 2 / 5 / 10 % of level 3, level 2, level 1 (nearest), level 1
  bilinearly upsampled (the refinement bypassed) and the refined output;
* ``oracle``: per fine level, the share where the hypothesis nearest GT is within 1 / 2 / 5 %
  ("was the right depth on offer") and where GT lies inside the hypotheses' span;
* ``counterfactual``: the network with the centre of level 2 or of level 1 replaced by GT (what
  the finer stages reach from a perfect start), and with level 1's centre *and* its speculative
  hypothesis at GT (all five hypotheses symmetric about the truth);
* ``interval``: level 1's DDR half-span and its centre error, both relative to GT depth
  (quantiles), and the share of pixels whose centre error exceeds the half-span (out of reach);
* ``bracketed``: on level-1 pixels whose GT lies between two adjacent hypotheses, the gap between
  them and the regressed error, both relative (quantiles), and the share within 2 %;
* ``recovery``: level-1 pixels binned by their centre's relative error (:data:`CENTRE_ERROR_BINS`),
  and per bin the pixels' share, level 1's within 2 %, the GDS hypothesis's within 2 % and the
  nearest hypothesis's within 2 % (oracle): whether level 1 refines good centres (below 2 %) or
  recovers from off ones (2-8 %), and whether the right depth was on offer there;
* ``recovery_level2``: the same for level 2 at its own size, its centre being level 3's depth
  (bilinear), binned by :data:`CENTRE_ERROR_BINS_LEVEL2` (level 3 is often far more than 8 % off);
* ``ceiling``: what a perfect stage would give, from GT alone: GT at level 1's size brought back
  (nearest) to the input size ("level1_resolution"), and GT at level 2's size upsampled to level
  1's as the centre is (``bilinear``, the paper's U) or with ``nearest``, scored against GT at
  level 1's size on pixels whose upsampling support has GT ("centre_bilinear", "centre_nearest");
* ``sensitivity``: level 1 and the refined output when one part of the network is perturbed
  without GT: a level's DDR offsets from the centre scaled by 0.7 or 1.4 (a narrower or wider
  interval, ``interval_level<l>_x<f>``), and BatchNorm normalising with each image's own
  statistics instead of the running ones (``batchnorm_per_image``). A large change on held-back
  scenes that the training scenes do not share says the scenes' score is fragile there, not
  that the perturbation is better;
* ``slots``: with every level-1 hypothesis symmetric about GT, the share of pixels whose most
  probable hypothesis is each sorted slot and the mean probability per slot (slot 2 is GT: a
  regulariser that reads the cost puts most mass there).

Pixels are pooled per dataset group, as ``trainer.evaluate_dataset`` scores a validation set.
"""
from __future__ import annotations

import math
from contextlib import ExitStack, contextmanager
from typing import Iterable, Iterator

import numpy as np
import torch
from torch.nn import functional as F

from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.hypotheses import clamp_inverse_to_range
from zipmvs_ros.model.layers import batchnorm_layers
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.training.speculator_report import speculation_replaced_by_input
from zipmvs_ros.training.trainer import forward_batch

THRESHOLDS = (0.01, 0.02, 0.05, 0.10)
QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9)
STAGES = ("level3", "level2", "level1", "level1_bilinear", "refined")
COUNTERFACTUALS = ("gt_centre_level2", "gt_centre_level1", "gt_centre_and_speculation_level1")
#: Edges of the centre-error bins of ``recovery`` (relative; the last bin is open).
CENTRE_ERROR_BINS = (0.0, 0.005, 0.01, 0.02, 0.04, 0.08)
#: Edges of the bins of ``recovery_level2`` (level 2's centre is level 3's depth).
CENTRE_ERROR_BINS_LEVEL2 = (0.0, 0.01, 0.02, 0.04, 0.08, 0.16)
#: Factors on the DDR offsets of the interval sensitivities (both fine levels, one at a time).
INTERVAL_FACTORS = (0.7, 1.4)
#: (name, level, factor) of each interval sensitivity.
INTERVAL_SENSITIVITIES = tuple((f"interval_level{lvl}_x{f}", lvl, f) for lvl in (1, 2) for f in INTERVAL_FACTORS)
SENSITIVITIES = tuple(name for name, _, _ in INTERVAL_SENSITIVITIES) + ("batchnorm_per_image",)


def _at(x: torch.Tensor, size: tuple[int, int], mode: str = "nearest") -> torch.Tensor:
    """Resample (B, C, h, w) to ``size``."""
    if tuple(x.shape[2:]) == tuple(size):
        return x
    if mode == "nearest":
        return F.interpolate(x, size=size, mode="nearest")
    return F.interpolate(x, size=size, mode=mode, align_corners=False)


@contextmanager
def centre_replaced_by_gt(model: ZipMVS, level: int, depth_gt: torch.Tensor) -> Iterator[None]:
    """Within the block, level ``level``'s DDR and GDS receive GT (nearest-resampled to the level)
    as the upsampled previous depth wherever GT is valid (> 0); elsewhere the network's own.

    Args:
        level: 2 or 1.
        depth_gt: (B, 1, H, W) GT depth, 0 where unknown.
    """
    if level not in (1, 2):
        raise ConfigError(f"the centre exists at levels 2 and 1, not {level}")

    def replaced(depth_up: torch.Tensor) -> torch.Tensor:
        gt = _at(depth_gt, tuple(depth_up.shape[2:])).to(depth_up.dtype)
        return torch.where(gt > 0, gt, depth_up)

    handles = [model.ddr[str(level)].register_forward_pre_hook(lambda _m, args: (replaced(args[0]),) + tuple(args[1:]))]
    if str(level) in model.gds:
        handles.append(model.gds[str(level)].register_forward_pre_hook(
            lambda _m, args: (args[0], replaced(args[1])) + tuple(args[2:])))
    try:
        yield
    finally:
        for handle in handles:
            handle.remove()


@contextmanager
def interval_scaled(model: ZipMVS, level: int, factor: float) -> Iterator[None]:
    """Within the block, level ``level``'s DDR hypotheses sit ``factor`` times as far from the
    centre in inverse depth (a narrower interval for factor < 1), clamped to the depth range
    again. Equal to scaling theta_l except where the range clamp had already acted.

    Args:
        level: 2 or 1.
        factor: > 0.
    """
    if level not in (1, 2):
        raise ConfigError(f"DDR intervals exist at levels 2 and 1, not {level}")
    if not factor > 0:
        raise ConfigError(f"the interval factor must be positive, got {factor}")

    def scaled(_module: torch.nn.Module, args: tuple, output: tuple[torch.Tensor, torch.Tensor]) -> tuple:
        hypotheses, coeff = output  # (B, n, H, W), (B, 1, H, W)
        depth_up, d_min, d_max = args[0], args[2], args[3]
        inv_c = 1.0 / depth_up.clamp_min(1e-6)
        inv = inv_c + factor * (1.0 / hypotheses - inv_c)
        return 1.0 / clamp_inverse_to_range(inv, d_min.to(inv.dtype), d_max.to(inv.dtype)), coeff

    handle = model.ddr[str(level)].register_forward_hook(scaled)
    try:
        yield
    finally:
        handle.remove()


@contextmanager
def batchnorm_per_image(model: ZipMVS) -> Iterator[None]:
    """Within the block every BatchNorm normalises with the statistics of the tensor it sees
    (the running statistics untouched) and the fused CPU kernels (which fold BatchNorm) are off."""
    norms = batchnorm_layers(model)
    saved = [(m.training, m.track_running_stats) for m in norms]
    kernels = model.use_cpu_kernels
    model.use_cpu_kernels = False
    for m in norms:
        m.track_running_stats = False
        m.train()
    try:
        yield
    finally:
        model.use_cpu_kernels = kernels
        for m, (training, track) in zip(norms, saved):
            m.track_running_stats = track
            m.train(training)


def _np(x: torch.Tensor) -> np.ndarray:
    """A tensor's values as a float64 numpy array on the host."""
    return x.double().cpu().numpy()


def _rel(depth: torch.Tensor, gt: torch.Tensor, valid: torch.Tensor) -> np.ndarray:
    """Relative error |d - gt| / gt on valid pixels, float64 (n,)."""
    return _np(((depth - gt).abs() / gt.clamp_min(1e-9))[valid])


def within_shares(rel: np.ndarray, thresholds: Iterable[float] = THRESHOLDS) -> dict[str, float]:
    """{"within_1pct": share of ``rel`` below 0.01, ...} for each threshold (NaN when empty)."""
    return {f"within_{round(100 * t)}pct": float((rel < t).mean()) if rel.size else float("nan") for t in thresholds}


def _quantiles(x: np.ndarray) -> dict[str, float]:
    if x.size == 0:
        return {f"q{round(100 * q)}": float("nan") for q in QUANTILES}
    return {f"q{round(100 * q)}": float(v) for q, v in zip(QUANTILES, np.quantile(x, QUANTILES))}


class _Pool:
    """Per-key lists of arrays, concatenated at the end."""

    def __init__(self) -> None:
        self.parts: dict[str, list[np.ndarray]] = {}

    def add(self, key: str, values: np.ndarray) -> None:
        self.parts.setdefault(key, []).append(values)

    def get(self, key: str) -> np.ndarray:
        parts = self.parts.get(key, [])
        return np.concatenate(parts) if parts else np.zeros(0)


def _sample_stats(model: ZipMVS, batch: dict[str, torch.Tensor], pool: _Pool) -> None:
    """Add one sample's pixels to ``pool`` (the keys of :func:`precision_budget`'s report)."""
    gt = batch["depth_gt"][:, None].float()
    valid = gt > 0
    size = tuple(gt.shape[2:])
    out = forward_batch(model, batch)
    for level in (3, 2, 1):
        pool.add(f"stage/level{level}", _rel(_at(out.levels[level].depth, size), gt, valid))
    pool.add("stage/level1_bilinear", _rel(_at(out.levels[1].depth, size, "bilinear"), gt, valid))
    pool.add("stage/refined", _rel(out.depth, gt, valid))

    for level in (2, 1):
        hyp = _at(out.levels[level].hypotheses, size)
        best = (hyp - gt).abs().min(dim=1, keepdim=True).values
        pool.add(f"oracle/level{level}/best", _np((best / gt.clamp_min(1e-9))[valid]))
        in_span = (hyp[:, :1] <= gt) & (gt <= hyp[:, -1:])
        pool.add(f"oracle/level{level}/in_span", _np(in_span[valid]))

    # Level 2 at its own resolution, binned by its centre's (level 3's) error.
    lvl2 = out.levels[2]
    h2 = tuple(lvl2.depth.shape[2:])
    gt2 = _at(gt, h2)
    v2 = gt2 > 0
    centre2 = _at(out.levels[3].depth, h2, "bilinear")
    pool.add("recovery2/centre_error", _rel(centre2, gt2, v2))
    pool.add("recovery2/level", _rel(lvl2.depth, gt2, v2))
    if lvl2.speculative is not None:
        pool.add("recovery2/speculative", _rel(lvl2.speculative, gt2, v2))
    nearest2 = (lvl2.hypotheses - gt2).abs().min(dim=1, keepdim=True).values
    pool.add("recovery2/oracle", _np((nearest2 / gt2.clamp_min(1e-9))[v2]))

    # Level 1 at its own resolution: interval vs centre error, bracketed pixels.
    lvl1 = out.levels[1]
    h1 = tuple(lvl1.depth.shape[2:])
    gt1 = _at(gt, h1)
    v1 = gt1 > 0
    centre = _at(out.levels[2].depth, h1, "bilinear")
    hyp1 = lvl1.hypotheses
    half_span = (hyp1[:, -1:] - hyp1[:, :1]) / 2
    pool.add("interval/half_span", _np((half_span / gt1.clamp_min(1e-9))[v1]))
    centre_err = (centre - gt1).abs() / gt1.clamp_min(1e-9)
    pool.add("interval/centre_error", _np(centre_err[v1]))
    reach = torch.where(gt1 >= centre, hyp1[:, -1:] - centre, centre - hyp1[:, :1])
    pool.add("interval/out_of_reach", _np(((gt1 - centre).abs() > reach)[v1]))
    pool.add("recovery/level1", _rel(lvl1.depth, gt1, v1))
    if lvl1.speculative is not None:
        pool.add("recovery/speculative", _rel(lvl1.speculative, gt1, v1))
    nearest = (hyp1 - gt1).abs().min(dim=1, keepdim=True).values
    pool.add("recovery/oracle", _np((nearest / gt1.clamp_min(1e-9))[v1]))
    below = (hyp1 <= gt1).sum(dim=1, keepdim=True)  # index of the first hypothesis above GT
    inside = v1 & (below > 0) & (below < hyp1.shape[1])
    upper = below.clamp(1, hyp1.shape[1] - 1)
    gap = (hyp1.gather(1, upper) - hyp1.gather(1, upper - 1)) / gt1.clamp_min(1e-9)
    pool.add("bracketed/inside", _np(inside[v1]))
    pool.add("bracketed/gap", _np(gap[inside]))
    pool.add("bracketed/error", _rel(lvl1.depth, gt1, inside))

    # Ceilings from GT alone: level 1's resolution, and level 2's depth as level 1's centre.
    gt1_back = _at(gt1, size)
    pool.add("ceiling/level1_resolution", _rel(gt1_back, gt, valid & (gt1_back > 0)))
    gt2 = _at(gt, tuple(out.levels[2].depth.shape[2:]))
    support = _at((gt2 > 0).to(gt2.dtype), h1, "bilinear") > 0.999
    for mode in ("bilinear", "nearest"):
        pool.add(f"ceiling/centre_{mode}", _rel(_at(gt2, h1, mode), gt1, v1 & support))

    for name, level, symmetric in (("gt_centre_level2", 2, False), ("gt_centre_level1", 1, False),
                                   ("gt_centre_and_speculation_level1", 1, True)):
        with ExitStack() as stack:
            stack.enter_context(centre_replaced_by_gt(model, level, gt))
            if symmetric and model.config.use_gds:
                stack.enter_context(speculation_replaced_by_input(model))
            cf = forward_batch(model, batch)
        for stage_level in (2, 1):
            if stage_level <= level:
                pool.add(f"cf/{name}/level{stage_level}", _rel(_at(cf.levels[stage_level].depth, size), gt, valid))
        pool.add(f"cf/{name}/refined", _rel(cf.depth, gt, valid))
        if symmetric:
            prob = cf.levels[1].probability
            v = v1[:, 0]
            winner = prob.argmax(dim=1)[v]
            pool.add("slots/argmax", _np(winner))
            for j in range(prob.shape[1]):
                pool.add(f"slots/probability/{j}", _np(prob[:, j][v]))

    managers = [(name, interval_scaled(model, level, factor)) for name, level, factor in INTERVAL_SENSITIVITIES]
    for name, manager in managers + [("batchnorm_per_image", batchnorm_per_image(model))]:
        with manager:
            sv = forward_batch(model, batch)
        pool.add(f"sens/{name}/level1", _rel(_at(sv.levels[1].depth, size), gt, valid))
        pool.add(f"sens/{name}/refined", _rel(sv.depth, gt, valid))


def _recovery(pool: _Pool, level: int = 1) -> list[dict[str, float]]:
    """Per centre-error bin of ``level`` (1 or 2): [lo, hi) edges (hi None for the last, open bin),
    share of pixels, and the within-2 % shares of the level's depth (key ``level<l>_within_2pct``),
    the GDS hypothesis (NaN without GDS) and the nearest hypothesis."""
    if level == 1:
        keys, bins = ("interval/centre_error", "recovery/level1", "recovery/oracle", "recovery/speculative"), CENTRE_ERROR_BINS
    else:
        keys, bins = tuple(f"recovery2/{k}" for k in ("centre_error", "level", "oracle", "speculative")), CENTRE_ERROR_BINS_LEVEL2
    centre, level_err, oracle, spec = (pool.get(k) for k in keys)
    edges = list(bins) + [float("inf")]
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:]):
        inside = (centre >= lo) & (centre < hi)
        n = int(inside.sum())

        def within_2(err: np.ndarray) -> float:
            return float((err[inside] < 0.02).mean()) if n and err.size == centre.size else float("nan")

        # The last bin is open: its upper edge is None (JSON null), not infinity.
        rows.append({"centre_error_from": lo, "centre_error_to": hi if math.isfinite(hi) else None,
                     "share": float(inside.mean()) if centre.size else 0.0,
                     f"level{level}_within_2pct": within_2(level_err), "speculative_within_2pct": within_2(spec),
                     "oracle_within_2pct": within_2(oracle)})
    return rows


def _group_report(pool: _Pool, hypotheses: int) -> dict[str, object]:
    report: dict[str, object] = {"pixels": int(pool.get("stage/refined").size)}
    report["stages"] = {s: within_shares(pool.get(f"stage/{s}")) for s in STAGES}
    report["oracle"] = {
        f"level{lvl}": {**{f"best_{k}": v
                           for k, v in within_shares(pool.get(f"oracle/level{lvl}/best"), THRESHOLDS[:3]).items()},
                        "gt_in_span": float(pool.get(f"oracle/level{lvl}/in_span").mean())}
        for lvl in (2, 1)
    }
    report["counterfactual"] = {
        name: {key.split("/")[-1]: within_shares(pool.get(key))
               for key in sorted(pool.parts) if key.startswith(f"cf/{name}/")}
        for name in COUNTERFACTUALS
    }
    report["sensitivity"] = {
        name: {stage: within_shares(pool.get(f"sens/{name}/{stage}")) for stage in ("level1", "refined")}
        for name in SENSITIVITIES
    }
    report["ceiling"] = {k: within_shares(pool.get(f"ceiling/{k}"))
                         for k in ("level1_resolution", "centre_bilinear", "centre_nearest")}
    report["interval"] = {
        "half_span_rel": _quantiles(pool.get("interval/half_span")),
        "centre_error_rel": _quantiles(pool.get("interval/centre_error")),
        "out_of_reach": float(pool.get("interval/out_of_reach").mean()),
    }
    report["recovery"] = _recovery(pool)
    report["recovery_level2"] = _recovery(pool, level=2)
    err = pool.get("bracketed/error")
    report["bracketed"] = {
        "share_of_pixels": float(pool.get("bracketed/inside").mean()),
        "gap_rel": _quantiles(pool.get("bracketed/gap")),
        "error_rel": _quantiles(err),
        **within_shares(err, THRESHOLDS[:3]),
    }
    winner = pool.get("slots/argmax")
    if winner.size:
        report["slots"] = {
            "argmax_share": [float((winner == j).mean()) for j in range(hypotheses)],
            "mean_probability": [float(pool.get(f"slots/probability/{j}").mean()) for j in range(hypotheses)],
        }
    return report


def precision_budget(
    model: ZipMVS, samples: Iterable[tuple[str, dict[str, torch.Tensor]]], device: str = "cpu"
) -> dict[str, dict[str, object]]:
    """The report of the module docstring, one entry per sample group.

    Args:
        model: the network (put in eval mode here).
        samples: (group name, training-set dict with ``depth_gt``) pairs; tensors unbatched.
        device: where to run.

    Returns:
        {group: {"pixels", "stages", "oracle", "counterfactual", "sensitivity", "ceiling", "interval",
        "recovery", "recovery_level2", "bracketed", "slots"}}.
    """
    model.eval()
    pools: dict[str, _Pool] = {}
    with torch.inference_mode():
        for group, sample in samples:
            batch = {k: v.unsqueeze(0).to(device) for k, v in sample.items()}
            if not bool((batch["depth_gt"] > 0).any()):
                raise ConfigError(f"a {group} sample has no valid GT pixel")
            _sample_stats(model, batch, pools.setdefault(group, _Pool()))
    if not pools:
        raise ConfigError("no samples to analyse")
    return {group: _group_report(pool, model.config.hypotheses_at(1)) for group, pool in pools.items()}


__all__ = ["precision_budget", "within_shares", "centre_replaced_by_gt", "interval_scaled", "batchnorm_per_image",
           "THRESHOLDS", "STAGES", "COUNTERFACTUALS", "SENSITIVITIES", "CENTRE_ERROR_BINS",
           "CENTRE_ERROR_BINS_LEVEL2"]
