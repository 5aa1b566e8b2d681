"""Tests of zipmvs_ros.core.preview: colour mapping, colour bars, composition, PNG output."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.preview import (
    colorize,
    colormap_lut,
    colour_bar,
    compose_preview,
    confidence_panel,
    depth_panel,
    robust_range,
    save_png,
    textured,
    trusted_depth,
    UNTRUSTED,
)

TURBO = colormap_lut(cv2.COLORMAP_TURBO)


def _ramp_depth(h: int = 60, w: int = 80) -> np.ndarray:
    depth = np.tile(np.linspace(1.0, 5.0, w, dtype=np.float32), (h, 1))
    depth[:10, :10] = np.nan
    return depth


def _lut_index(px: np.ndarray) -> int:
    """Index of the turbo colour nearest to an RGB pixel."""
    return int(np.argmin(np.abs(TURBO.astype(int) - px.astype(int)).sum(axis=1)))


def test_colorize_endpoints_clip_and_nan() -> None:
    vals = np.array([[0.0, 10.0, -5.0, 20.0, np.nan, np.inf]])
    rgb = colorize(vals, (0.0, 10.0))
    assert rgb.shape == (1, 6, 3) and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[0, [0, 2]], [TURBO[0], TURBO[0]])
    np.testing.assert_array_equal(rgb[0, [1, 3]], [TURBO[255], TURBO[255]])
    np.testing.assert_array_equal(rgb[0, 4:], 0)
    np.testing.assert_array_equal(colorize(np.array([[5.0]]), (0.0, 10.0))[0, 0], TURBO[128])


def test_robust_range() -> None:
    vals = np.concatenate([np.linspace(0.0, 1.0, 101), [1000.0, np.nan]])
    lo, hi = robust_range(vals, (0.0, 99.0))
    assert lo == 0.0 and hi < 2.0
    assert robust_range(np.full(3, np.nan)) == (0.0, 1.0)
    lo, hi = robust_range(np.full(4, 2.0))
    assert lo == 2.0 and hi > lo
    with pytest.raises(ConfigError):
        robust_range(vals, (50.0, 10.0))


def test_colour_bar_gradient_and_ticks() -> None:
    bar = colour_bar(200, (1.0, 5.0), cv2.COLORMAP_TURBO, label="depth [m]")
    assert bar.shape[0] == 200 and bar.dtype == np.uint8
    # The strip: a column whose rows run from the last LUT colour (top) to the first (bottom).
    col = bar[:, 6]
    top_rows = np.nonzero((col == TURBO[255]).all(axis=1))[0]
    bottom_rows = np.nonzero((col == TURBO[0]).all(axis=1))[0]
    assert top_rows.size and bottom_rows.size and top_rows.max() < bottom_rows.min()
    assert len({tuple(c) for c in col}) > 50  # a gradient, not one colour
    # Tick values and label are drawn as white text right of the strip.
    text = bar.min(axis=2) > 200
    assert text[:, 20:].sum() > 50
    assert text[:20].any()  # label line at the top


def test_depth_panel_nan_black_and_bar_attached() -> None:
    depth = _ramp_depth()
    panel = depth_panel(depth)
    assert panel.shape[0] == 60 and panel.shape[1] > 80
    np.testing.assert_array_equal(panel[:10, :10], 0)
    # Left columns near the low end of the range, right columns near the high end.
    assert _lut_index(panel[30, 0]) < 20 and _lut_index(panel[30, 79]) > 235
    # The bar (right of the map) has a different background than the map.
    assert (panel[:, 80:] == (40, 40, 40)).all(axis=2).any()


def test_given_range_is_used() -> None:
    depth = np.full((40, 40), 3.0, np.float32)
    panel = depth_panel(depth, value_range=(3.0, 4.0))
    np.testing.assert_array_equal(panel[20, 20], TURBO[0])


def test_confidence_panel_fixed_range() -> None:
    conf = np.zeros((50, 50), np.float32)
    conf[:, 25:] = 1.0
    viridis = colormap_lut(cv2.COLORMAP_VIRIDIS)
    panel = confidence_panel(conf, height=100)
    assert panel.shape[0] == 100
    np.testing.assert_array_equal(panel[50, 10], viridis[0])
    np.testing.assert_array_equal(panel[50, 90], viridis[255])


def test_compose_preview_layout(tmp_path: Path) -> None:
    image = np.full((120, 160, 3), (10, 200, 30), np.uint8)
    depth = _ramp_depth()
    conf = np.full((60, 80), 0.5, np.float32)
    out = compose_preview(image, depth, conf, min_height=240)
    assert out.dtype == np.uint8 and out.ndim == 3 and out.shape[0] == 240
    # Image panel first, enlarged to height 240 (width 320), then a black separator.
    np.testing.assert_array_equal(out[:, :320], np.broadcast_to((10, 200, 30), (240, 320, 3)))
    np.testing.assert_array_equal(out[:, 320:324], 0)
    # The NaN corner of the depth (rows/cols 0..9 at 60 px -> 0..39 at 240 px) is black.
    np.testing.assert_array_equal(out[:40, 324:364], 0)
    without_conf = compose_preview(image, depth, None)
    assert without_conf.shape[1] < out.shape[1]
    path = save_png(tmp_path / "p.png", out)
    back = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(back, out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.png"]


def _space_view() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A 'station' (textured block, depth 10-12 m, its 1-pixel rim of sky at the station's depth as
    a network gives it) on a black sky the network gave 90-150 m to, with a low-confidence band
    inside the station: (image, depth, confidence)."""
    rng = np.random.default_rng(1)
    image = np.zeros((60, 80, 3), np.uint8)
    image[15:45, 20:60] = rng.integers(60, 256, (30, 40, 3), dtype=np.uint8)
    depth = np.linspace(90.0, 150.0, 80)[None, :].repeat(60, axis=0)
    depth[14:46, 19:61] = np.linspace(10.0, 12.0, 42)[None, :]
    conf = np.full((60, 80), 0.9, np.float32)
    conf[15:20, 20:60] = 0.2
    return image, depth, conf


def test_textured_finds_the_object_not_the_black_sky() -> None:
    image, _, _ = _space_view()
    tex = textured(image)
    assert tex[20:40, 25:55].all()
    assert not tex[:10].any() and not tex[:, :15].any()
    assert tex[15:45, 19].all() and not tex[15:45, 18].any()  # the rim: 1 pixel outside
    assert not textured(np.full((8, 8), 200, np.uint8)).any()


def test_trusted_depth_rules() -> None:
    image, depth, conf = _space_view()
    depth[30, 30] = np.nan
    depth[31, 31] = -1.0
    keep = trusted_depth(depth, conf, 0.3, image)
    assert keep[25:40, 25:55].sum() == 15 * 30 - 2 and not keep[30, 30] and not keep[31, 31]
    assert not keep[15:20, 20:60].any()  # confidence 0.2 <= 0.3
    assert not keep[:10].any()  # the sky: confident, but no texture
    conf[40, 40] = 0.3
    assert not trusted_depth(depth, conf, 0.3)[40, 40]  # strictly above, as fusion
    assert trusted_depth(depth, conf, 0.3)[:10].all()  # without the image only confidence counts
    small = cv2.resize(image, (40, 30), interpolation=cv2.INTER_NEAREST)
    assert not trusted_depth(depth, conf, 0.3, small)[:10].any()  # image of another size: resized
    with pytest.raises(InputError):
        trusted_depth(depth, conf[:10])


def test_preview_of_untrusted_pixels_is_neutral_and_the_range_comes_from_kept_pixels() -> None:
    image, depth, conf = _space_view()
    keep = trusted_depth(depth, conf, 0.3, image)
    out = compose_preview(image, depth, conf, min_height=60, keep=keep)
    panel = out[:, 84:84 + 80]  # image panel (80 columns) + 4-column separator
    np.testing.assert_array_equal(panel[:10], np.broadcast_to(UNTRUSTED, (10, 80, 3)))
    np.testing.assert_array_equal(panel[15:20, 20:60], np.broadcast_to(UNTRUSTED, (5, 40, 3)))
    # The kept station spans the whole scale: 10 m near blue, 12 m near dark red; sky depth
    # (up to 150 m) does not stretch it.
    assert _lut_index(panel[30, 19]) < 20 and _lut_index(panel[30, 60]) > 235
    # Grey is no colour of the scale.
    assert np.abs(TURBO.astype(int) - np.array(UNTRUSTED)).sum(axis=1).min() > 60
    # Without keep every finite depth is coloured and the sky takes the top of the range.
    plain = compose_preview(image, depth, conf, min_height=60)[:, 84:84 + 80]
    assert _lut_index(plain[5, 79]) > 235 and _lut_index(plain[30, 60]) < 20
    # The confidence panel is unchanged by keep.
    np.testing.assert_array_equal(out[:, -plain.shape[1]:], compose_preview(image, depth, conf, min_height=60)[:, -plain.shape[1]:])


def test_keep_must_match_the_map() -> None:
    with pytest.raises(InputError):
        depth_panel(np.ones((4, 4)), keep=np.ones((4, 5), bool))
    with pytest.raises(InputError):
        depth_panel(np.ones((4, 4)), keep=np.ones((4, 4), np.uint8))


def test_errors(tmp_path: Path) -> None:
    with pytest.raises(ConfigError):
        colorize(np.zeros((2, 2)), (1.0, 1.0))
    with pytest.raises(InputError):
        colorize(np.zeros(4), (0.0, 1.0))
    with pytest.raises(ConfigError):
        colour_bar(8, (0.0, 1.0))
    with pytest.raises(InputError):
        compose_preview(np.zeros((4, 4, 3), np.float32), np.zeros((4, 4)))
    with pytest.raises(InputError):
        save_png(tmp_path / "nodir" / "a.png", np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(InputError):
        save_png(tmp_path / "a.png", np.zeros((4, 4, 3), np.float32))
