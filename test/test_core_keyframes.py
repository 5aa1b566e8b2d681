"""Tests of zipmvs_ros.core.keyframes on synthetic trajectories."""
from __future__ import annotations

import logging

import numpy as np
import pytest

from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.keyframes import (
    KeyframeBuffer,
    KeyframeLookahead,
    KeyframePacer,
    Reason,
    TARGET_BASELINE,
    angle_score,
    baseline_score,
    frustum_overlap,
    pair_scores,
    view_score,
)

H, W = 48, 64


def _K(f: float = 100.0) -> np.ndarray:
    return np.array([[f, 0.0, (W - 1) / 2], [0.0, f, (H - 1) / 2], [0.0, 0.0, 1.0]])


def _look_at(centre: list[float] | np.ndarray, target: list[float] | np.ndarray,
             up: tuple[float, float, float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """world_T_cam of an optical frame (z forward, x right, y down) at ``centre`` facing ``target``."""
    c = np.asarray(centre, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = c
    return T


def _frame(T: np.ndarray, stamp: int, f: float = 100.0) -> Frame:
    return Frame(image=np.zeros((H, W, 3), np.uint8), K=_K(f), world_T_cam=T, stamp_ns=stamp)


def _translated(x: float, y: float = 0.0, z: float = 0.0) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = [x, y, z]
    return T


def _yawed(deg: float) -> np.ndarray:
    """Optical frame rotated about its own y (down) axis: a pan."""
    a = np.radians(deg)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    return T


def _orbit(n: int, radius: float) -> list[Frame]:
    """n cameras evenly on a horizontal circle, all facing its centre."""
    frames = []
    for i in range(n):
        a = 2 * np.pi * i / n
        frames.append(_frame(_look_at([radius * np.cos(a), radius * np.sin(a), 0.0], [0, 0, 0]), stamp=i + 1))
    return frames


class TestAngleScore:
    def test_analytic_values(self) -> None:
        np.testing.assert_allclose(
            angle_score(np.array([5.0, 4.0, 15.0, 0.0, 25.0])),
            [1.0, np.exp(-0.5), np.exp(-0.5), np.exp(-12.5), np.exp(-2.0)],
        )


class TestViewScore:
    def test_convergent_pair_at_5_degrees_scores_one(self) -> None:
        d = 10.0
        ref = _frame(_look_at([0, 0, 0], [0, d, 0]), 1, f=5000.0)  # narrow view: one angle everywhere
        b = d * np.tan(np.radians(5.0))
        src = _frame(_look_at([b, 0, 0], [0, d, 0]), 2, f=5000.0)
        assert view_score(ref, src, d) == pytest.approx(1.0, abs=1e-3)
        b15 = d * np.tan(np.radians(15.0))
        src15 = _frame(_look_at([b15, 0, 0], [0, d, 0]), 3, f=5000.0)
        assert view_score(ref, src15, d) == pytest.approx(np.exp(-0.5), abs=2e-3)

    def test_no_baseline_scores_almost_zero(self) -> None:
        ref = _frame(np.eye(4), 1)
        assert view_score(ref, _frame(np.eye(4), 2), 3.0) == pytest.approx(np.exp(-12.5), rel=1e-4)
        assert view_score(ref, _frame(_yawed(10.0), 2), 3.0) < 1e-4

    def test_half_overlap(self) -> None:
        # Footprint at depth 10 is 6.4 m wide; a 3.2 m sideways shift leaves 8 of 16 grid columns.
        ref = _frame(np.eye(4), 1)
        src = _frame(_translated(3.2), 2)
        assert frustum_overlap(ref, src, 10.0) == pytest.approx(0.5)
        assert frustum_overlap(ref, ref, 10.0) == 1.0

    def test_camera_looking_away_or_behind_sees_nothing(self) -> None:
        ref = _frame(np.eye(4), 1)
        away = _frame(_yawed(180.0), 2)
        assert frustum_overlap(ref, away, 5.0) == 0.0
        assert view_score(ref, away, 5.0) == 0.0
        beyond = _frame(_translated(0.0, 0.0, 20.0), 3)  # past the scene, same direction
        assert view_score(ref, beyond, 5.0) == 0.0

    def test_bad_depth_rejected(self) -> None:
        f = _frame(np.eye(4), 1)
        for d in (0.0, -1.0, np.nan):
            with pytest.raises(InputError):
                view_score(f, f, d)
        with pytest.raises(ConfigError):
            view_score(f, f, 1.0, grid_hw=(0, 4))


class TestPairScores:
    def test_orbit_ranks_nearest_neighbours_first(self) -> None:
        frames = _orbit(36, radius=4.0)  # 10 degrees apart
        pairs = pair_scores(frames, depth=4.0, n_src=4)
        ids = [j for j, _ in pairs[0]]
        assert set(ids[:2]) == {1, 35} and set(ids[2:]) == {2, 34}
        assert pairs[0][0][1] == pytest.approx(pairs[0][1][1])  # symmetric neighbours tie
        assert pairs[0][0][1] == pytest.approx(angle_score(np.array(10.0)), abs=0.03)
        ids = [j for j, _ in pairs[10]]
        assert set(ids[:2]) == {9, 11} and set(ids[2:]) == {8, 12}
        assert all(s1 >= s2 for (_, s1), (_, s2) in zip(pairs[5], pairs[5][1:]))

    def test_sideways_line_prefers_five_degree_baseline(self) -> None:
        d = 10.0
        step = d * np.tan(np.radians(2.5))
        frames = [_frame(_translated(i * step), i + 1) for i in range(9)]
        pairs = pair_scores(frames, depth=d, n_src=None)
        assert {j for j, _ in pairs[4][:2]} == {2, 6}  # two steps = 5 degrees
        assert all(j != 4 for j, _ in pairs[4])

    def test_per_view_depths_and_length_check(self) -> None:
        frames = _orbit(6, radius=2.0)
        assert len(pair_scores(frames, depth=[2.0] * 6)) == 6
        with pytest.raises(InputError, match="5 depths for 6 frames"):
            pair_scores(frames, depth=[2.0] * 5)


class TestKeyframeAdmission:
    def test_standing_still_keeps_one_keyframe(self) -> None:
        buf = KeyframeBuffer()
        results = [buf.add(_frame(np.eye(4), i + 1)) for i in range(10)]
        assert results[0].reason is Reason.FIRST
        assert all(r.reason is Reason.TOO_CLOSE and not r.admitted for r in results[1:])
        assert len(buf) == 1

    def test_straight_line_admits_every_fourth_frame(self) -> None:
        buf = KeyframeBuffer(max_size=100, min_translation_ratio=0.1, initial_scene_depth=1.0)
        admitted = [i for i in range(17) if buf.add(_frame(_translated(0.0, 0.0, 0.03 * i), i + 1)).admitted]
        assert admitted == [0, 4, 8, 12, 16]

    def test_scene_depth_scales_the_threshold(self) -> None:
        buf = KeyframeBuffer(min_translation_ratio=0.1, initial_scene_depth=1.0)
        buf.add(_frame(np.eye(4), 1))
        r = buf.add(_frame(_translated(0.15), 2), scene_depth=2.0)  # 0.075 < 0.1
        assert not r.admitted and r.translation_ratio == pytest.approx(0.075)
        r = buf.add(_frame(_translated(0.15), 3), scene_depth=1.0)
        assert r.admitted and r.reason is Reason.TRANSLATION
        with pytest.raises(InputError):
            buf.set_scene_depth(0.0)

    def test_pure_rotation_admitted_by_angle(self) -> None:
        buf = KeyframeBuffer(min_rotation_deg=10.0)
        buf.add(_frame(np.eye(4), 1))
        r = buf.add(_frame(_yawed(8.0), 2))
        assert not r.admitted and r.rotation_deg == pytest.approx(8.0)
        r = buf.add(_frame(_yawed(12.0), 3))
        assert r.admitted and r.reason is Reason.ROTATION and r.rotation_deg == pytest.approx(12.0)
        # Pure rotation gives no triangulation: no useful source view.
        assert buf.select_sources(_frame(_yawed(6.0), 4), n_src=2) == []

    def test_duplicate_stamp_rejected(self) -> None:
        buf = KeyframeBuffer()
        buf.add(_frame(np.eye(4), 7))
        r = buf.add(_frame(_translated(5.0), 7))
        assert not r.admitted and r.reason is Reason.DUPLICATE_STAMP
        assert len(buf) == 1

    def test_backwards_stamp_restarts(self, caplog: pytest.LogCaptureFixture) -> None:
        buf = KeyframeBuffer()
        for i in range(3):
            buf.add(_frame(_translated(float(i)), 100 + i))
        with caplog.at_level(logging.WARNING):
            r = buf.add(_frame(np.eye(4), 50))
        assert r.admitted and r.reason is Reason.RESET and buf.resets == 1
        assert [k.stamp_ns for k in buf.keyframes] == [50]
        assert "older than the last keyframe" in caplog.text

    def test_bad_config_rejected(self) -> None:
        with pytest.raises(ConfigError):
            KeyframeBuffer(max_size=1)
        with pytest.raises(ConfigError):
            KeyframeBuffer(min_translation_ratio=0.0)
        with pytest.raises(ConfigError):
            KeyframeBuffer(eviction="random")
        with pytest.raises(InputError):
            KeyframeBuffer(initial_scene_depth=-2.0)


class TestEviction:
    def test_oldest_evicted(self) -> None:
        buf = KeyframeBuffer(max_size=3, initial_scene_depth=1.0)
        evicted = [buf.add(_frame(_translated(float(i)), i + 1)).evicted for i in range(5)]
        assert evicted[:3] == [None, None, None]
        assert [e.stamp_ns for e in evicted[3:]] == [1, 2]
        assert [k.stamp_ns for k in buf.keyframes] == [3, 4, 5]

    def test_redundant_evicts_oldest_of_closest_pair(self) -> None:
        positions = [0.0, 5.0, 5.3, 9.0]  # 5.0 and 5.3 nearly coincide
        for policy, gone in (("redundant", 2), ("oldest", 1)):
            buf = KeyframeBuffer(max_size=3, initial_scene_depth=1.0, eviction=policy)
            results = [buf.add(_frame(_translated(x), i + 1)) for i, x in enumerate(positions)]
            assert all(r.admitted for r in results)
            assert results[-1].evicted is not None and results[-1].evicted.stamp_ns == gone
            assert len(buf) == 3

    def test_redundant_never_evicts_newest(self) -> None:
        buf = KeyframeBuffer(max_size=2, initial_scene_depth=1.0, eviction="redundant")
        buf.add(_frame(_translated(0.0), 1))
        buf.add(_frame(_translated(5.0), 2))
        r = buf.add(_frame(_translated(5.2), 3))  # closest to keyframe 2; the newest stays
        assert r.evicted is not None and r.evicted.stamp_ns == 2
        assert [k.stamp_ns for k in buf.keyframes] == [1, 3]


class TestSelectSources:
    def test_orbit_sources_best_first_without_reference(self) -> None:
        frames = _orbit(12, radius=3.0)  # 30 degrees apart
        buf = KeyframeBuffer(max_size=12, initial_scene_depth=3.0)
        for f in frames:
            assert buf.add(f).admitted
        ref = frames[3]
        got = buf.select_sources(ref, n_src=2)
        assert {k.stamp_ns for k in got} == {3, 5}  # neighbours of frame 3 (stamps are i+1)
        # A new reference between keyframes 0 and 1 (15 degrees from each).
        a = np.radians(15.0)
        mid = _frame(_look_at([3 * np.cos(a), 3 * np.sin(a), 0.0], [0, 0, 0]), stamp=100)
        got = buf.select_sources(mid, n_src=3)
        assert {k.stamp_ns for k in got[:2]} == {1, 2}
        assert len(got) == 3

    def test_n_src_checked(self) -> None:
        buf = KeyframeBuffer()
        with pytest.raises(ConfigError):
            buf.select_sources(_frame(np.eye(4), 1), n_src=0)


class TestBufferSelection:
    """Pose-distance choice: camera-centre distance near TARGET_BASELINE x depth, small rotation."""

    def test_baseline_score_peaks_at_the_target_and_ends_at_the_band(self) -> None:
        ref = _frame(np.eye(4), 1)
        depth = 2.0
        scores = {b: baseline_score(ref, _frame(_translated(b * depth), 2), depth) for b in (0.01, 0.04, 0.08, 0.16, 0.35)}
        assert scores[0.01] == 0.0 and scores[0.35] == 0.0  # outside the band
        assert scores[0.08] > scores[0.04] > 0 and scores[0.08] > scores[0.16] > 0
        overlap = {b: frustum_overlap(ref, _frame(_translated(b * depth), 2), depth) for b in (0.04, 0.16)}
        assert scores[0.04] / overlap[0.04] == pytest.approx(scores[0.16] / overlap[0.16])  # symmetric in log b
        assert overlap[0.16] < overlap[0.04] < 1.0
        assert baseline_score(ref, _frame(_yawed(40.0) @ _translated(0.16), 2), depth) == 0.0  # turned too far

    def test_buffer_picks_the_keyframes_nearest_the_optimal_baseline(self) -> None:
        """A slow sideways pan 2 m from a wall, keyframes every 4 cm: the MVSNet angle score wants 5 deg
        (17 cm, the oldest keyframes) and the buffer wants 8 % of 2 m (16 cm, 4 keyframes back) first, then
        the nearest ones, newest first on ties."""
        depth = 2.0
        buf = KeyframeBuffer(max_size=8, min_translation_ratio=0.01, initial_scene_depth=depth)
        for i in range(8):
            assert buf.add(_frame(_translated(-0.04 * (8 - i)), i + 1)).admitted
        ref = _frame(_translated(0.0), 100)
        got = buf.scored_sources(ref, n_src=4, selection="buffer")
        back = [round(-k.world_T_cam[0, 3] / 0.04) for k, _ in got]
        assert back[0] == round(TARGET_BASELINE * depth / 0.04)  # 4 keyframes back
        assert set(back) == {3, 4, 5, 6} and all(s > 0 for _, s in got)
        angle = [round(-k.world_T_cam[0, 3] / 0.04) for k in buf.select_sources(ref, n_src=4, selection="score")]
        assert angle[0] >= 4 and 1 not in angle  # the angle score ignores the newest keyframes
        with pytest.raises(ConfigError):
            buf.select_sources(ref, n_src=2, selection="nearest")


def test_pacer_raises_the_thresholds_while_keyframes_outrun_the_network() -> None:
    pacer = KeyframePacer(max_scale=2.0, step=1.25)
    assert pacer.admitted(0.0, float("nan")) == 1.0  # nothing known yet
    scales = [pacer.admitted(0.2 * i, 0.6) for i in range(1, 6)]  # a keyframe every 0.2 s, 0.6 s per inference
    assert scales[0] == pytest.approx(1.25) and scales[-1] == 2.0  # capped
    assert pacer.admitted(2.0, 0.6) == pytest.approx(1.6)  # 1 s later: slower than the network, relaxes
    buf = KeyframeBuffer(min_translation_ratio=0.05, initial_scene_depth=1.0)
    buf.add(_frame(_translated(0.0), 1))
    buf.threshold_scale = 2.0
    assert not buf.add(_frame(_translated(0.08), 2)).admitted  # 8 % < 2 x 5 %
    assert buf.add(_frame(_translated(0.11), 3)).admitted
    with pytest.raises(ConfigError):
        KeyframePacer(max_scale=0.5)


def _stamped(stamp_s: float) -> Frame:
    return Frame(np.zeros((4, 4, 3), np.uint8), np.eye(3), np.eye(4), int(round(stamp_s * 1e9)))


def test_lookahead_holds_each_keyframe_until_later_ones_exist() -> None:
    ahead = KeyframeLookahead(future=2, wait_s=3.0)
    a, b, c, d = (_stamped(t) for t in (0.0, 0.5, 1.0, 1.5))
    ahead.add(a, "a")
    assert ahead.release(a.stamp_ns, 0.0) == []
    ahead.add(b, "b")
    assert ahead.release(b.stamp_ns, 0.0) == [] and len(ahead) == 2
    ahead.add(c, "c")  # a now has two later keyframes: released with its payload, b still waits
    assert ahead.release(c.stamp_ns, 0.0) == [(a, "a")]
    ahead.add(d, "d")
    assert [p for _, p in ahead.release(d.stamp_ns, 0.0)] == ["b"] and len(ahead) == 2
    # The camera stops: frames keep coming but no keyframe; c goes once the stream moved on 3 s past it.
    assert ahead.release(c.stamp_ns + int(2.9e9), 0.0) == []
    assert [p for _, p in ahead.release(c.stamp_ns + int(3.1e9), 0.0)] == ["c"]
    # The stream ends: d goes after 3 s without any frame (wall clock).
    assert ahead.release(d.stamp_ns, 2.0) == [] and [p for _, p in ahead.release(d.stamp_ns, 3.5)] == ["d"]
    ahead.add(a)
    ahead.clear()
    assert len(ahead) == 0


def test_lookahead_of_zero_releases_at_once_and_rejects_bad_settings() -> None:
    ahead = KeyframeLookahead(future=0, wait_s=0.0)
    f = _stamped(1.0)
    ahead.add(f, 7)
    assert ahead.release(f.stamp_ns, 0.0) == [(f, 7)]
    for future, wait in ((-1, 1.0), (1, -0.5), (1, float("nan"))):
        with pytest.raises(ConfigError):
            KeyframeLookahead(future, wait)
