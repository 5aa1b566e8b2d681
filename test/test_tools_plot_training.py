"""zipmvs-plot-training draws loss and validation curves of flat and per-set validation logs."""
from __future__ import annotations

import json
import lzma
from pathlib import Path

import cv2
import numpy as np

from zipmvs_ros.tools.plot_training import main, validation_series


def test_validation_series_per_set_and_flat() -> None:
    per_set = [{"step": 10, "score": 0.5, "middlebury": {"within_2pct": 0.4, "abs_rel": 0.1},
                "sevenscenes": {"within_2pct": 0.1, "abs_rel": 0.2}}]
    series, title = validation_series(per_set)
    assert set(series) == {"middlebury", "sevenscenes"} and "per set" in title
    assert np.allclose(series["middlebury"][1], [0.6])
    flat, _ = validation_series([{"step": 5, "abs_rel": 0.2, "within_2pct": 0.3}])
    assert np.allclose(flat["share not within 2%"][1], [0.7])


def test_cli_writes_a_picture(tmp_path: Path) -> None:
    run = tmp_path / "run"
    run.mkdir()
    rows = [{"step": i, "loss": 1.0 / i, "refined": 0.5 / i, "level3": 0.6 / i} for i in range(1, 30)]
    (run / "train_log.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    vals = [{"step": s, "score": 0.3, "middlebury": {"within_2pct": 0.3 + s / 100}} for s in (10, 20)]
    (run / "val_log.jsonl").write_text("".join(json.dumps(v) + "\n" for v in vals))
    out = tmp_path / "curves.png"
    assert main([str(run), "--out", str(out), "--window", "5"]) == 0
    img = cv2.imread(str(out))
    assert img is not None and img.shape[0] > 400
    assert main([str(tmp_path / "missing"), "--out", str(out)]) != 0


def test_cli_reads_a_compressed_log_as_finished_runs_keep_it(tmp_path: Path) -> None:
    rows = [{"step": i, "loss": 1.0 / i, "refined": 0.5 / i} for i in range(1, 30)]
    text = "".join(json.dumps(r) + "\n" for r in rows)
    plain, packed = tmp_path / "plain", tmp_path / "packed"
    plain.mkdir()
    packed.mkdir()
    (plain / "train_log.jsonl").write_text(text)
    (packed / "train_log.jsonl.xz").write_bytes(lzma.compress(text.encode()))
    for run in (plain, packed):
        assert main([str(run), "--out", str(tmp_path / f"{run.name}.png")]) == 0
    np.testing.assert_array_equal(cv2.imread(str(tmp_path / "plain.png")), cv2.imread(str(tmp_path / "packed.png")))
