"""zipmvs-eval: pixel-weighted aggregates, GT handling, JSON/pictures/table, MVSNet path, errors."""
from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import pytest

from zipmvs_ros.errors import InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.preview import colorize, depth_panel, robust_range
from zipmvs_ros.data.mvsnet_format import write_mvsnet_scene
from zipmvs_ros.data.synthetic import FAMILIES, HELDOUT_SEEDS, make_sample
from zipmvs_ros.tools.evaluate import (
    ERROR_PICTURE_MAX, EvalCase, aggregate, error_picture, format_table, main, score_case, summarize,
    synthetic_cases,
)

HW = (64, 80)
SMALL = ["--size", f"{HW[0]}x{HW[1]}", "--views", "3", "--threads", "1"]


@pytest.fixture(autouse=True)
def _restore_torch_threads() -> Iterator[None]:
    """--threads sets torch's process-wide thread count; give the next test the old one back."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


def _case(gt: np.ndarray, key: str = "synthetic/object/1", group: str = "object") -> EvalCase:
    h, w = gt.shape
    K = np.array([[w, 0.0, (w - 1) / 2], [0.0, w, (h - 1) / 2], [0.0, 0.0, 1.0]])
    ref = Frame(np.zeros((h, w, 3), np.uint8), K, np.eye(4), name="ref", depth_gt=gt.astype(np.float32))
    return EvalCase(key, key.split("/")[0], group, [ref], 0.5, 3.0)


def _strict_json(path: Path) -> dict:
    def refuse(name: str) -> None:
        raise AssertionError(f"non-standard JSON constant {name}")

    return json.loads(path.read_text(), parse_constant=refuse)


class TestScoreAndAggregate:
    def test_pixel_weighted(self) -> None:
        # scene A: 100 px at 1 m, predicted 1.005 (0.5 % off), confident
        gt_a = np.ones((10, 10))
        res_a, _ = score_case(_case(gt_a), np.full((10, 10), 1.005, np.float32), np.full((10, 10), 0.9, np.float32),
                              0.1, 0.5)
        # scene B: 300 px at 2 m, predicted 2.2 (10 % off), not confident; plus 20 px without GT, confident
        gt_b = np.full((10, 32), 2.0)
        gt_b[:, 30:] = np.nan
        conf_b = np.full((10, 32), 0.1, np.float32)
        conf_b[:, 30:] = 0.9
        res_b, _ = score_case(_case(gt_b, "synthetic/space/2", "space"), np.full((10, 32), 2.2, np.float32), conf_b,
                              0.3, 0.5)
        assert res_a.metrics["n_valid"] == 100 and res_b.metrics["n_valid"] == 300
        assert (res_b.n_background, res_b.n_background_kept) == (20, 20)
        agg = aggregate([res_a, res_b], 0.5)
        assert agg["n_scenes"] == 2 and agg["n_valid"] == 400
        assert agg["abs_rel"] == pytest.approx((100 * 0.005 + 300 * 0.1) / 400, rel=1e-5)
        assert agg["mae"] == pytest.approx((100 * 0.005 + 300 * 0.2) / 400, rel=1e-5)
        assert agg["within_1pct"] == pytest.approx(0.25)
        assert agg["within_5pct"] == pytest.approx(0.25)
        # the mean over scenes would be 0.0525: the aggregate is not that
        assert abs(agg["abs_rel"] - 0.0525) > 0.02
        assert agg["conf_kept"] == pytest.approx(0.25)
        assert agg["conf_abs_rel"] == pytest.approx(0.005, rel=1e-4)
        assert agg["conf_within_1pct"] == pytest.approx(1.0)
        assert agg["background_conf_kept"] == pytest.approx(1.0)
        assert agg["runtime_mean_s"] == pytest.approx(0.2)

    def test_summary_groups(self) -> None:
        res = [score_case(_case(np.ones((4, 4)), f"synthetic/{g}/{i}", g), np.ones((4, 4), np.float32),
                          np.ones((4, 4), np.float32), 0.0, 0.5)[0] for i, g in enumerate(["space", "object", "space"])]
        summary = summarize(res, 0.5)
        assert list(summary) == ["all", "synthetic", "synthetic/object", "synthetic/space"]
        assert summary["synthetic/space"]["n_scenes"] == 2 and summary["all"]["n_valid"] == 48
        assert summary["all"]["abs_rel"] == 0.0 and summary["all"]["within_1pct"] == 1.0
        table = format_table(summary)
        assert "synthetic/space" in table and "100.0" in table

    def test_gt_resized_to_prediction(self) -> None:
        gt = np.ones((8, 10))
        gt[:4] = np.nan  # top half invalid
        res, gt_small = score_case(_case(gt), np.ones((4, 5), np.float32), np.ones((4, 5), np.float32), 0.0, 0.5)
        assert gt_small.shape == (4, 5)
        assert res.metrics["n_valid"] == 10 and res.n_background == 10

    def test_nan_prediction_is_an_error(self) -> None:
        pred = np.ones((4, 4), np.float32)
        pred[0] = np.nan
        res, _ = score_case(_case(np.ones((4, 4))), pred, np.ones((4, 4), np.float32), 0.0, 0.5)
        assert res.metrics["within_1pct"] == pytest.approx(0.75)

    def test_missing_gt_refused(self) -> None:
        case = _case(np.ones((4, 4)))
        case.frames[0].depth_gt = None
        with pytest.raises(InputError, match="no GT depth"):
            score_case(case, np.ones((4, 4), np.float32), np.ones((4, 4), np.float32), 0.0, 0.5)

    def test_empty_aggregate_refused(self) -> None:
        with pytest.raises(InputError):
            aggregate([], 0.5)


def test_error_picture_layout() -> None:
    gt = np.linspace(1.0, 2.0, 40 * 50).reshape(40, 50)
    gt[:5] = np.nan  # -> the top 8 rows of the 64-px panels
    pic = error_picture(np.zeros((40, 50, 3), np.uint8), gt * 1.01, np.full((40, 50), 0.5), gt, min_height=64)
    assert pic.dtype == np.uint8 and pic.shape[0] == 2 * 64 + 4
    x0 = depth_panel(gt, robust_range(gt), height=64).shape[1] + 4
    err = pic[64 + 4:, x0:x0 + 80].astype(int)  # the error map (50 px wide map at 64/40 scale)
    assert err[:8].max() == 0  # no GT: black
    expect = colorize(np.array([[0.01]]), (0.0, ERROR_PICTURE_MAX)).astype(int)[0, 0]  # 1 % error everywhere
    assert np.abs(err[12:] - expect).max() <= 12


def test_mixed_family_follows_seed() -> None:
    cases = list(synthetic_cases(3, "mixed", (16, 20), 2))
    seeds = list(HELDOUT_SEEDS[:3])
    assert [c.group for c in cases] == [FAMILIES[s % 3] for s in seeds]
    assert [c.key for c in cases] == [f"synthetic/{FAMILIES[s % 3]}/{s}" for s in seeds]


def test_cli_synthetic_space(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "eval.json"
    pics = tmp_path / "pics"
    rc = main(["--synthetic-heldout", "1", "--family", "space", *SMALL, "--json", str(out), "--pictures", str(pics)])
    assert rc == 0
    summary = _strict_json(out)
    sample = make_sample(HELDOUT_SEEDS[0], "space", HW, 3)
    object_px = int(np.isfinite(sample.frames[0].depth_gt).sum())
    (scene,) = summary["scenes"]
    assert scene["key"] == f"synthetic/space/{HELDOUT_SEEDS[0]}"
    # for the space family only the object pixels count; the sky is "background"
    assert scene["n_valid"] == object_px < HW[0] * HW[1]
    assert 0.0 <= scene["background_conf_kept"] <= 1.0
    assert list(summary["aggregate"]) == ["all", "synthetic", "synthetic/space"]
    assert summary["aggregate"]["synthetic/space"]["n_valid"] == object_px
    assert summary["settings"]["size"] == list(HW) and summary["settings"]["views"] == 3
    assert summary["weights"]["shipped"] is True and summary["weights"]["path"].endswith(".pt")
    assert "step" in summary["weights"]
    assert summary["timings"]["forward_total_s"] > 0
    pic = cv2.imread(summary["pictures"][0])
    assert pic is not None and pic.shape[0] == 2 * 240 + 4
    printed = capsys.readouterr().out
    assert "synthetic/space" in printed and "AbsRel" in printed


def test_cli_mvsnet_matches_synthetic(tmp_path: Path) -> None:
    """The same scene through an MVSNet folder gives the same numbers as the synthetic path."""
    sample = make_sample(HELDOUT_SEEDS[0], "object", HW, 3)
    root = write_mvsnet_scene(tmp_path / "scan_a", sample.frames, (sample.depth_min, sample.depth_max),
                              pairs={0: [(1, 2.0), (2, 1.0)]})
    synth_json, mvs_json = tmp_path / "s.json", tmp_path / "m.json"
    assert main(["--synthetic-heldout", "1", "--family", "object", *SMALL, "--json", str(synth_json)]) == 0
    assert main(["--mvsnet", str(tmp_path), *SMALL, "--json", str(mvs_json)]) == 0
    (synth,) = _strict_json(synth_json)["scenes"]
    assert synth["key"] == f"synthetic/object/{HELDOUT_SEEDS[0]}"
    mvs = _strict_json(mvs_json)
    (scene,) = mvs["scenes"]
    assert scene["key"] == "mvsnet/scan_a/00000000" and root.name == "scan_a"
    assert list(mvs["aggregate"]) == ["all", "mvsnet", "mvsnet/scan_a"]
    assert scene["n_valid"] == synth["n_valid"]
    assert scene["abs_rel"] == pytest.approx(synth["abs_rel"], rel=1e-3, abs=1e-5)
    assert scene["within_5pct"] == pytest.approx(synth["within_5pct"], abs=2e-3)


class TestCliErrors:
    def test_missing_weights(self, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
        with caplog.at_level(logging.ERROR):
            rc = main(["--synthetic-heldout", "1", "--weights", str(tmp_path / "none.pt"), *SMALL])
        assert rc == 1 and "does not exist" in caplog.text

    def test_missing_mvsnet_folder(self, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
        with caplog.at_level(logging.ERROR):
            rc = main(["--mvsnet", str(tmp_path / "nowhere"), *SMALL])
        assert rc == 1 and "nowhere" in caplog.text

    def test_mvsnet_without_gt(self, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
        sample = make_sample(HELDOUT_SEEDS[2], "object", (16, 20), 3)
        write_mvsnet_scene(tmp_path / "s", sample.frames, (sample.depth_min, sample.depth_max),
                           pairs={0: [(1, 2.0), (2, 1.0)]}, depth_ext=None)
        with caplog.at_level(logging.ERROR):
            rc = main(["--mvsnet", str(tmp_path / "s"), *SMALL])
        assert rc == 1 and "no view has GT depth" in caplog.text

    def test_nothing_to_do(self) -> None:
        with pytest.raises(SystemExit) as exc:
            main(SMALL)
        assert exc.value.code == 2

    @pytest.mark.parametrize("bad", [["--views", "1"], ["--conf-threshold", "1.5"], ["--family", "moon"],
                                     ["--size", "8x8"]])
    def test_bad_arguments(self, bad: list[str]) -> None:
        with pytest.raises(SystemExit) as exc:
            main(["--synthetic-heldout", "1", *bad])
        assert exc.value.code == 2


def test_cli_middlebury_native_and_sevenscenes(tmp_path: Path, shared_data: Path) -> None:
    """Real photographs at their native size: every GT-valid pixel scored, per-scene groups."""
    root = shared_data / "middlebury_eval3_q"
    seq = shared_data / "sevenscenes_seq"
    if not root.exists() or not seq.exists():
        pytest.skip("middlebury_eval3_q / sevenscenes_seq not in ../shared/data")
    out = tmp_path / "eval.json"
    rc = main(["--middlebury", str(root), "--middlebury-scenes", "ArtL", "--sevenscenes", str(seq),
               "--sevenscenes-frames", "1", "--views", "3", "--threads", "1", "--json", str(out)])
    assert rc == 0
    summary = json.loads(out.read_text())
    scenes = {s["key"]: s for s in summary["scenes"]}
    art = scenes["middlebury/ArtL"]
    assert art["hw"][0] >= 264 and art["hw"][1] >= 336  # native (277x347), not a fixed size
    assert 0.2 < art["within_2pct"] <= 1.0  # the shipped weights find ArtL's depth on a fair share
    assert "middlebury/ArtL" in summary["aggregate"] and "sevenscenes" in summary["aggregate"]
    assert summary["settings"]["size"] == "native"


def test_cli_bad_real_data_args(tmp_path: Path, shared_data: Path) -> None:
    root = shared_data / "middlebury_eval3_q"
    if not root.exists():
        pytest.skip("middlebury_eval3_q not in ../shared/data")
    assert main(["--middlebury", str(root), "--middlebury-scenes", "NoSuchScene"]) != 0
    with pytest.raises(SystemExit):
        main(["--synthetic-heldout", "1", "--size", "native"])
