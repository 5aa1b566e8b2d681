"""zipmvs-bench-trees: trees timed in turn, ratios pair by pair, depth compared with the first."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from zipmvs_ros.errors import InputError
from zipmvs_ros.tools import bench_trees

REPO = Path(__file__).resolve().parents[1]


def test_pairs_must_be_name_equals_value() -> None:
    assert bench_trees.parse_pairs(["a=/x", "B=y=z"], "--tree") == [("a", "/x"), ("B", "y=z")]
    for bad in ("a", "=x", "a="):
        with pytest.raises(InputError, match="NAME=VALUE"):
            bench_trees.parse_pairs([bad], "--tree")


def test_ratios_are_taken_round_by_round_against_the_first_tree() -> None:
    times = {"case": {"old": [1.0, 2.0, 4.0], "new": [0.5, 1.5, 1.0]}}
    rows = bench_trees.summarise(times, ["old", "new"])["case"]
    assert rows["old"]["ratio_median"] == 1.0
    assert rows["new"]["ratio_median"] == 0.5  # ratios 0.5, 0.75, 0.25
    assert (rows["new"]["ratio_min"], rows["new"]["ratio_max"]) == (0.25, 0.75)
    assert rows["new"]["seconds_median"] == 1.0 and rows["new"]["seconds_min"] == 0.5


def test_agreement_counts_the_reference_pixels_within_half_a_percent() -> None:
    ref = np.array([[1.0, 2.0], [np.nan, 4.0]], dtype=np.float32)
    other = np.array([[1.004, 2.02], [3.0, np.nan]], dtype=np.float32)
    assert bench_trees.agreement(ref, other) == pytest.approx(1 / 3)  # NaN where the reference has depth: off


def test_a_tree_without_the_package_is_refused(tmp_path: Path, shared_data: Path) -> None:
    code = bench_trees.main(["--tree", f"x={tmp_path}", "--middlebury", str(shared_data / "middlebury_eval3_q")])
    assert code != 0


def test_kernels_and_eager_trees_time_the_same_estimate(tmp_path: Path, shared_data: Path) -> None:
    out = tmp_path / "trees.json"
    code = bench_trees.main([
        "--tree", f"kernels={REPO}", "--eager-tree", f"eager={REPO}",
        "--middlebury", str(shared_data / "middlebury_eval3_q"),
        "--rounds", "1", "--warmup", "0", "--threads", "1", "--json", str(out),
    ])
    assert code == 0
    result = json.loads(out.read_text())
    rows = result["cases"]["playroom"]
    assert rows["kernels"]["ratio_median"] == 1.0 and rows["kernels"]["depth_within_0.5%"] == 1.0
    assert rows["eager"]["seconds_median"] > 0 and rows["eager"]["depth_within_0.5%"] >= 0.999
    assert result["trees"]["eager"]["eager"] is True and result["trees"]["kernels"]["eager"] is False
    assert all(Path(p["ready"]).is_relative_to(REPO) for p in result["packages"].values())
    assert result["isa"]["aten"] == result["packages"]["kernels"]["aten"] != ""
