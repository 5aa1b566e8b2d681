"""zipmvs-plot-training: draw a run's loss curves (per level) and validation metrics as a PNG.

    zipmvs-plot-training runs/synth128 --out docs/img/loss_curve.png
The training log is RUN_DIR/train_log.jsonl, or train_log.jsonl.xz as finished runs keep it in
docs/training. Drawn with OpenCV (no plotting library): log-scale loss, smoothed over a moving window.
"""
from __future__ import annotations

import argparse
import json
import lzma
import math
from pathlib import Path

import cv2
import numpy as np

from zipmvs_ros.core.preview import save_png
from zipmvs_ros.tools.cli_common import fail, setup_logging

COLOURS = {
    "refined": (220, 50, 50),
    "level1": (50, 120, 220),
    "level2": (60, 170, 90),
    "level3": (160, 80, 200),
    "speculative1": (240, 150, 30),
    "speculative2": (120, 120, 120),
    "abs rel": (220, 50, 50),
    "share not within 2%": (50, 120, 220),
    # per validation set (runs with several sets): share of pixels not within 2 %
    "synthetic": (160, 80, 200),
    "middlebury": (220, 50, 50),
    "sevenscenes": (60, 170, 90),
    "mvsnet": (240, 150, 30),
    "validation": (50, 120, 220),
}


def validation_series(vrows: list[dict]) -> tuple[dict[str, tuple[np.ndarray, np.ndarray]], str]:
    """Curves of a val_log: abs rel and 1 - within 2 % (one set, flat records), or 1 - within 2 %
    per named set (records with one dict per set). Returns (series, panel title)."""
    vx = np.array([r["step"] for r in vrows], float)
    if vrows and "abs_rel" in vrows[0]:
        return {
            "abs rel": (vx, np.array([r["abs_rel"] for r in vrows], float)),
            "share not within 2%": (vx, np.array([1 - r["within_2pct"] for r in vrows], float)),
        }, "validation (refined depth)"
    names = [k for k, v in (vrows[0].items() if vrows else []) if isinstance(v, dict)]
    return {
        name: (vx, np.array([1 - r[name]["within_2pct"] if name in r else math.nan for r in vrows], float))
        for name in names
    }, "validation: share not within 2 % per set"


def smooth(values: np.ndarray, window: int) -> np.ndarray:
    """Moving average with a shrinking window at the start."""
    if window <= 1 or len(values) < 2:
        return values
    c = np.cumsum(np.insert(values, 0, 0.0))
    out = np.empty_like(values)
    for i in range(len(values)):
        lo = max(0, i - window + 1)
        out[i] = (c[i + 1] - c[lo]) / (i + 1 - lo)
    return out


def draw_panel(series: dict[str, tuple[np.ndarray, np.ndarray]], title: str, log_y: bool, size: tuple[int, int] = (360, 640)) -> np.ndarray:
    """One chart: series name -> (x, y). Returns (H, W, 3) uint8 RGB."""
    h, w = size
    img = np.full((h, w, 3), 255, np.uint8)
    left, right, top, bottom = 70, 230, 30, 40
    xs = np.concatenate([x for x, _ in series.values()])
    ys = np.concatenate([y for _, y in series.values()])
    ys = ys[np.isfinite(ys) & (ys > 0 if log_y else np.isfinite(ys))]
    if xs.size == 0 or ys.size == 0:
        return img
    tf = (lambda v: np.log10(v)) if log_y else (lambda v: v)
    y_lo, y_hi = tf(ys.min()), tf(ys.max())
    if y_hi - y_lo < 1e-9:
        y_hi = y_lo + 1.0
    x_lo, x_hi = float(xs.min()), float(max(xs.max(), xs.min() + 1))

    def to_px(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        px = left + (x - x_lo) / (x_hi - x_lo) * (w - left - right)
        py = top + (1 - (tf(y) - y_lo) / (y_hi - y_lo)) * (h - top - bottom)
        return np.stack([px, py], -1).astype(np.int32)

    cv2.rectangle(img, (left, top), (w - right, h - bottom), (0, 0, 0), 1)
    for frac in np.linspace(0, 1, 5):
        yv = y_lo + frac * (y_hi - y_lo)
        py = int(top + (1 - frac) * (h - top - bottom))
        label = f"{10 ** yv:.3g}" if log_y else f"{yv:.3g}"
        cv2.line(img, (left - 4, py), (left, py), (0, 0, 0), 1)
        cv2.putText(img, label, (4, py + 4), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for frac in np.linspace(0, 1, 5):
        xv = x_lo + frac * (x_hi - x_lo)
        px = int(left + frac * (w - left - right))
        cv2.putText(img, f"{xv:.0f}", (px - 12, h - bottom + 16), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, title, (left, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "iteration", (w // 2 - 40, h - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    for i, (name, (x, y)) in enumerate(series.items()):
        colour = COLOURS.get(name, (0, 0, 0))
        ok = np.isfinite(y) & ((y > 0) if log_y else True)
        pts = to_px(x[ok], y[ok])
        if len(pts) > 1:
            cv2.polylines(img, [pts.reshape(-1, 1, 2)], False, colour, 1, cv2.LINE_AA)
        cv2.line(img, (w - right + 10, top + 10 + 16 * i), (w - right + 30, top + 10 + 16 * i), colour, 2)
        cv2.putText(img, name, (w - right + 34, top + 14 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="zipmvs-plot-training", description=__doc__)
    p.add_argument("run_dir", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--window", type=int, default=50)
    args = p.parse_args(argv)
    setup_logging()
    log = args.run_dir / "train_log.jsonl"
    packed = log.with_name(log.name + ".xz")
    if log.is_file():
        text = log.read_text(encoding="utf-8")
    elif packed.is_file():
        text = lzma.decompress(packed.read_bytes()).decode("utf-8")
    else:
        return fail(f"{log} (or {packed.name}) not found: is {args.run_dir} a zipmvs-train run directory?")
    rows = [json.loads(line) for line in text.splitlines() if line.strip()]
    rows.sort(key=lambda r: r["step"])
    steps = np.array([r["step"] for r in rows], float)
    series = {}
    for name in COLOURS:
        if rows and name in rows[0]:
            series[name] = (steps, smooth(np.array([r.get(name, math.nan) for r in rows], float), args.window))
    panels = [draw_panel(series, f"training loss (relative L1, moving mean of {args.window})", log_y=True, size=(360, 720))]
    val = args.run_dir / "val_log.jsonl"
    if val.is_file():
        vrows = [json.loads(line) for line in val.read_text().splitlines() if line.strip()]
        vseries, title = validation_series(vrows)
        panel = draw_panel(vseries, title, log_y=True, size=(360, 720))
        panels.append(panel)
    save_png(args.out, np.concatenate(panels, axis=0))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
