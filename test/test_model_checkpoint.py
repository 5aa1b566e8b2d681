"""Checkpoint round trip, version and architecture checks."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from zipmvs_ros.errors import CheckpointError
from zipmvs_ros.model.checkpoint import VERSION, load_model, read_checkpoint, save_checkpoint
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS
from test_model_shapes import make_inputs


def test_round_trip_identical_outputs(tmp_path: Path) -> None:
    torch.manual_seed(3)
    model = ZipMVS(ZipMVSConfig(theta_init=(0.07, 0.03))).eval()
    path = save_checkpoint(tmp_path / "w.pt", model, metadata={"note": "test"})
    loaded = load_model(path)
    assert loaded.config == model.config
    inputs = make_inputs(1, 3, 64, 64)
    with torch.inference_mode():
        assert torch.equal(model(*inputs).depth, loaded(*inputs).depth)
    assert read_checkpoint(path)["metadata"] == {"note": "test"}


def test_mismatched_version_refused(tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "w.pt", ZipMVS())
    payload = torch.load(path, weights_only=True)
    payload["version"] = VERSION + 1
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match=f"version {VERSION + 1}"):
        load_model(path)


def test_architecture_mismatch_refused(tmp_path: Path) -> None:
    path = save_checkpoint(tmp_path / "w.pt", ZipMVS())
    payload = torch.load(path, weights_only=True)
    payload["state_dict"].pop(next(iter(payload["state_dict"])))
    torch.save(payload, path)
    with pytest.raises(CheckpointError, match="does not match"):
        load_model(path)


def test_not_a_checkpoint(tmp_path: Path) -> None:
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a torch file")
    with pytest.raises(CheckpointError, match="cannot be read"):
        read_checkpoint(bad)
    torch.save({"weights": torch.zeros(1)}, bad)
    with pytest.raises(CheckpointError, match="not a zipmvs_ros checkpoint"):
        read_checkpoint(bad)
    with pytest.raises(CheckpointError, match="does not exist"):
        read_checkpoint(tmp_path / "missing.pt")


def test_widened_regulariser_starts_as_the_checkpoint_and_reads_the_offsets() -> None:
    from zipmvs_ros.model.checkpoint import widen_input_channels

    torch.manual_seed(0)
    old = ZipMVS().eval()
    new = ZipMVS(ZipMVSConfig(hypothesis_offsets=True)).eval()
    state = widen_input_channels(old.state_dict(), new.state_dict())
    new.load_state_dict(state, strict=True)
    for level in ("1", "2"):
        assert new.regularizers[level].enc0[0].weight.shape[1] == 2
        assert torch.count_nonzero(new.regularizers[level].enc0[0].weight[:, 1]) == 0
    assert new.regularizers["3"].enc0[0].weight.shape[1] == 1  # level 3 has no centre
    b = make_inputs(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(old(*b).depth, new(*b).depth)
        new.regularizers["1"].enc0[0].weight[:, 1] = 0.5
        assert not torch.allclose(old(*b).depth, new(*b).depth)
    # The widening leaves everything else alone and does not modify its input.
    assert old.state_dict()["regularizers.1.enc0.0.weight"].shape[1] == 1
