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
