"""Versioned checkpoints: plain dicts (format tag, version, config, state_dict, metadata).

Loaded with ``torch.load(weights_only=True)`` and ``strict=True``: nothing is unpickled beyond
tensors and plain containers, and a checkpoint that does not match the architecture is refused.
"""
from __future__ import annotations

import logging
import os
import tempfile
from importlib import resources
from pathlib import Path
from typing import Any

import torch

from zipmvs_ros.errors import CheckpointError, ConfigError
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS

LOG = logging.getLogger(__name__)
FORMAT = "zipmvs_ros.checkpoint"
VERSION = 1
DEFAULT_WEIGHTS = "zipmvs.pt"


def save_checkpoint(path: str | Path, model: ZipMVS, metadata: dict[str, Any] | None = None, extra: dict[str, Any] | None = None) -> Path:
    """Write ``model`` (config + state_dict) to ``path`` atomically.

    Args:
        metadata: JSON-like facts about the weights (training data, iterations, ...).
        extra: further plain entries (optimizer state, step) for resumable training.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload: dict[str, Any] = {
        "format": FORMAT,
        "version": VERSION,
        "config": model.config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "metadata": dict(metadata or {}),
    }
    if extra:
        payload.update(extra)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.chmod(tmp, 0o644)  # mkstemp creates 0600; weights are meant to be shared
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """Load and validate a checkpoint dict (no model built). Raises CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for corrupt files
        raise CheckpointError(f"checkpoint {path} cannot be read ({exc}); is it a zipmvs_ros checkpoint?") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a zipmvs_ros checkpoint (missing format tag {FORMAT!r})")
    version = payload.get("version")
    if version != VERSION:
        raise CheckpointError(
            f"{path} has checkpoint version {version}, this zipmvs_ros reads version {VERSION}; "
            "re-export it with the matching release"
        )
    for key in ("config", "state_dict"):
        if key not in payload:
            raise CheckpointError(f"{path} lacks the {key!r} entry")
    return payload


def load_model(
    path: str | Path | None = None,
    device: str | torch.device = "cpu",
    overrides: dict[str, Any] | None = None,
) -> ZipMVS:
    """Build the network from a checkpoint and load its weights (strict), in eval mode.

    Args:
        path: checkpoint file; None loads the shipped default weights.
        device: where to put the model.
        overrides: config fields that do not change the weights (e.g. source_features,
            warp_chunk_mb) to replace.
    """
    path = default_weights_path() if path is None else Path(path)
    payload = read_checkpoint(path)
    try:
        config = ZipMVSConfig.from_dict(payload["config"])
        if overrides:
            config = ZipMVSConfig.from_dict({**config.to_dict(), **overrides})
    except (ConfigError, TypeError) as exc:
        raise CheckpointError(f"{path} holds an invalid config: {exc}") from exc
    model = ZipMVS(config)
    try:
        model.load_state_dict(payload["state_dict"], strict=True)
    except RuntimeError as exc:
        raise CheckpointError(f"{path} does not match the ZipMVS architecture: {exc}") from exc
    LOG.info("loaded ZipMVS weights from %s", path)
    return model.to(device).eval()


def widen_input_channels(state: dict[str, torch.Tensor], target: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Fit convolution weights to a model whose same layers read more input channels.

    A weight of ``state`` shaped (C_out, C_in, k...) whose ``target`` counterpart is
    (C_out, C_in + extra, k...) is copied into the first C_in input channels and zero on the
    others, so the widened network computes exactly what the checkpoint's did (e.g. the
    regularisers of levels 2 and 1 with ``hypothesis_offsets`` on). Every other entry is kept.

    Args:
        state: checkpoint state dict; target: the new model's state dict (shapes only).

    Returns:
        a new dict (the input is not modified).
    """
    out = dict(state)
    for key, value in state.items():
        want = target.get(key)
        if want is None or want.shape == value.shape or value.dim() < 3 or want.dim() != value.dim():
            continue
        if want.shape[0] == value.shape[0] and want.shape[2:] == value.shape[2:] and want.shape[1] > value.shape[1]:
            wide = torch.zeros(want.shape, dtype=value.dtype)
            wide[:, : value.shape[1]] = value
            out[key] = wide
            LOG.info("%s widened from %d to %d input channels (new ones start at zero)", key, value.shape[1], want.shape[1])
    return out


def default_weights_path() -> Path:
    """Path of the weights shipped inside the package (zipmvs_ros/weights/)."""
    path = Path(str(resources.files("zipmvs_ros") / "weights" / DEFAULT_WEIGHTS))
    if not path.is_file():
        raise CheckpointError(f"shipped weights {path} are missing; reinstall zipmvs_ros or pass --weights")
    return path
