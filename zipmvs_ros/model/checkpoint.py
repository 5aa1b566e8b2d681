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


def default_weights_path() -> Path:
    """Path of the weights shipped inside the package (zipmvs_ros/weights/)."""
    path = Path(str(resources.files("zipmvs_ros") / "weights" / DEFAULT_WEIGHTS))
    if not path.is_file():
        raise CheckpointError(f"shipped weights {path} are missing; reinstall zipmvs_ros or pass --weights")
    return path
