"""Small helpers shared by the command-line tools: logging set-up, argument parsing, strict JSON."""
from __future__ import annotations

import argparse
import json
import logging
import math
import sys
from typing import Any

import numpy as np


def setup_logging(verbose: bool = False) -> None:
    """Log to stderr with a compact format (INFO, or DEBUG when verbose)."""
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def parse_size(text: str) -> tuple[int, int]:
    """Parse 'HxW' (e.g. '256x320') into (H, W)."""
    try:
        h, w = (int(v) for v in text.lower().split("x"))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"size must look like 256x320 (HxW), got {text!r}") from exc
    if h < 16 or w < 16:
        raise argparse.ArgumentTypeError(f"size must be at least 16x16, got {text!r}")
    return h, w


def format_size(hw: tuple[int, int]) -> str:
    """(H, W) -> 'HxW', the text :func:`parse_size` reads."""
    return f"{int(hw[0])}x{int(hw[1])}"


def parse_int_list(text: str) -> list[int]:
    """Parse '2,5,6' into [2, 5, 6]."""
    try:
        return [int(v) for v in text.split(",") if v.strip()]
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers, got {text!r}") from exc


def fail(message: str) -> int:
    """Log an error for the user and return the exit code 1."""
    logging.getLogger("zipmvs").error("%s", message)
    return 1


def finite_or_null(value: Any) -> Any:
    """``value`` made strict-JSON-ready, recursively through dicts, lists and tuples: every NaN or
    infinite float becomes None, numpy scalars become Python numbers, dict keys become strings.

    ``json.dumps`` writes non-finite floats as ``NaN`` / ``Infinity``, which Python reads back but
    strict JSON parsers (jq, browsers, most other languages) refuse, and it cannot write numpy
    scalars at all."""
    if isinstance(value, dict):
        return {str(k): finite_or_null(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite_or_null(v) for v in value]
    if isinstance(value, bool):
        return value
    if isinstance(value, (float, np.floating)):
        number = float(value)
        return number if math.isfinite(number) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.bool_):
        return bool(value)
    return value


def strict_json(value: Any, indent: int | None = 2) -> str:
    """Strict JSON text of ``value``: non-finite floats become null (:func:`finite_or_null`)."""
    return json.dumps(finite_or_null(value), indent=indent, allow_nan=False)
