"""GDS diagnostics: the statistics are shares and errors in range, computed on valid pixels."""
from __future__ import annotations

import pytest
import torch

from zipmvs_ros.data.synthetic import make_sample
from zipmvs_ros.data.training_set import frames_to_item
from zipmvs_ros.errors import ConfigError
from zipmvs_ros.model.config import ZipMVSConfig
from zipmvs_ros.model.zipmvs import ZipMVS
from zipmvs_ros.training.speculator_report import speculator_report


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
    with pytest.raises(ConfigError, match="no GDS"):
        speculator_report(ZipMVS(ZipMVSConfig(use_gds=False)), [item])
