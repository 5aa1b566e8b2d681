"""The command-line tools' shared helpers."""
from __future__ import annotations

import argparse
import json
import math

import numpy as np
import pytest

from zipmvs_ros.tools.cli_common import finite_or_null, format_size, parse_size, strict_json


def test_strict_json_writes_null_for_non_finite_floats() -> None:
    value = {"a": float("nan"), "b": [1.0, float("inf"), (-float("inf"), 2)], "c": {"d": 0.5, "e": "x"}, "f": None}
    text = strict_json(value, indent=None)
    assert "NaN" not in text and "Infinity" not in text

    def refuse(constant: str) -> None:
        raise ValueError(constant)

    assert json.loads(text, parse_constant=refuse) == {"a": None, "b": [1.0, None, [None, 2]],
                                                       "c": {"d": 0.5, "e": "x"}, "f": None}
    # Finite values and non-floats pass unchanged; the input is not modified.
    assert finite_or_null(3) == 3 and finite_or_null(True) is True
    assert math.isnan(value["a"])


def test_strict_json_takes_numpy_scalars_and_non_string_keys() -> None:
    value = {"a": np.float32(1.5), "b": [np.int64(2), np.float64("nan"), np.bool_(True)], 3: "x"}
    out = finite_or_null(value)
    assert out == {"a": 1.5, "b": [2, None, True], "3": "x"}
    assert type(out["a"]) is float and type(out["b"][0]) is int and type(out["b"][2]) is bool
    assert json.loads(strict_json(value)) == out


def test_parse_size_round_trip_and_refusals() -> None:
    assert parse_size("256x320") == (256, 320)
    assert format_size(parse_size("48X64")) == "48x64"
    for bad in ("256", "ax320", "8x8"):
        with pytest.raises(argparse.ArgumentTypeError):
            parse_size(bad)
