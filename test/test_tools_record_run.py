"""zipmvs-record-run: what a run keeps in the tree, finished or not."""
from __future__ import annotations

import json
import lzma
from pathlib import Path

import pytest

from zipmvs_ros.model.checkpoint import save_checkpoint
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.tools import train
from zipmvs_ros.tools.record_run import main, record_run


def _run_dir(root: Path, step: int, steps: int = 5) -> Path:
    run = root / "runs" / "r"
    run.mkdir(parents=True, exist_ok=True)
    (run / "settings.json").write_text(json.dumps({"settings": {"steps": steps}}))
    train.write_run_config(train.parse_run(["--run-dir", str(run), "--steps", str(steps), "--seed", "4"]))
    (run / "train_log.jsonl").write_text("".join(json.dumps({"step": i, "loss": 1.0 / i}) + "\n" for i in range(1, step + 1)))
    (run / "val_log.jsonl").write_text(json.dumps({"step": step, "score": 0.4}) + "\n")
    (run / "best.json").write_text(json.dumps({"step": step, "score": 0.4}))
    model = ZipMVS()
    save_checkpoint(run / "checkpoint.pt", model, extra={"step": step})
    save_checkpoint(run / "best.pt", model)
    return run


def test_an_unfinished_run_keeps_its_checkpoint_and_a_finished_one_drops_it(tmp_path: Path,
                                                                            capsys: pytest.CaptureFixture[str]) -> None:
    run = _run_dir(tmp_path, step=3)
    dest = tmp_path / "docs" / "training" / "r"
    done = record_run(run, dest)
    assert not done["finished"] and (dest / "checkpoint.pt").is_file() and (dest / "best.pt").is_file()
    assert lzma.decompress((dest / "train_log.jsonl.xz").read_bytes()) == (run / "train_log.jsonl").read_bytes()
    assert not (dest / "train_log.jsonl").exists()
    # Another machine resumes it from the record alone.
    elsewhere = tmp_path / "other" / "r"
    assert train.seed_from_committed_state(dest, elsewhere)
    assert (elsewhere / "train_log.jsonl").read_bytes() == (run / "train_log.jsonl").read_bytes()
    assert train.parse_run(["--config", str(dest / "config.yaml")]).options.seed == 4
    # The description a person wrote at the top of the record's config survives the next record.
    text = (dest / "config.yaml").read_text()
    (dest / "config.yaml").write_text("# run r: what it tries\n" + "".join(
        line + "\n" for line in text.splitlines() if not line.startswith("#")))
    _run_dir(tmp_path, step=5)
    assert main([str(run), str(dest)]) == 0
    assert "finished" in capsys.readouterr().out
    assert sorted(p.name for p in dest.iterdir()) == ["best.json", "config.yaml", "settings.json",
                                                      "train_log.jsonl.xz", "val_log.jsonl"]
    assert (dest / "config.yaml").read_text().startswith("# run r: what it tries\nrun-dir:")


def test_not_a_run_folder(tmp_path: Path) -> None:
    assert main([str(tmp_path), str(tmp_path / "dest")]) == 1
    assert not (tmp_path / "dest").exists()
