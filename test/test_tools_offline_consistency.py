"""tools/offline_consistency.py: the offline network scored against itself under other source choices."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from zipmvs_ros.errors import InputError
from zipmvs_ros.tools import offline_consistency as oc


def test_refs_parse_and_bad_ones_say_how_to_write_them() -> None:
    assert oc.parse_refs("400:500:2") == (400, 500, 2)
    assert oc.parse_refs("3:9") == (3, 9, 1)
    for bad in ("400", "9:3", "a:b", "1:5:0"):
        with pytest.raises(InputError, match="START:STOP"):
            oc.parse_refs(bad)


def test_the_best_choice_meets_itself_and_the_others_are_scored_against_it(shared_data: Path, tmp_path: Path) -> None:
    seven = shared_data / "sevenscenes_seq"
    if not seven.is_dir():
        pytest.skip("sevenscenes_seq is not in ../shared/data")
    out = tmp_path / "c.json"
    code = oc.main(["--sevenscenes", str(seven), "--refs", "440:452:4", "--allowed", "400:500",
                    "--size", "48x64", "--json", str(out)])
    assert code == 0
    result = json.loads(out.read_text())
    assert result["refs"] == 3 and set(result["per_ref"]) == {"440", "444", "448"}
    summary = result["summary"]
    assert set(summary) == {"best", "ranked", "pool8_a", "pool8_b"} and "meets_target_vs_best" not in summary["best"]
    for name in ("ranked", "pool8_a", "pool8_b"):
        assert 0.0 <= summary[name]["meets_target_vs_best"] <= 1.0
    row = result["per_ref"]["444"]
    assert len(row["best"]["sources"]) == 4 and 0.0 <= row["ranked"]["within_2pct"] <= 1.0
    # A choice that picks the best's own sources scores exactly as the best (the network is deterministic).
    same = [r for r in result["per_ref"].values() if r["ranked"]["sources"] == r["best"]["sources"]]
    for r in same:
        assert r["ranked"]["within_2pct"] == r["best"]["within_2pct"]


def test_no_usable_reference_is_an_error(shared_data: Path) -> None:
    seven = shared_data / "sevenscenes_seq"
    if not seven.is_dir():
        pytest.skip("sevenscenes_seq is not in ../shared/data")
    assert oc.main(["--sevenscenes", str(seven), "--refs", "440:441", "--allowed", "440:441", "--size", "48x64"]) != 0
