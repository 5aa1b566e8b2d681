"""The photometric sweep: consistent views peak at GT; a known pose error moves the peak by the
amount it should; bad input is refused."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from zipmvs_ros.core.camera import invert_pose
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.synthetic import make_sample
from zipmvs_ros.errors import InputError
from zipmvs_ros.training.photometric_agreement import (
    ncc_sweep,
    summarise,
    view_set_photometric_agreement,
    windowed_ncc,
)


@pytest.fixture(scope="module")
def frames() -> list[Frame]:
    return make_sample(3, "object", (120, 160), 3).frames


def _scaled_baseline(ref: Frame, src: Frame, scale: float) -> Frame:
    """``src`` moved so that its translation from ``ref`` is ``scale`` times the true one."""
    src_T_ref = invert_pose(src.world_T_cam) @ ref.world_T_cam
    src_T_ref[:3, 3] *= scale
    return dataclasses.replace(src, world_T_cam=ref.world_T_cam @ invert_pose(src_T_ref))


def test_windowed_ncc_of_an_image_with_itself_and_its_negative() -> None:
    img = np.random.default_rng(0).random((32, 40)).astype(np.float32)
    assert np.allclose(windowed_ncc(img, img)[4:-4, 4:-4], 1.0, atol=1e-3)
    assert np.allclose(windowed_ncc(img, 1.0 - img)[4:-4, 4:-4], -1.0, atol=1e-3)


def test_consistent_views_peak_at_gt(frames: list[Frame]) -> None:
    pairs = view_set_photometric_agreement(frames)
    assert len(pairs) == 2
    for pair in pairs:
        assert abs(pair.peak_offset) < 0.005 and pair.sharpness > 0.005 and pair.pixels > 1000
        assert pair.pixel_argmax_within_one > 0.3
        assert pair.mean_curve.shape == pair.offsets.shape == (31,)
    summary = summarise(pairs)
    assert summary["pairs"] == 2 and summary["pairs_peak_within_1pct"] == 1.0


def test_a_longer_baseline_moves_the_peak_to_the_depth_it_implies(frames: list[Frame]) -> None:
    # A translation 5 % too long matches the images where 1/d * 1.05 = 1/d_gt: 1 + offset = 1 / 1.05.
    pair = ncc_sweep(frames[0], _scaled_baseline(frames[0], frames[1], 1.05))
    assert pair.peak_offset == pytest.approx(1 / 1.05 - 1, abs=0.006)
    consistent = ncc_sweep(frames[0], frames[1])
    assert summarise([consistent, pair])["median_abs_peak_offset"] > 0.02


def test_refusals(frames: list[Frame]) -> None:
    with pytest.raises(InputError, match="no GT depth"):
        ncc_sweep(dataclasses.replace(frames[1], depth_gt=None), frames[0])
    small = dataclasses.replace(frames[1], image=frames[1].image[:60].copy(), depth_gt=None)
    with pytest.raises(InputError, match="differ in size"):
        ncc_sweep(frames[0], small)
    with pytest.raises(InputError, match="at least one source"):
        view_set_photometric_agreement(frames[:1])
    with pytest.raises(InputError, match="no pairs"):
        summarise([])
