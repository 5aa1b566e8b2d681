"""GDS diagnostics: the statistics are shares and errors in range, computed on valid pixels."""
from __future__ import annotations

import pytest
import torch

from zipmvs_ros.data.synthetic import make_sample
from zipmvs_ros.data.training_set import frames_to_item
from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.training.speculator_report import speculation_replaced_by_input, speculator_report


def test_report_on_one_scene() -> None:
    torch.manual_seed(0)
    s = make_sample(7, "object", (64, 80), 3)
    item = frames_to_item(s.frames, s.depth_min, s.depth_max)
    report = speculator_report(ZipMVS(), [item])
    for level, n_pix in (("level2", 16 * 20), ("level1", 32 * 40)):
        stats = report[level]
        assert 0 < stats["pixels"] <= n_pix
        assert stats["hypotheses"] == 5
        for key in ("spec_closer", "spec_nearest", "spec_probability"):
            assert 0.0 <= stats[key] <= 1.0
        assert stats["moved"] >= 0 and stats["spec_abs_rel"] >= 0 and stats["input_abs_rel"] >= 0
    final = report["final"]
    assert 0 < final["pixels"] <= 64 * 80
    assert 0.0 <= final["within_2pct"] <= 1.0 and 0.0 <= final["within_2pct_input_copy"] <= 1.0
    assert final["abs_rel"] > 0 and final["abs_rel_input_copy"] > 0
    with pytest.raises(ConfigError, match="no GDS"):
        speculator_report(ZipMVS(ZipMVSConfig(use_gds=False)), [item])


def test_speculation_terms_supervise_the_best_candidate() -> None:
    from zipmvs_ros.training.loss import speculation_terms

    gt = torch.full((1, 4, 4), 2.0)
    mask = torch.ones(1, 4, 4, dtype=torch.bool)
    cands = torch.stack([torch.full((4, 4), 1.0), torch.full((4, 4), 2.2), torch.full((4, 4), 3.0)])[None].requires_grad_()
    logits = torch.zeros(1, 3, 4, 4, requires_grad=True)
    best, choice = speculation_terms(cands, torch.softmax(logits, dim=1), gt, mask)
    assert float(best) == pytest.approx(0.1)  # |2.2 - 2| / 2, the nearest candidate
    assert float(choice) == pytest.approx(float(torch.log(torch.tensor(3.0))))  # uniform over 3
    (best + choice).backward()
    assert float(cands.grad[0, 1].abs().sum()) > 0 and float(cands.grad[0, [0, 2]].abs().sum()) == 0
    assert float(logits.grad[0, 1].mean()) < 0 < float(logits.grad[0, 0].mean())  # raises the winner's score


def test_training_loss_has_the_speculation_terms() -> None:
    from zipmvs_ros.training.loss import LossWeights, zipmvs_loss

    torch.manual_seed(0)
    s = make_sample(8, "object", (64, 80), 3)
    item = frames_to_item(s.frames, s.depth_min, s.depth_max)
    model = ZipMVS().train()
    b = {k: v.unsqueeze(0) for k, v in item.items()}
    out = model(b["images"], b["intrinsics"], b["world_T_cam"].double(), b["depth_min"], b["depth_max"])
    assert "speculative2_best" not in zipmvs_loss(out, b["depth_gt"], b["mask"])[1]  # off by default
    loss, terms = zipmvs_loss(out, b["depth_gt"], b["mask"], LossWeights(speculative_best=0.5, speculative_choice=0.1))
    for level in (2, 1):
        assert terms[f"speculative{level}_best"] <= terms[f"speculative{level}"] + 1e-6
        assert terms[f"speculative{level}_choice"] > 0
    loss.backward()
    assert model.gds["2"].head[-1].weight.grad.abs().sum() > 0


def test_speculation_replaced_by_input_copies_the_previous_depth_and_undoes_itself() -> None:
    from torch.nn import functional as F

    torch.manual_seed(0)
    s = make_sample(9, "object", (64, 80), 3)
    b = {k: v.unsqueeze(0) for k, v in frames_to_item(s.frames, s.depth_min, s.depth_max).items()}
    model = ZipMVS().eval()
    inputs = (b["images"], b["intrinsics"], b["world_T_cam"].double(), b["depth_min"], b["depth_max"])

    def spec_vs_input(out: object) -> float:
        lvl, prev = out.levels[2], out.levels[3].depth  # type: ignore[attr-defined]
        up = F.interpolate(prev, size=tuple(lvl.depth.shape[2:]), mode="bilinear", align_corners=False)
        return float((lvl.speculative - up).abs().max())

    with torch.inference_mode():
        learned = model(*inputs)
        with speculation_replaced_by_input(model):
            copied = model(*inputs)
        again = model(*inputs)
    assert spec_vs_input(learned) > 1e-4  # an untrained speculator still moves its input
    assert spec_vs_input(copied) == 0.0
    # The copy is one of the level's hypotheses, and level 3 (no GDS) is untouched.
    assert float((copied.levels[2].hypotheses - copied.levels[2].speculative).abs().amin(dim=1).max()) == 0.0
    assert torch.equal(copied.levels[3].depth, learned.levels[3].depth)
    assert torch.equal(again.depth, learned.depth)  # hooks removed on exit
    assert all(not m._forward_hooks for m in model.gds.values())
