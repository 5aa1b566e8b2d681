"""Weight-space interpolation of two checkpoints."""
from __future__ import annotations

import pytest
import torch

from zipmvs_ros.errors import CheckpointError
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.training.weight_average import average_states, interpolate_state


def test_interpolation_ends_and_middle() -> None:
    torch.manual_seed(0)
    a, b = ZipMVS().state_dict(), ZipMVS().state_dict()
    for key in a:
        if a[key].is_floating_point():
            b[key] = a[key] + 1.0
    mid = interpolate_state(a, b, 0.25)
    key = next(k for k, v in a.items() if v.is_floating_point())
    assert torch.allclose(mid[key], a[key] + 0.25)
    assert all(torch.equal(interpolate_state(a, b, 1.0)[k], b[k]) for k in b)
    counter = next(k for k, v in b.items() if not v.is_floating_point())
    assert torch.equal(mid[counter], b[counter])
    model = ZipMVS()
    model.load_state_dict(mid)  # a loadable state


def test_mismatch_is_refused() -> None:
    a = ZipMVS().state_dict()
    b = dict(a)
    b.pop(next(iter(b)))
    with pytest.raises(CheckpointError, match="keys"):
        interpolate_state(a, b, 0.5)
    with pytest.raises(CheckpointError, match="alpha"):
        interpolate_state(a, a, 1.5)


def test_cli_scores_each_alpha_and_exports_the_best(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json

    from zipmvs_ros.model.checkpoint import load_model, read_checkpoint, save_checkpoint
    from zipmvs_ros.tools.interpolate import main

    torch.manual_seed(0)
    save_checkpoint(tmp_path / "a.pt", ZipMVS())
    # B was fine-tuned with a setting that leaves the weights' shapes alone: every alpha runs with it.
    save_checkpoint(tmp_path / "b.pt", ZipMVS(ZipMVSConfig(interval_cap=1.25)))
    out = tmp_path / "best.pt"
    rc = main(["--a", str(tmp_path / "a.pt"), "--b", str(tmp_path / "b.pt"), "--alphas", "0,1",
               "--run-dir", str(tmp_path / "run"), "--size", "64x80", "--train-scenes", "2", "--val-scenes", "1",
               "--views", "3", "--batch-size", "1", "--bn-recalibrate", "1", "--export", str(out), "--threads", "1"])
    assert rc == 0
    results = json.loads((tmp_path / "run" / "interpolation.json").read_text())
    assert set(results) == {"0.0", "1.0"}
    best = max(results, key=lambda k: results[k]["score"])
    assert read_checkpoint(out)["metadata"]["interpolation"]["alpha"] == float(best)
    assert load_model(out).config.interval_cap == 1.25
    assert load_model(tmp_path / "run" / "alpha_0.0.pt").config.interval_cap == 1.25
    # A checkpoint of another architecture is refused with a message, not a traceback.
    save_checkpoint(tmp_path / "c.pt", ZipMVS(ZipMVSConfig(hypothesis_offsets=True)))
    assert main(["--a", str(tmp_path / "a.pt"), "--b", str(tmp_path / "c.pt"), "--alphas", "0",
                 "--run-dir", str(tmp_path / "run3"), "--size", "64x80", "--train-scenes", "2", "--val-scenes", "1",
                 "--views", "3", "--batch-size", "1", "--threads", "1"]) != 0
    assert main(["--a", str(tmp_path / "a.pt"), "--b", str(tmp_path / "b.pt"), "--alphas", "x",
                 "--run-dir", str(tmp_path / "run2")]) != 0


def test_soup_is_the_uniform_mean() -> None:
    torch.manual_seed(0)
    states = [ZipMVS().state_dict() for _ in range(3)]
    key = next(k for k, v in states[0].items() if v.is_floating_point())
    for i, st in enumerate(states):
        st[key] = torch.full_like(st[key], float(i))
    soup = average_states(states)
    assert torch.allclose(soup[key], torch.full_like(soup[key], 1.0))
    other = next(k for k, v in states[0].items() if v.is_floating_point() and k != key)
    assert torch.allclose(soup[other], (states[0][other] + states[1][other] + states[2][other]) / 3, atol=1e-6)
    with pytest.raises(CheckpointError):
        average_states([])


def test_weight_ema_moves_by_one_minus_decay_and_copies_buffers() -> None:
    from zipmvs_ros.errors import ConfigError
    from zipmvs_ros.training.weight_average import WeightEma

    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Linear(3, 2), torch.nn.BatchNorm1d(2))
    ema = WeightEma(model, 0.75)
    start = [p.detach().clone() for p in model.parameters()]
    with torch.no_grad():
        for p in model.parameters():
            p.add_(4.0)
        model[1].running_mean.fill_(2.5)
    ema.update(model)
    for avg, s in zip(ema.model.parameters(), start):
        assert torch.allclose(avg, s + 1.0)  # 0.75 * s + 0.25 * (s + 4)
        assert not avg.requires_grad
    assert torch.equal(ema.model[1].running_mean, model[1].running_mean)
    assert next(model.parameters()).requires_grad  # the trained model is untouched
    restored = WeightEma(model, 0.75)
    restored.load_state_dict(ema.state_dict())
    assert all(torch.equal(a, b) for a, b in zip(restored.model.parameters(), ema.model.parameters()))
    for bad in (0.0, 1.0, -0.1):
        with pytest.raises(ConfigError, match="decay"):
            WeightEma(model, bad)
