"""Middlebury sparse-ring reader: parser against the shipped files, conventions, bad input."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from zipmvs_ros.errors import InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.middlebury import (
    DEPTH_RANGES, axis_directions, load_set, project, read_bounding_box, read_par_file, ring_axis,
    rotate_frame_180,
)

SETS = {"temple": "templeSparseRing", "dino": "dinoSparseRing"}


def _root(shared_data: Path, kind: str) -> Path:
    return shared_data / "middlebury_sparse_ring" / SETS[kind]


@pytest.fixture(scope="module")
def _cache() -> dict:
    return {}


@pytest.fixture
def loaded(shared_data: Path, _cache: dict) -> dict:
    """Both sets, upright and as stored (read once per module); skipped where ../shared/data is absent."""
    if not _cache:
        for kind in SETS:
            _cache[kind] = (load_set(_root(shared_data, kind)), load_set(_root(shared_data, kind), upright=False))
    return _cache


@pytest.mark.parametrize("kind", sorted(SETS))
class TestSets:
    def test_sixteen_views(self, loaded: dict, kind: str) -> None:
        s, raw = loaded[kind]
        assert len(s.frames) == 16 and len(raw.frames) == 16
        assert s.kind == kind
        assert [f.name for f in s.frames] == [f"{kind}SR{i:04d}" for i in range(1, 17)]
        for f in s.frames:
            assert f.hw == (480, 640)

    def test_first_line_values(self, shared_data: Path, kind: str) -> None:
        par = _root(shared_data, kind) / f"{kind}SR_par.txt"
        cams = read_par_file(par)
        first = par.read_text().splitlines()[1].split()
        vals = np.array([float(v) for v in first[1:]])
        assert cams[0].image_name == first[0]
        np.testing.assert_array_equal(cams[0].K, vals[:9].reshape(3, 3))
        np.testing.assert_array_equal(cams[0].cam_T_world[:3, :3], vals[9:18].reshape(3, 3))
        np.testing.assert_array_equal(cams[0].cam_T_world[:3, 3], vals[18:])

    def test_world_T_cam_is_inverse_of_par(self, shared_data: Path, loaded: dict, kind: str) -> None:
        cams = read_par_file(_root(shared_data, kind) / f"{kind}SR_par.txt")
        _, raw = loaded[kind]
        for cam, f in zip(cams, raw.frames):
            np.testing.assert_allclose(f.world_T_cam @ cam.cam_T_world, np.eye(4), atol=1e-5)  # R orthonormal to ~1e-6
            # P = K [R | t] maps the camera centre to the null vector
            P = cam.K @ cam.cam_T_world[:3]
            np.testing.assert_allclose(P @ np.append(f.world_T_cam[:3, 3], 1.0), 0.0, atol=1e-2)  # pixels*metres

    def test_bbox_centre_projects_inside_every_view(self, loaded: dict, kind: str) -> None:
        for s in loaded[kind]:
            for f in s.frames:
                uv, z = project(f, s.bbox_center[None])
                h, w = f.hw
                assert z[0] > 0
                assert -0.5 <= uv[0, 0] <= w - 0.5 and -0.5 <= uv[0, 1] <= h - 0.5, f.name
                # the object is bright against the black background around the projected centre
                u, v = int(round(uv[0, 0])), int(round(uv[0, 1]))
                patch = f.image[max(v - 20, 0):v + 21, max(u - 20, 0):u + 21]
                assert patch.max() > 60, f"{f.name}: dark around the projected bbox centre"

    def test_depth_range_encloses_bbox(self, loaded: dict, kind: str) -> None:
        s, _ = loaded[kind]
        d_min, d_max = DEPTH_RANGES[kind]
        assert (s.depth_min, s.depth_max) == (d_min, d_max)
        for f in s.frames:
            _, z = project(f, s.bbox_corners())
            assert d_min < z.min() and z.max() < d_max, f"{f.name}: bbox depths {z.min():.3f}-{z.max():.3f}"

    def test_upright_views_share_orientation(self, loaded: dict, kind: str) -> None:
        s, raw = loaded[kind]
        d = axis_directions(s.frames, ring_axis(s.frames))
        assert np.all(d @ d[0] > 0.9)  # the ring axis points the same way in every upright image
        for f, r, flip in zip(s.frames, raw.frames, s.flipped):
            if flip:
                np.testing.assert_array_equal(f.image, r.image[::-1, ::-1])
            else:
                np.testing.assert_array_equal(f.image, r.image)
                np.testing.assert_array_equal(f.world_T_cam, r.world_T_cam)


def test_temple_upper_views_are_flipped(loaded: dict) -> None:
    s, raw = loaded["temple"]
    # templeSR_ang.txt: views 12-16 were taken from latitude +82 (rotated 180 degrees), 1-11 from -82
    assert s.flipped == [False] * 11 + [True] * 5
    assert not any(raw.flipped)
    assert not any(loaded["dino"][0].flipped)  # all dino views share one latitude


def test_temple_0001_and_0011_same_viewpoint(loaded: dict) -> None:
    _, raw = loaded["temple"]
    a, b = raw.frames[raw.index("templeSR0001")], raw.frames[raw.index("templeSR0011.png")]
    np.testing.assert_allclose(a.K, b.K)
    np.testing.assert_allclose(a.world_T_cam, b.world_T_cam, atol=1e-9)
    # a different ring position is clearly elsewhere
    c = raw.frames[raw.index("templeSR0006")]
    assert np.linalg.norm(a.world_T_cam[:3, 3] - c.world_T_cam[:3, 3]) > 0.3
    # and the two captures look alike
    diff = np.abs(a.image.astype(np.int16) - b.image.astype(np.int16)).mean()
    assert diff < np.abs(a.image.astype(np.int16) - c.image.astype(np.int16)).mean() / 2


def _frame(h: int = 6, w: int = 8) -> Frame:
    rng = np.random.default_rng(3)
    K = np.array([[10.0, 0.0, 3.2], [0.0, 11.0, 2.1], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3] = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T[:3, 3] = [0.1, -0.2, 0.3]
    depth = rng.uniform(1.0, 2.0, (h, w)).astype(np.float32)
    return Frame(rng.integers(0, 255, (h, w, 3), dtype=np.uint8), K, T, name="x", depth_gt=depth)


class TestRotate180:
    def test_points_land_on_rotated_pixels(self) -> None:
        f = _frame()
        g = rotate_frame_180(f)
        h, w = f.hw
        pts = np.array([[0.05, 0.02, 1.5], [-0.3, 0.4, 2.0], [0.2, -0.1, 0.9]])
        world = pts @ f.world_T_cam[:3, :3].T + f.world_T_cam[:3, 3]
        uv_f, z_f = project(f, world)
        uv_g, z_g = project(g, world)
        np.testing.assert_allclose(uv_g, np.stack([w - 1 - uv_f[:, 0], h - 1 - uv_f[:, 1]], 1), atol=1e-9)
        np.testing.assert_allclose(z_g, z_f, atol=1e-12)
        np.testing.assert_array_equal(g.image[0, 0], f.image[h - 1, w - 1])
        np.testing.assert_array_equal(g.depth_gt, f.depth_gt[::-1, ::-1])

    def test_twice_is_identity(self) -> None:
        f = _frame()
        g = rotate_frame_180(rotate_frame_180(f))
        np.testing.assert_array_equal(g.image, f.image)
        np.testing.assert_allclose(g.K, f.K)
        np.testing.assert_allclose(g.world_T_cam, f.world_T_cam, atol=1e-12)


class TestBadInput:
    def test_count_mismatch(self, tmp_path: Path) -> None:
        p = tmp_path / "templeSR_par.txt"
        p.write_text("2\nv.png " + " ".join(["1"] * 21) + "\n")
        with pytest.raises(InputError, match="header says 2 views"):
            read_par_file(p)

    def test_short_line(self, tmp_path: Path) -> None:
        p = tmp_path / "templeSR_par.txt"
        p.write_text("1\nv.png 1 2 3\n")
        with pytest.raises(InputError, match=":2: expected 'name' and 21 numbers"):
            read_par_file(p)

    def test_not_a_rotation(self, tmp_path: Path) -> None:
        p = tmp_path / "templeSR_par.txt"
        K = "100 0 10 0 100 10 0 0 1"
        p.write_text(f"1\nv.png {K} 2 0 0 0 1 0 0 0 1 0 0 1\n")
        with pytest.raises(InputError, match="orthonormal"):
            read_par_file(p)

    def test_missing_bbox(self, tmp_path: Path) -> None:
        p = tmp_path / "README.txt"
        p.write_text("no box here\n")
        with pytest.raises(InputError, match="no bounding box"):
            read_bounding_box(p)

    def test_not_a_folder(self, tmp_path: Path) -> None:
        with pytest.raises(InputError, match="not a folder"):
            load_set(tmp_path / "missing")

    def test_unknown_view_name(self, loaded: dict) -> None:
        with pytest.raises(InputError, match="no view"):
            loaded["dino"][0].index("dinoSR0099")

    def test_bbox_round_trip(self, tmp_path: Path) -> None:
        p = tmp_path / "README.txt"
        p.write_text("box\n(-1 -2.5 3e-1)\n(1 2 4)\n")
        lo, hi = read_bounding_box(p)
        np.testing.assert_array_equal(lo, [-1.0, -2.5, 0.3])
        np.testing.assert_array_equal(hi, [1.0, 2.0, 4.0])


def test_upright_keeps_projections(loaded: dict) -> None:
    """Turning a view upright moves every projected point to the 180-degree rotated pixel."""
    s, raw = loaded["temple"]
    pts = s.bbox_corners()
    for f, r, flip in zip(s.frames, raw.frames, s.flipped):
        uv_f, z_f = project(f, pts)
        uv_r, z_r = project(r, pts)
        expect = np.stack([639 - uv_r[:, 0], 479 - uv_r[:, 1]], 1) if flip else uv_r
        np.testing.assert_allclose(uv_f, expect, atol=1e-6)
        np.testing.assert_allclose(z_f, z_r, atol=1e-9)


class TestDemoTool:
    """tools/middlebury_demo: source choice, the bounding-box proxy, and one tiny run."""

    def test_sources_skip_duplicate_viewpoint(self, loaded: dict) -> None:
        from zipmvs_ros.tools.middlebury_demo import choose_sources

        s, _ = loaded["temple"]
        i = s.index("templeSR0001")
        src = choose_sources(s, i, 4)
        assert len(set(src)) == 4 and i not in src
        assert s.index("templeSR0011") not in src  # same viewpoint: no baseline
        c0 = s.frames[i].world_T_cam[:3, 3]
        for j in src:
            assert np.linalg.norm(s.frames[j].world_T_cam[:3, 3] - c0) > 0.05
        with pytest.raises(InputError, match="asked for 16 sources"):
            choose_sources(s, i, 16)

    def test_inside_box_analytic(self) -> None:
        from zipmvs_ros.tools.middlebury_demo import inside_box

        K = np.array([[10.0, 0.0, 1.5], [0.0, 10.0, 1.5], [0.0, 0.0, 1.0]])
        T = np.eye(4)
        T[:3, 3] = [0.0, 0.0, -1.0]  # camera 1 m behind the world origin, looking along +z
        depth = np.full((4, 4), 1.0)
        depth[0, 0] = 3.0  # world z = 2: outside
        depth[1, 1] = np.nan
        ok = inside_box(depth, K, T, np.array([-0.2, -0.2, -0.1]), np.array([0.2, 0.2, 0.1]))
        expect = np.ones((4, 4), bool)
        expect[0, 0] = expect[1, 1] = False
        np.testing.assert_array_equal(ok, expect)

    def test_tiny_run(self, shared_data: Path, tmp_path: Path) -> None:
        import json

        import torch

        from zipmvs_ros.tools.middlebury_demo import main

        data = shared_data / "middlebury_sparse_ring"
        threads = torch.get_num_threads()
        try:
            rc = main(["--data", str(data), "--out", str(tmp_path), "--sets", "dino", "--refs", "dinoSR0004",
                       "--size", "64x80", "--views", "3", "--threads", "1"])
        finally:
            torch.set_num_threads(threads)
        assert rc == 0
        summary = json.loads((tmp_path / "middlebury_summary.json").read_text())
        (rec,) = summary["views"]
        assert rec["reference"] == "dinoSR0004" and len(rec["sources"]) == 2 and rec["hw"] == [64, 80]
        assert Path(rec["picture"]).is_file()
        assert 0.0 <= rec["in_bbox"] <= 1.0
        assert rec["bbox_depth"][0] < rec["bbox_depth"][1]
        assert rec["bright_depth_p5"] <= rec["bright_depth_p50"] <= rec["bright_depth_p95"]

    def test_missing_set_folder(self, tmp_path: Path) -> None:
        from zipmvs_ros.tools.middlebury_demo import main

        assert main(["--data", str(tmp_path), "--out", str(tmp_path / "o"), "--size", "64x80"]) == 1
