"""Small helpers shared by the command-line tools: logging set-up and argument parsing."""
from __future__ import annotations

import argparse
import logging
import sys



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
