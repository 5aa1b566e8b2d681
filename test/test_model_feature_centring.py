"""Level-1 feature centring: the bias edit removes the mean, leaves levels 2/3 and GDS's view alone."""
from __future__ import annotations

import pytest
import torch

from zipmvs_ros.data.synthetic import make_sample
from zipmvs_ros.data.training_set import frames_to_item
from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.checkpoint import load_model, read_checkpoint
from zipmvs_ros.model.feature_centring import (
    feature_means,
    remove_level1_feature_mean,
    remove_level3_feature_mean,
    with_coarse_feature_bias,
)
from zipmvs_ros.training.cost_profile import cost_profile


def _item(seed: int, hw: tuple[int, int] = (128, 160)) -> dict[str, torch.Tensor]:
    s = make_sample(seed, "object", hw, 3)
    return frames_to_item(s.frames, s.depth_min, s.depth_max)


def _run(model, item):  # noqa: ANN001, ANN202 - test helper
    b = {k: v.unsqueeze(0) for k, v in item.items()}
    captured = {}
    handle = model.gds["1"].register_forward_hook(lambda _m, _i, out: captured.setdefault("gds", out))
    try:
        with torch.no_grad():
            feats = model.fpn(b["images"][:, 0])
            out = model(b["images"], b["intrinsics"], b["world_T_cam"].double(), b["depth_min"], b["depth_max"])
    finally:
        handle.remove()
    return feats, out, captured["gds"]


def test_edit_removes_the_level1_mean_and_changes_nothing_else_upstream() -> None:
    model = load_model()
    items = [_item(1), _item(2)]
    mean = feature_means(model, [i["images"][0] for i in items])[1]
    feats0, out0, gds0 = _run(model, items[0])
    assert float(mean.pow(2).mean().sqrt()) > 1.0  # the shipped weights' level-1 features carry a mean
    residual = remove_level1_feature_mean(model, mean)
    assert residual < 1e-4
    feats1, out1, gds1 = _run(model, items[0])
    # Level 1 lost exactly the mean (a constant shift); levels 2 and 3 are untouched.
    assert torch.allclose(feats1[1], feats0[1] - mean.view(1, -1, 1, 1), atol=1e-4)
    assert torch.equal(feats1[2], feats0[2]) and torch.equal(feats1[3], feats0[3])
    assert torch.equal(out1.levels[2].depth, out0.levels[2].depth)
    # GDS at level 1 sees what it saw (inside the one-pixel border of its 3x3 offset conv).
    spec0, spec1 = gds0[0][..., 2:-2, 2:-2], gds1[0][..., 2:-2, 2:-2]
    assert torch.allclose(spec1, spec0, rtol=1e-4, atol=1e-5)
    # The means over the images it was estimated on are now near zero.
    assert float(feature_means(model, [i["images"][0] for i in items])[1].abs().max()) < 1e-4


def test_edit_makes_the_level1_cost_peak_at_gt() -> None:
    model = load_model()
    item = _item(11)
    before = cost_profile(model, [("s", item)], step=0.02, half_width=8)["s"]["level1"]
    remove_level1_feature_mean(model, feature_means(model, [item["images"][0]])[1])
    after = cost_profile(model, [("s", item)], step=0.02, half_width=8)["s"]["level1"]
    assert before["feature_mean_ratio"] > 1.0 > 5 * after["feature_mean_ratio"]
    assert before["peak_contrast"] < 0.2 < after["peak_contrast"]


def test_level3_edit_needs_the_bias_and_shifts_only_level3() -> None:
    model = load_model()
    item = _item(3)
    with pytest.raises(ConfigError, match="coarse_feature_bias"):
        remove_level3_feature_mean(model, torch.zeros(64))
    feats0, out0, _ = _run(model, item)
    widened = with_coarse_feature_bias(model)
    assert widened.config.coarse_feature_bias and with_coarse_feature_bias(widened) is widened
    _, out_w, _ = _run(widened, item)
    assert torch.equal(out_w.depth, out0.depth)  # a zero bias: the same network
    mean = feature_means(widened, [item["images"][0]])[3]
    assert float(mean.pow(2).mean().sqrt()) > 0.3  # the shipped level-3 features carry a mean
    remove_level3_feature_mean(widened, mean)
    feats1, _, _ = _run(widened, item)
    assert torch.allclose(feats1[3], feats0[3] - mean.view(1, -1, 1, 1), atol=1e-5)
    assert torch.equal(feats1[1], feats0[1]) and torch.equal(feats1[2], feats0[2])
    assert float(feats1[3].mean(dim=(0, 2, 3)).abs().max()) < 1e-4
    with pytest.raises(ConfigError, match="shape"):
        remove_level3_feature_mean(widened, torch.zeros(3))


def test_edit_refuses_a_wrong_shape() -> None:
    with pytest.raises(ConfigError, match="shape"):
        remove_level1_feature_mean(load_model(), torch.zeros(3))
    with pytest.raises(ConfigError, match="no images"):
        feature_means(load_model(), [])


def test_centre_features_tool(tmp_path) -> None:  # noqa: ANN001 - pytest fixture
    from zipmvs_ros.tools import centre_features

    assert centre_features.main(["--out", str(tmp_path / "x.pt")]) == 1  # no data named: refused
    assert centre_features.main(["--out", str(tmp_path / "x.pt"), "--synthetic", "1", "--levels", "2"]) == 1
    out = tmp_path / "centred.pt"
    assert centre_features.main(["--out", str(out), "--synthetic", "2", "--size", "64x80", "--threads", "1"]) == 0
    meta = read_checkpoint(out)["metadata"]["feature_centring"]
    assert meta["samples"] == 2 and meta["residual"] < 1e-4 and meta["batchnorm_reestimated"] == ["regularizers.1"]
    shipped, edited = load_model().state_dict(), load_model(out).state_dict()
    changed = {k for k in shipped if not torch.equal(shipped[k], edited[k])}
    assert "fpn.lateral1.bias" in changed
    assert all(k.startswith(("fpn.lateral1.", "gds.1.", "regularizers.1.")) for k in changed)
    assert not any(k.startswith("regularizers.1.") and not k.endswith(("running_mean", "running_var",
                                                                         "num_batches_tracked")) for k in changed)
    both = tmp_path / "centred13.pt"
    assert centre_features.main(["--out", str(both), "--synthetic", "2", "--size", "64x80", "--threads", "1",
                                 "--levels", "1,3"]) == 0
    payload = read_checkpoint(both)
    assert payload["config"]["coarse_feature_bias"] is True
    assert payload["metadata"]["feature_centring"]["batchnorm_reestimated"] == [
        "regularizers.1", "view_weights", "regularizers.3"]
    assert float(payload["state_dict"]["fpn.out3.bias"].abs().max()) > 0.0
