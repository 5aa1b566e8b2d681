"""Depth-map accuracy metrics (numpy): absolute/relative error and inlier ratios."""
from __future__ import annotations

import numpy as np

THRESHOLDS = (0.01, 0.02, 0.05)


def depth_metrics(
    pred: np.ndarray,
    gt: np.ndarray,
    valid: np.ndarray | None = None,
    confidence: np.ndarray | None = None,
    conf_threshold: float = 0.5,
) -> dict[str, float]:
    """Metrics of one or many depth maps on valid GT pixels.

    Args:
        pred, gt: (..., H, W) depths; gt <= 0 or non-finite counts as invalid.
        valid: optional extra mask (..., H, W).
        confidence: optional (..., H, W); adds the same metrics on pixels with confidence above
            ``conf_threshold`` (prefixed "conf_") and the share of valid pixels kept.

    Returns:
        dict with n_valid, mae, abs_rel, within_1pct, within_2pct, within_5pct (shares in [0, 1])
        and, with confidence, conf_* and conf_kept.
    """
    pred = np.asarray(pred, dtype=np.float64)
    gt = np.asarray(gt, dtype=np.float64)
    mask = np.isfinite(gt) & (gt > 0)
    if valid is not None:
        mask &= np.asarray(valid, dtype=bool)
    out = _metrics(pred, gt, mask)
    if confidence is not None:
        keep = mask & (np.asarray(confidence) > conf_threshold)
        conf = _metrics(pred, gt, keep)
        out.update({f"conf_{k}": v for k, v in conf.items()})
        out["conf_kept"] = float(keep.sum() / max(mask.sum(), 1))
    return out


def _metrics(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    n = int(mask.sum())
    if n == 0:
        nan = float("nan")
        return {"n_valid": 0, "mae": nan, "abs_rel": nan, **{_name(t): nan for t in THRESHOLDS}}
    p = pred[mask]
    g = gt[mask]
    err = np.abs(np.where(np.isfinite(p), p, np.inf) - g)
    rel = err / g
    finite = np.isfinite(err)
    out = {
        "n_valid": n,
        "mae": float(err[finite].mean()) if finite.any() else float("nan"),
        "abs_rel": float(rel[finite].mean()) if finite.any() else float("nan"),
    }
    for t in THRESHOLDS:
        out[_name(t)] = float((rel < t).mean())
    return out


def _name(threshold: float) -> str:
    return f"within_{round(threshold * 100)}pct"
