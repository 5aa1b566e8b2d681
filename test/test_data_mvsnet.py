"""Tests of the MVSNet / DTU folder format: PFM, cam files, pair.txt, scene round trips."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from zipmvs_ros.errors import InputError
from zipmvs_ros.data.mvsnet_format import (
    DEPTH_FORMS, compute_pairs, load_mvsnet_scene, open_scene, parse_depth_line, read_cam_file, read_depth,
    read_pair_file, read_pfm, write_cam_file, write_mvsnet_scene, write_pfm, write_sample,
)
from zipmvs_ros.data.synthetic import make_sample

DTU_CAM = """extrinsic
0.970263 0.00747983 0.241939 -191.02
-0.0147429 0.999493 0.0282234 3.28832
-0.241605 -0.0309378 0.969881 22.5401
0.0 0.0 0.0 1.0

intrinsic
2892.33 0 823.205
0 2883.18 619.071
0 0 1

425.0 2.5
"""


@pytest.fixture(scope="module")
def sample():
    return make_sample(1, "object", (24, 32), 4)


def _write(tmp_path: Path, text: str, name: str = "00000000_cam.txt") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


class TestPfm:
    @pytest.mark.parametrize("shape", [(5, 7), (4, 6, 3)])
    def test_round_trip(self, tmp_path: Path, shape: tuple[int, ...]) -> None:
        a = np.random.default_rng(0).normal(size=shape).astype(np.float32) * 100
        a.flat[0] = np.nan
        write_pfm(tmp_path / "a.pfm", a)
        b = read_pfm(tmp_path / "a.pfm")
        assert b.shape == shape and b.dtype == np.float32
        np.testing.assert_array_equal(a, b)

    def test_bottom_to_top_storage_and_big_endian(self, tmp_path: Path) -> None:
        # Hand-made big-endian (positive scale) 2x1 file: first stored row is the image's bottom row.
        p = tmp_path / "be.pfm"
        p.write_bytes(b"Pf\n1 2\n1.0\n" + np.array([1.0, 2.0], dtype=">f4").tobytes())
        np.testing.assert_array_equal(read_pfm(p), np.array([[2.0], [1.0]], np.float32))

    def test_errors(self, tmp_path: Path) -> None:
        p = tmp_path / "x.pfm"
        p.write_bytes(b"P6\n1 1\n-1\n" + b"\0" * 4)
        with pytest.raises(InputError, match="not a PFM"):
            read_pfm(p)
        p.write_bytes(b"Pf\n3 3\n-1\n" + b"\0" * 8)
        with pytest.raises(InputError, match="holds 2 floats"):
            read_pfm(p)


class TestCamFile:
    def test_dtu_cam_file(self, tmp_path: Path) -> None:
        cam = read_cam_file(_write(tmp_path, DTU_CAM))
        assert cam.K[0, 0] == pytest.approx(2892.33) and cam.K[1, 2] == pytest.approx(619.071)
        assert cam.cam_T_world[0, 3] == pytest.approx(-191.02)
        assert cam.depth_min == 425.0
        assert cam.depth_max == pytest.approx(425.0 + 191 * 2.5)  # 192 planes

    @pytest.mark.parametrize("values,expected", [
        ([425.0, 2.5], (425.0, 902.5)),                 # d_min d_interval (192 planes)
        ([425.0, 2.5, 192, 935.0], (425.0, 935.0)),     # d_max as written
        ([425.0, 2.5, 100], (425.0, 425.0 + 99 * 2.5)),  # n planes
        ([0.5, 3.0], (0.5, 3.0)),                        # d_min d_max
    ])
    def test_depth_line_forms(self, values: list[float], expected: tuple[float, float]) -> None:
        assert parse_depth_line(values) == pytest.approx(expected)

    @pytest.mark.parametrize("text,match", [
        (DTU_CAM.replace("intrinsic", "intrinsics"), "no 'intrinsic' line"),
        (DTU_CAM.replace("-0.0147429", "abc"), r"_cam.txt:3: expected numbers"),
        (DTU_CAM.replace("0.0 0.0 0.0 1.0", "0.0 0.0 1.0"), r":5: expected 4 numbers"),
        (DTU_CAM.replace("425.0 2.5", ""), "missing depth line"),
        (DTU_CAM.replace("425.0 2.5", "-1 2.5"), "invalid depth range"),
        (DTU_CAM.replace("425.0 2.5", "1 2 3 4 5"), "2, 3 or 4 depth values"),
        (DTU_CAM.replace("0.970263", "1.970263"), "not orthonormal"),
        (DTU_CAM.replace("2892.33", "-2892.33"), "non-positive focal"),
    ])
    def test_malformed_cam_file(self, tmp_path: Path, text: str, match: str) -> None:
        with pytest.raises(InputError, match=match):
            read_cam_file(_write(tmp_path, text))

    def test_missing_file(self, tmp_path: Path) -> None:
        with pytest.raises(InputError, match="cannot read camera file"):
            read_cam_file(tmp_path / "nope_cam.txt")

    @pytest.mark.parametrize("form", DEPTH_FORMS)
    def test_write_read_each_form(self, tmp_path: Path, sample, form: str) -> None:
        f = sample.frames[0]
        p = tmp_path / "c_cam.txt"
        write_cam_file(p, f.K, f.world_T_cam, sample.depth_min, sample.depth_max, form=form)
        cam = read_cam_file(p)
        np.testing.assert_allclose(cam.K, f.K, rtol=1e-9)
        np.testing.assert_allclose(np.linalg.inv(cam.cam_T_world), f.world_T_cam, atol=1e-9)
        assert (cam.depth_min, cam.depth_max) == pytest.approx((sample.depth_min, sample.depth_max), rel=1e-7)
        assert len(p.read_text().strip().splitlines()[-1].split()) == {"min_max": 2, "min_interval": 2,
                                                                     "min_interval_n_max": 4}[form]

    def test_ambiguous_interval_is_refused(self, tmp_path: Path, sample) -> None:
        f = sample.frames[0]
        with pytest.raises(InputError, match="min_max"):
            write_cam_file(tmp_path / "c.txt", f.K, f.world_T_cam, 0.1, 1000.0, form="min_interval")
        with pytest.raises(InputError, match="unknown depth-line form"):
            write_cam_file(tmp_path / "c.txt", f.K, f.world_T_cam, 0.1, 1.0, form="planes")


class TestPairFile:
    def test_parse(self, tmp_path: Path) -> None:
        p = tmp_path / "pair.txt"
        p.write_text("2\n0\n2 1 10.5 7 3.25\n1\n1 0 9.0\n")
        ids, pairs = read_pair_file(p)
        assert ids == [0, 1]
        assert pairs == {0: [(1, 10.5), (7, 3.25)], 1: [(0, 9.0)]}

    @pytest.mark.parametrize("text,match", [
        ("3\n0\n1 1 2.0\n", "header says 3 views"),
        ("1\n0\n2 1 2.0\n", r"pair.txt:3: expected 'n id score"),
        ("1\n0\n1 1 2.0 5\n", "3 values for 1"),
        ("x\n", "number of views"),
        ("1\nzero\n1 1 2.0\n", r"pair.txt:2: expected a view id"),
    ])
    def test_malformed(self, tmp_path: Path, text: str, match: str) -> None:
        p = tmp_path / "pair.txt"
        p.write_text(text)
        with pytest.raises(InputError, match=match):
            read_pair_file(p)


class TestSceneFolder:
    @pytest.mark.parametrize("form,depth_ext", [("min_max", ".pfm"), ("min_interval", ".npy"),
                                                ("min_interval_n_max", ".pfm")])
    def test_sample_round_trip(self, tmp_path: Path, sample, form: str, depth_ext: str) -> None:
        root = write_sample(tmp_path / "scan", sample, depth_form=form, depth_ext=depth_ext)
        frames, ranges, pairs = load_mvsnet_scene(root)
        assert len(frames) == len(sample.frames)
        assert ranges[0] == pytest.approx((sample.depth_min, sample.depth_max), rel=1e-7)
        assert [s for s, _ in pairs[0]] == [1, 2, 3]  # the sample's best-first order
        for a, b in zip(frames, sample.frames):
            np.testing.assert_array_equal(a.image, b.image)  # png: lossless
            np.testing.assert_allclose(a.K, b.K, rtol=1e-9)
            np.testing.assert_allclose(a.world_T_cam, b.world_T_cam, atol=1e-9)
            np.testing.assert_array_equal(np.isnan(a.depth_gt), np.isnan(b.depth_gt))
            np.testing.assert_allclose(a.depth_gt, b.depth_gt, rtol=1e-7)
        assert frames[2].name == "00000002"

    def test_jpg_images_and_no_depth(self, tmp_path: Path, sample) -> None:
        root = write_mvsnet_scene(tmp_path / "s", sample.frames, (sample.depth_min, sample.depth_max),
                                  image_ext=".jpg", depth_ext=None)
        assert not (root / "depth_gt").exists()
        frames, ranges, _ = load_mvsnet_scene(root)
        assert all(f.depth_gt is None for f in frames)
        assert len(set(ranges)) == 1
        got = frames[0].image.astype(float)
        want = sample.frames[0].image.astype(float)
        # Lossy but RGB order kept: channel means match, swapped channels would not.
        np.testing.assert_allclose(got.mean(axis=(0, 1)), want.mean(axis=(0, 1)), atol=3.0)
        assert np.abs(got - want).mean() < 0.5 * np.abs(got[..., ::-1] - want).mean()

    def test_depth_of_other_size_is_resized_and_invalid_becomes_nan(self, tmp_path: Path, sample) -> None:
        root = write_sample(tmp_path / "s", sample, depth_ext=None)
        (root / "depth").mkdir()
        small = np.full((12, 16), 2.0, np.float32)
        small[0, 0] = 0.0
        small[1, 1] = -3.0
        write_pfm(root / "depth" / "00000000.pfm", small)
        frames, _, _ = load_mvsnet_scene(root)
        d = frames[0].depth_gt
        assert d.shape == (24, 32)
        assert np.isnan(d[:2, :2]).all() and np.isnan(d[2:4, 2:4]).all()
        assert np.nansum(d == 2.0) == 24 * 32 - 8
        assert np.isnan(read_depth(root / "depth" / "00000000.pfm")[0, 0])

    def test_missing_pieces(self, tmp_path: Path, sample) -> None:
        with pytest.raises(InputError, match="no pair.txt"):
            open_scene(tmp_path)
        root = write_sample(tmp_path / "s", sample)
        (root / "images" / "00000001.png").unlink()
        with pytest.raises(InputError, match="no image for view 1"):
            load_mvsnet_scene(root)

    def test_compute_pairs_prefers_near_views(self) -> None:
        s = make_sample(4, "object", (32, 40), 5)  # frames: ref, ref+-1, ref+-2 on an arc
        pairs = compute_pairs(s.frames)
        assert set(pairs) == {0, 1, 2, 3, 4}
        assert pairs[0][0][0] in (1, 2) and pairs[0][-1][0] in (3, 4)
        scores = [sc for _, sc in pairs[0]]
        assert scores == sorted(scores, reverse=True) and scores[0] > 0
