"""Precision budget: stages, oracle and counterfactuals measured on valid pixels, hooks removed."""
from __future__ import annotations

import math

import pytest
import torch
from torch.nn import functional as F

from zipmvs_ros.data.synthetic import make_sample
from zipmvs_ros.data.training_set import frames_to_item
from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.tools.precision_report import format_report
from zipmvs_ros.training.precision_budget import (
    CENTRE_ERROR_BINS,
    CENTRE_ERROR_BINS_LEVEL2,
    COUNTERFACTUALS,
    SENSITIVITIES,
    STAGES,
    batchnorm_per_image,
    centre_replaced_by_gt,
    interval_scaled,
    precision_budget,
)
from zipmvs_ros.training.speculator_report import speculation_replaced_by_input


def _batch(seed: int) -> dict[str, torch.Tensor]:
    s = make_sample(seed, "object", (64, 80), 3)
    return {k: v.unsqueeze(0) for k, v in frames_to_item(s.frames, s.depth_min, s.depth_max).items()}


def _forward(model: ZipMVS, b: dict[str, torch.Tensor]):  # noqa: ANN202 - test helper
    return model(b["images"], b["intrinsics"], b["world_T_cam"].double(), b["depth_min"], b["depth_max"])


def test_gt_centre_puts_level1_hypotheses_around_gt_and_is_removed() -> None:
    torch.manual_seed(0)
    model = ZipMVS().eval()
    b = _batch(3)
    gt = b["depth_gt"][:, None]
    with torch.no_grad():
        before = _forward(model, b).depth
        with centre_replaced_by_gt(model, 1, gt), speculation_replaced_by_input(model):
            out = _forward(model, b)
        after = _forward(model, b).depth
    assert torch.equal(before, after)  # hooks gone
    hyp = out.levels[1].hypotheses  # (1, 5, 32, 40), sorted
    gt1 = F.interpolate(gt, size=hyp.shape[2:], mode="nearest")
    valid = (gt1 > 0)[:, 0]
    assert bool(valid.any())
    # GDS's hypothesis is the centre itself: the middle slot of five is GT; the DDR ones pair up
    # symmetrically about it in inverse depth.
    assert torch.allclose(hyp[:, 2][valid], gt1[:, 0][valid], rtol=1e-5)
    inv = 1.0 / hyp
    assert torch.allclose((inv[:, 0] + inv[:, 4])[valid] / 2, 1.0 / gt1[:, 0][valid], rtol=1e-4)
    with pytest.raises(ConfigError, match="levels 2 and 1"):
        with centre_replaced_by_gt(model, 3, gt):
            pass


def test_interval_scaled_moves_hypotheses_towards_the_centre_and_is_removed() -> None:
    torch.manual_seed(0)
    model = ZipMVS(ZipMVSConfig(use_gds=False)).eval()
    b = _batch(3)
    with torch.no_grad():
        before = _forward(model, b)
        with interval_scaled(model, 1, 0.5):
            narrow = _forward(model, b)
        after = _forward(model, b)
    assert torch.equal(before.depth, after.depth)  # hook gone
    # Same centre (levels 3 and 2 untouched); level 1's inverse offsets halve where no clamp acted.
    assert torch.equal(before.levels[2].depth, narrow.levels[2].depth)
    size = tuple(before.levels[1].hypotheses.shape[2:])
    inv_c = 1.0 / F.interpolate(before.levels[2].depth, size=size, mode="bilinear", align_corners=False)
    off_before = 1.0 / before.levels[1].hypotheses - inv_c
    off_narrow = 1.0 / narrow.levels[1].hypotheses - inv_c
    d_min, d_max = float(b["depth_min"]), float(b["depth_max"])
    unclamped = ((before.levels[1].hypotheses > d_min * (1 + 1e-4)) & (before.levels[1].hypotheses < d_max * (1 - 1e-4))).all(1, keepdim=True)
    assert float(unclamped.float().mean()) > 0.5
    mask = unclamped.expand_as(off_before)
    assert torch.allclose(off_narrow[mask], 0.5 * off_before[mask], rtol=1e-3, atol=1e-7)
    with pytest.raises(ConfigError, match="levels 2 and 1"):
        with interval_scaled(model, 3, 0.5):
            pass
    with pytest.raises(ConfigError, match="positive"):
        with interval_scaled(model, 1, 0.0):
            pass


def test_batchnorm_per_image_uses_the_images_statistics_and_restores_the_model() -> None:
    torch.manual_seed(0)
    model = ZipMVS().eval()
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    running = [m.running_mean.clone() for m in norms]
    b = _batch(3)
    with torch.no_grad():
        before = _forward(model, b).depth
        with batchnorm_per_image(model):
            per_image = _forward(model, b).depth
            assert all(m.training and not m.track_running_stats for m in norms)
        after = _forward(model, b).depth
    assert torch.equal(before, after)
    assert not torch.allclose(before, per_image)  # default running stats are not the image's
    assert all(not m.training and m.track_running_stats for m in norms)
    assert all(torch.equal(r, m.running_mean) for r, m in zip(running, norms))


def test_budget_report_is_consistent() -> None:
    torch.manual_seed(0)
    model = ZipMVS()
    samples = [("synthetic", {k: v[0] for k, v in _batch(s).items()}) for s in (4, 5)]
    report = precision_budget(model, samples)
    entry = report["synthetic"]
    n_valid = int(sum(int(item["mask"].sum()) for _, item in samples))
    assert entry["pixels"] == n_valid
    assert set(entry["stages"]) == set(STAGES) and set(entry["counterfactual"]) == set(COUNTERFACTUALS)
    assert set(entry["sensitivity"]) == set(SENSITIVITIES)
    assert all(set(stages) == {"level1", "refined"} for stages in entry["sensitivity"].values())
    perturbed = [s for group in ("counterfactual", "sensitivity") for cf in entry[group].values() for s in cf.values()]
    for shares in list(entry["stages"].values()) + perturbed:
        values = [shares[k] for k in ("within_1pct", "within_2pct", "within_5pct", "within_10pct")]
        assert all(0.0 <= v <= 1.0 for v in values) and values == sorted(values)
    # Level 2 is not touched by a level-1 counterfactual; level-2 counterfactual has both levels.
    assert set(entry["counterfactual"]["gt_centre_level1"]) == {"level1", "refined"}
    assert set(entry["counterfactual"]["gt_centre_level2"]) == {"level2", "level1", "refined"}
    for oracle in entry["oracle"].values():
        assert 0.0 <= oracle["best_within_1pct"] <= oracle["best_within_2pct"] <= oracle["best_within_5pct"] <= 1.0
    assert 0.0 <= entry["bracketed"]["share_of_pixels"] <= entry["oracle"]["level1"]["gt_in_span"] + 1e-9
    assert 0.0 <= entry["interval"]["out_of_reach"] <= 1.0
    for level, key, bins in ((1, "recovery", CENTRE_ERROR_BINS), (2, "recovery_level2", CENTRE_ERROR_BINS_LEVEL2)):
        recovery = entry[key]
        assert [r["centre_error_from"] for r in recovery] == list(bins)
        assert all(a["centre_error_to"] == b["centre_error_from"] for a, b in zip(recovery, recovery[1:]))
        assert recovery[-1]["centre_error_to"] is None  # the open last bin
        assert sum(r["share"] for r in recovery) == pytest.approx(1.0)
        for row in recovery:
            for name in (f"level{level}_within_2pct", "speculative_within_2pct", "oracle_within_2pct"):
                assert (row["share"] == 0 and math.isnan(row[name])) or 0.0 <= row[name] <= 1.0
    ceiling = entry["ceiling"]
    assert set(ceiling) == {"level1_resolution", "centre_bilinear", "centre_nearest"}
    # GT at level 1's size brought back by nearest is GT itself on most pixels of a smooth scene.
    assert ceiling["level1_resolution"]["within_10pct"] > 0.9
    assert all(0.0 <= v <= 1.0 for shares in ceiling.values() for v in shares.values())
    slots = entry["slots"]
    assert sum(slots["argmax_share"]) == pytest.approx(1.0)
    assert sum(slots["mean_probability"]) == pytest.approx(1.0, abs=1e-5)
    table = format_report(report)
    assert "### synthetic" in table and "gt_centre_level1: level1" in table
    assert "sensitivity batchnorm_per_image: refined" in table
    assert "- level 1, centre error 0.0-0.5 %" in table and "nearest hypothesis" in table
    assert f"- level 1, centre error >= {100 * CENTRE_ERROR_BINS[-1]:.1f} %" in table and "inf" not in table
    assert f"- level 2, centre error >= {100 * CENTRE_ERROR_BINS_LEVEL2[-1]:.1f} %" in table


def test_budget_refuses_samples_without_gt() -> None:
    item = {k: v[0] for k, v in _batch(6).items()}
    item["depth_gt"] = torch.zeros_like(item["depth_gt"])
    with pytest.raises(ConfigError, match="no valid GT"):
        precision_budget(ZipMVS(), [("x", item)])
    with pytest.raises(ConfigError, match="no samples"):
        precision_budget(ZipMVS(), [])


def test_precision_report_cli(tmp_path, capsys) -> None:  # noqa: ANN001 - pytest fixtures
    import json

    from zipmvs_ros.tools import gds_report, precision_report

    assert precision_report.main([]) == 1  # no data named: refused with a message
    assert gds_report.main([]) == 1
    out = tmp_path / "budget.json"
    assert precision_report.main(["--synthetic", "1", "--size", "64x80", "--threads", "1", "--json", str(out)]) == 0
    def refuse(constant: str) -> None:
        raise ValueError(f"non-strict JSON constant {constant}")

    # Strict JSON: no NaN / Infinity (the open last recovery bin, the shares of an empty bin).
    report = json.loads(out.read_text(), parse_constant=refuse)["report"]
    assert report["synthetic"]["recovery"][-1]["centre_error_to"] is None
    assert set(report) == {"synthetic"} and report["synthetic"]["pixels"] > 0
    assert "| refined |" in capsys.readouterr().out
