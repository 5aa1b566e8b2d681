"""Torch datasets for training and evaluating the MVS network.

Both datasets return dicts with the same keys (V views, reference first):

* ``images``      (V, 3, H, W) float32 in [0, 1]
* ``intrinsics``  (V, 3, 3) float32, valid at (H, W)
* ``world_T_cam`` (V, 4, 4) float32, camera optical frame -> world
* ``depth_min``, ``depth_max``  float32 scalar tensors (the reference view's range)
* ``depth_gt``    (H, W) float32 reference GT depth, 0 where invalid
* ``mask``        (H, W) bool, True where ``depth_gt`` is valid
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from zipmvs_ros.core.camera import scale_intrinsics
from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.mvsnet_format import MVSNetScene, load_view, open_scene, resize_nearest
from zipmvs_ros.data.synthetic import FAMILIES, make_sample

LOG = logging.getLogger(__name__)

ROBUST_POOL: int = 10  #: training draws sources among this many best views (PatchmatchNet's robust selection)


def frames_to_item(frames: Sequence[Frame], depth_min: float, depth_max: float,
                   hw: tuple[int, int] | None = None) -> dict[str, torch.Tensor]:
    """Stack frames (reference first) into the dataset dict, resizing to ``hw`` if given.

    Images are resized with area averaging when shrinking (linear when enlarging); K is scaled
    with :func:`core.camera.scale_intrinsics`; the reference GT depth is resized with nearest
    neighbour (no mixing across depth edges).
    """
    import cv2

    if len(frames) < 2:
        raise InputError(f"need a reference and at least one source view, got {len(frames)} frames")
    out_hw = frames[0].hw if hw is None else (int(hw[0]), int(hw[1]))
    images, Ks, poses = [], [], []
    for f in frames:
        img, K = f.image, f.K
        if f.hw != out_hw:
            shrink = out_hw[0] * out_hw[1] < f.hw[0] * f.hw[1]
            img = cv2.resize(img, (out_hw[1], out_hw[0]), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            K = scale_intrinsics(K, f.hw, out_hw)
        images.append(img)
        Ks.append(K)
        poses.append(f.world_T_cam)
    ref = frames[0]
    if ref.depth_gt is None:
        depth = np.zeros(out_hw, np.float32)
    else:
        depth = np.asarray(ref.depth_gt, dtype=np.float32)
        if depth.shape != out_hw:
            depth = resize_nearest(depth, out_hw)
        depth = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
    imgs = np.stack(images).astype(np.float32) / 255.0
    return {
        "images": torch.from_numpy(np.ascontiguousarray(imgs.transpose(0, 3, 1, 2))),
        "intrinsics": torch.from_numpy(np.stack(Ks).astype(np.float32)),
        "world_T_cam": torch.from_numpy(np.stack(poses).astype(np.float32)),
        "depth_min": torch.tensor(float(depth_min), dtype=torch.float32),
        "depth_max": torch.tensor(float(depth_max), dtype=torch.float32),
        "depth_gt": torch.from_numpy(depth),
        "mask": torch.from_numpy(depth > 0),
    }


class SyntheticMVSDataset(Dataset):
    """Procedural samples, one per seed (rendered on access, at ``hw`` directly).

    Args:
        seeds: the seeds (see synthetic.training_seeds / HELDOUT_SEEDS for the split).
        family: "space", "ground", "object" or "mixed".
        hw: (H, W).
        n_views: views per sample (reference + n_views - 1 sources).
    """

    def __init__(self, seeds: Sequence[int], family: str = "mixed", hw: tuple[int, int] = (256, 320),
                 n_views: int = 5) -> None:
        self.seeds = [int(s) for s in seeds]
        if not self.seeds:
            raise ConfigError("SyntheticMVSDataset needs at least one seed")
        self.family = family
        self.hw = (int(hw[0]), int(hw[1]))
        self.n_views = int(n_views)
        if family not in FAMILIES + ("mixed",):
            raise ConfigError(f"unknown family {family!r}; use one of {FAMILIES + ('mixed',)}")
        if min(self.hw) < 8 or self.n_views < 2:
            raise ConfigError(f"need hw >= (8, 8) and n_views >= 2, got hw={hw}, n_views={n_views}")

    def __len__(self) -> int:
        return len(self.seeds)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        s = make_sample(self.seeds[index], self.family, self.hw, self.n_views)
        return frames_to_item(s.frames, s.depth_min, s.depth_max)


def find_scenes(root: str | Path) -> list[Path]:
    """``root`` itself when it holds pair.txt, else its sub-folders that do (sorted)."""
    root = Path(root)
    if (root / "pair.txt").exists():
        return [root]
    if not root.is_dir():
        raise InputError(f"{root} is not a folder")
    scenes = sorted(p for p in root.iterdir() if (p / "pair.txt").exists())
    if not scenes:
        raise InputError(f"{root}: no MVSNet scene (a folder with pair.txt, images/, cams/) here or one level down")
    return scenes


class MVSNetDataset(Dataset):
    """MVSNet-layout folders; one item per reference view with enough sources.

    Args:
        root: one scene folder, or a folder of scene folders (see :func:`find_scenes`).
        n_views: reference + n_views - 1 sources.
        hw: output (H, W); images, K and depth are resized to it.
        train: True draws the sources at random among the ROBUST_POOL best of pair.txt (a new draw
            each access, from torch's RNG so DataLoader workers differ); False takes the best
            n_views - 1 in pair.txt order.
    """

    def __init__(self, root: str | Path, n_views: int = 5, hw: tuple[int, int] = (512, 640),
                 train: bool = False) -> None:
        if n_views < 2:
            raise ConfigError(f"n_views must be >= 2, got {n_views}")
        self.n_views = int(n_views)
        self.hw = (int(hw[0]), int(hw[1]))
        self.train = bool(train)
        self.scenes: list[MVSNetScene] = [open_scene(p) for p in find_scenes(root)]
        self.items: list[tuple[int, int]] = []
        for si, sc in enumerate(self.scenes):
            for vid in sc.view_ids:
                if len(sc.pairs[vid]) >= self.n_views - 1:
                    self.items.append((si, vid))
                else:
                    LOG.debug("skipping %s view %d: %d sources < %d", sc.root, vid, len(sc.pairs[vid]), n_views - 1)
        if not self.items:
            raise InputError(f"{root}: no reference view has {self.n_views - 1} sources in pair.txt")

    def __len__(self) -> int:
        return len(self.items)

    def source_ids(self, index: int) -> list[int]:
        """The source view ids item ``index`` uses (random in train mode)."""
        si, vid = self.items[index]
        cands = [s for s, _ in self.scenes[si].pairs[vid]]
        k = self.n_views - 1
        if not self.train:
            return cands[:k]
        pool = cands[:ROBUST_POOL]
        pick = torch.randperm(len(pool))[:k].tolist()
        return [pool[j] for j in pick]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        si, vid = self.items[index]
        scene = self.scenes[si]
        ref, (d_min, d_max) = load_view(scene, vid, load_depth=True)
        frames = [ref] + [load_view(scene, s, load_depth=False)[0] for s in self.source_ids(index)]
        return frames_to_item(frames, d_min, d_max, self.hw)
