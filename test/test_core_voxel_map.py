"""Tests of zipmvs_ros.core.voxel_map: running means, key packing, eviction bound."""
from __future__ import annotations

import numpy as np
import pytest

from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.voxel_map import VoxelMap, pack_voxel_keys, unpack_voxel_keys


def _rgb(n: int, value: int) -> np.ndarray:
    return np.full((n, 3), value, np.uint8)


class TestKeys:
    def test_round_trip_and_order(self) -> None:
        cells = np.array([[-3, 5, 7], [0, 0, 0], [-(2 ** 20), 2 ** 20 - 1, -1], [0, 0, 1]])
        keys = pack_voxel_keys(cells)
        np.testing.assert_array_equal(unpack_voxel_keys(keys), cells)
        assert np.argsort(keys).tolist() == np.lexsort(cells.T[::-1]).tolist()

    def test_out_of_range(self) -> None:
        with pytest.raises(InputError):
            pack_voxel_keys(np.array([[2 ** 20, 0, 0]]))


class TestVoxelMap:
    def test_weighted_running_mean(self) -> None:
        vm = VoxelMap(voxel_size=1.0, max_voxels=10)
        vm.insert(np.array([[0.2, 0.2, 0.2], [0.4, 0.6, 0.8]]), np.array([[0, 0, 0], [100, 50, 10]], np.uint8),
                  weight=np.array([1.0, 3.0]))
        vm.insert(np.array([[0.9, 0.9, 0.9], [5.5, 0.5, 0.5]]), _rgb(2, 200), weight=4.0)
        xyz, rgb = vm.cloud()
        assert len(vm) == 2 and xyz.dtype == np.float32 and rgb.dtype == np.uint8
        # Voxel (0,0,0): weights 1, 3, 4 -> mean (0.2 + 1.2 + 3.6) / 8 in x, etc.
        np.testing.assert_allclose(xyz[0], [(0.2 + 1.2 + 3.6) / 8, (0.2 + 1.8 + 3.6) / 8, (0.2 + 2.4 + 3.6) / 8],
                                   rtol=1e-6)
        np.testing.assert_array_equal(rgb[0], np.rint([(300 + 800) / 8, (150 + 800) / 8, (30 + 800) / 8]))
        np.testing.assert_allclose(xyz[1], [5.5, 0.5, 0.5])
        np.testing.assert_allclose(vm.weights(), [8.0, 4.0])
        np.testing.assert_array_equal(vm.voxel_coords(), [[0, 0, 0], [5, 0, 0]])

    def test_negative_coordinates_use_floor(self) -> None:
        vm = VoxelMap(voxel_size=0.5, max_voxels=10)
        vm.insert(np.array([[-0.1, 0.0, 0.0], [0.1, 0.0, 0.0]]), _rgb(2, 1))
        np.testing.assert_array_equal(vm.voxel_coords(), [[-1, 0, 0], [0, 0, 0]])

    def test_bounded_evicts_least_recent(self) -> None:
        vm = VoxelMap(voxel_size=1.0, max_voxels=3)
        for i in range(5):
            evicted = vm.insert(np.array([[i + 0.5, 0.5, 0.5]]), _rgb(1, i))
            assert len(vm) <= 3
            assert evicted == (1 if i >= 3 else 0)
        np.testing.assert_array_equal(vm.voxel_coords()[:, 0], [2, 3, 4])
        # Refreshing voxel 2 protects it; the next new voxel evicts voxel 3 instead.
        vm.insert(np.array([[2.5, 0.5, 0.5]]), _rgb(1, 9))
        vm.insert(np.array([[7.5, 0.5, 0.5]]), _rgb(1, 9))
        np.testing.assert_array_equal(vm.voxel_coords()[:, 0], [2, 4, 7])

    def test_bounded_within_one_insert(self) -> None:
        vm = VoxelMap(voxel_size=1.0, max_voxels=4)
        xyz = np.stack([np.arange(10) + 0.5, np.full(10, 0.5), np.full(10, 0.5)], axis=1)
        weights = np.array([1, 1, 5, 1, 6, 1, 7, 8, 1, 1], dtype=np.float64)
        assert vm.insert(xyz, _rgb(10, 3), weight=weights) == 6
        # Same recency: the heaviest four survive.
        np.testing.assert_array_equal(vm.voxel_coords()[:, 0], [2, 4, 6, 7])

    def test_max_weight_and_min_weight(self) -> None:
        vm = VoxelMap(voxel_size=1.0, max_voxels=10, max_weight=2.0)
        p = np.array([[0.5, 0.5, 0.5]])
        vm.insert(p, _rgb(1, 0), weight=2.0)
        vm.insert(p, _rgb(1, 100), weight=2.0)
        vm.insert(p, _rgb(1, 100), weight=2.0)
        # Weight capped at 2: 0 -> 50 -> 75 instead of 0 -> 50 -> 66.7.
        np.testing.assert_array_equal(vm.cloud()[1], [[75, 75, 75]])
        vm.insert(np.array([[3.5, 0.5, 0.5]]), _rgb(1, 0), weight=0.5)
        assert vm.cloud(min_weight=1.0)[0].shape == (1, 3)
        assert vm.cloud()[0].shape == (2, 3)

    def test_empty_and_clear(self) -> None:
        vm = VoxelMap(voxel_size=0.1, max_voxels=5)
        assert vm.insert(np.zeros((0, 3)), np.zeros((0, 3), np.uint8)) == 0
        assert vm.cloud()[0].shape == (0, 3)
        vm.insert(np.ones((2, 3)), _rgb(2, 1))
        vm.clear()
        assert len(vm) == 0

    def test_errors(self) -> None:
        with pytest.raises(ConfigError):
            VoxelMap(voxel_size=0.0, max_voxels=5)
        with pytest.raises(ConfigError):
            VoxelMap(voxel_size=0.1, max_voxels=0)
        with pytest.raises(ConfigError):
            VoxelMap(voxel_size=0.1, max_voxels=5, max_weight=-1.0)
        vm = VoxelMap(voxel_size=0.1, max_voxels=5)
        with pytest.raises(InputError):
            vm.insert(np.full((1, 3), np.nan), _rgb(1, 0))
        with pytest.raises(InputError):
            vm.insert(np.zeros((2, 3)), _rgb(1, 0))
        with pytest.raises(InputError):
            vm.insert(np.zeros((2, 3)), _rgb(2, 0), weight=np.array([1.0, 0.0]))
        with pytest.raises(InputError):
            vm.insert(np.zeros((2, 3)), _rgb(2, 0), weight=np.ones(3))
