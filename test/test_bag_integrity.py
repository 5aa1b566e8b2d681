"""Damage inside a bag: MCAP chunk CRCs written by every writer here, checked on read, and both bag
tools (zipmvs-replay, zipmvs-reconstruct) refusing a damaged copy of a shipped bag with the damaged
range named, or going on past it with ``--skip-damaged`` and a count in the summary.

The damage is what the issue tried: 4000 random bytes written 3 MB into bags/ground_robot's .mcap
(a copy in a tmp dir; bags/ is never modified), which leaves the record structure intact.
"""
from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from zipmvs_ros.data.bags import (BagError, DamagedBagError, BagWriter, check_bag, iter_bag, plan_damaged,
                                  read_frames)
from zipmvs_ros.data.mcap_integrity import check_mcap, stamp_chunk_crcs
from zipmvs_ros.tools import reconstruct

REPO = Path(__file__).resolve().parents[1]
BAG = REPO / "bags" / "ground_robot"
FAST = ["--height", "64", "--width", "80", "--num-views", "3", "--min-consistent", "1", "--no-progress",
        "--memory", "off", "--threads", "1", "--stride", "2", "--no-result-bag"]


@pytest.fixture
def damaged(tmp_path: Path) -> Path:
    bag = tmp_path / "ground_robot"
    shutil.copytree(BAG, bag)
    mcap = next(bag.glob("*.mcap"))
    with open(mcap, "r+b") as f:
        f.seek(3_000_000)
        f.write(np.random.default_rng(21).integers(0, 256, 4000, dtype=np.uint8).tobytes())
    return bag


def test_shipped_bags_carry_chunk_crcs_and_check_clean() -> None:
    for bag in (BAG, REPO / "bags" / "space_flyaround"):
        (check,) = check_bag(bag)
        assert check.chunks and check.unchecked == 0 and not check.damaged, check


def test_the_bag_writer_stores_crcs_and_stamping_changes_only_them(tmp_path: Path) -> None:
    frames = read_frames(BAG)[:3]
    with BagWriter(tmp_path / "small") as writer:
        for f in frames:
            writer.write_frame(f)
    (check,) = check_bag(tmp_path / "small")
    assert check.unchecked == 0 and all(c.ok for c in check.chunks)
    mcap = next((tmp_path / "small").glob("*.mcap"))
    raw = bytearray(mcap.read_bytes())
    for c in check.chunks:  # zero the CRC fields again: only those 4 bytes per chunk differ afterwards
        raw[c.offset + 33:c.offset + 37] = bytes(4)
    mcap.write_bytes(bytes(raw))
    assert check_mcap(mcap).unchecked == len(check.chunks)
    assert stamp_chunk_crcs(mcap) == len(check.chunks) and mcap.read_bytes() != bytes(raw)
    assert check_mcap(mcap) == check


def test_damage_is_found_named_and_can_be_read_around(damaged: Path) -> None:
    (check,) = check_bag(damaged)
    assert [c.index for c in check.damaged] == [4] and check.damaged_messages == 8
    assert "chunk 4 (bytes 2521314..3145157, log time 1700000001.600..1700000001.800 s, 8 message(s)): CRC" \
        in check.describe_damage()
    with pytest.raises(BagError, match="checksum mismatch"):  # a plain read refuses it too
        sum(1 for _ in iter_bag(damaged))
    with pytest.raises(DamagedBagError, match="pass --skip-damaged"):
        plan_damaged(damaged, skip_damaged=False)
    plan = plan_damaged(damaged, skip_damaged=True)
    assert plan.chunks == 1 and plan.messages == 8
    assert sum(1 for _ in iter_bag(damaged, exclude=plan.exclude)) == sum(1 for _ in iter_bag(BAG)) - 8


def test_replay_refuses_a_damaged_bag_or_skips_the_damage(damaged: Path, ros_env: dict[str, str]) -> None:
    cmd = [sys.executable, "-m", "zipmvs_ros.tools.replay", str(damaged), "--rate", "50"]
    proc = subprocess.run(cmd, cwd=REPO, env=ros_env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert "is damaged: 1 of 10 chunk(s)" in proc.stderr and "log time 1700000001.600..1700000001.800 s" in proc.stderr
    proc = subprocess.run([*cmd, "--skip-damaged"], cwd=REPO, env=ros_env, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "skipping 1 damaged chunk(s), 8 message(s)" in proc.stderr
    assert "published 73 messages in 1 pass(es)" in proc.stdout
    assert "skipped 1 damaged chunk(s), 8 message(s) per pass" in proc.stdout


def test_reconstruct_refuses_a_damaged_bag_or_skips_the_damage(damaged: Path, tmp_path: Path,
                                                               caplog: pytest.LogCaptureFixture,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert reconstruct.main([str(damaged), "--out", str(tmp_path / "refused"), *FAST]) == 1
    assert "is damaged: 1 of 10 chunk(s)" in caplog.text and "pass --skip-damaged" in caplog.text
    assert not (tmp_path / "refused").exists()
    out = tmp_path / "skipped"
    assert reconstruct.main([str(damaged), "--out", str(out), "--skip-damaged", *FAST]) == 0
    assert "skipped 1 damaged chunk(s), 8 message(s)" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["input"]["damaged_chunks_skipped"] == 1 and summary["input"]["damaged_messages_skipped"] == 8
    assert summary["num_views"] == 9  # every 2nd of the 20 frames, less the one whose image was damaged
