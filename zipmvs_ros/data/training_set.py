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
from typing import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler

from zipmvs_ros.core.camera import scale_intrinsics
from zipmvs_ros.errors import ConfigError, InputError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.mvsnet_format import MVSNetScene, load_view, open_scene, resize_nearest
from zipmvs_ros.data.sevenscenes import load_view_set, open_sequence
from zipmvs_ros.data.synthetic import FAMILIES, make_sample
from zipmvs_ros.data.view_set import ViewSet
from zipmvs_ros.data.augment import PhotometricAugment
from zipmvs_ros.data.crops import random_crop, resize_sample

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


def inference_size(hw: tuple[int, int]) -> tuple[int, int]:
    """The size :class:`core.pipeline.DepthEstimator` runs an image of ``hw`` at without a memory
    cap: ``hw`` rounded down to a multiple of :data:`core.memory.SIZE_STEP`."""
    from zipmvs_ros.core.memory import candidate_sizes

    return candidate_sizes(hw)[0]


class ViewSetDataset(Dataset):
    """Full-size samples of fixed view sets (e.g. Middlebury stereo pairs), kept in memory.

    Args:
        view_sets: the view sets, reference first in each.
        at_inference_size: resize each sample to :func:`inference_size` of its reference (for
            validation: the network then sees what the pipeline gives it; at a size that is not a
            multiple of 8 the pyramid's resampling costs up to several points on some scenes).
    """

    def __init__(self, view_sets: Sequence[ViewSet], at_inference_size: bool = False) -> None:
        if not view_sets:
            raise ConfigError("ViewSetDataset needs at least one view set")
        self.keys = [vs.key for vs in view_sets]
        self.items = [
            frames_to_item(vs.frames, vs.depth_min, vs.depth_max, inference_size(vs.frames[0].hw) if at_inference_size else None)
            for vs in view_sets
        ]

    def __len__(self) -> int:
        return len(self.items)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return dict(self.items[index])


class SevenScenesDataset(Dataset):
    """Reference positions of a 7-Scenes sequence with sources chosen by baseline and overlap.

    Args:
        root: the sequence folder.
        positions: reference positions (see :func:`sevenscenes.split_positions`).
        n_views: reference + n_views - 1 sources.
        train: True draws the sources among the ``2 * (n_views - 1)`` best (torch's RNG, so
            DataLoader workers differ); False takes the best.
    """

    def __init__(self, root: str | Path, positions: Sequence[int], n_views: int = 5, train: bool = False) -> None:
        self.seq = open_sequence(root)
        self.positions = [int(p) for p in positions]
        if not self.positions or min(self.positions) < 0 or max(self.positions) >= len(self.seq.numbers):
            raise ConfigError(f"positions must be a non-empty subset of 0..{len(self.seq.numbers) - 1}")
        self.n_views = int(n_views)
        self.train = bool(train)

    def __len__(self) -> int:
        return len(self.positions)

    def view_set(self, index: int) -> ViewSet:
        pool = 2 * (self.n_views - 1) if self.train else 0
        rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, (1,)))) if self.train else None
        return load_view_set(self.seq, self.positions[index], self.n_views, pool=pool, rng=rng)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        vs = self.view_set(index)
        return frames_to_item(vs.frames, vs.depth_min, vs.depth_max)


class CropAugmentDataset(Dataset):
    """Random inference-scale crops (:func:`data.crops.random_crop`) of another dataset's
    full-size samples, optionally rescaled first and photometrically augmented per view.

    Args:
        base: full-size samples (at least ``hw`` after scaling).
        hw: crop size.
        scale_range: the sample is scaled by a factor drawn from this range first (never below
            what keeps it at least ``hw``).
        augment: per-view photometric augmentation, or None.
    """

    def __init__(self, base: Dataset, hw: tuple[int, int], scale_range: tuple[float, float] = (1.0, 1.0),
                 augment: PhotometricAugment | None = None) -> None:
        self.base = base
        self.hw = (int(hw[0]), int(hw[1]))
        if not 0 < scale_range[0] <= scale_range[1]:
            raise ConfigError(f"scale_range must satisfy 0 < lo <= hi, got {scale_range}")
        self.scale_range = scale_range
        self.augment = augment

    def __len__(self) -> int:
        return len(self.base)  # type: ignore[arg-type]

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        rng = np.random.default_rng(int(torch.randint(0, 2**31 - 1, (1,))))
        sample = self.base[index]
        h, w = sample["images"].shape[2:]
        lowest = max(self.hw[0] / h, self.hw[1] / w)
        lo, hi = max(self.scale_range[0], lowest), max(self.scale_range[1], lowest)
        factor = float(rng.uniform(lo, hi))
        if abs(factor - 1.0) > 1e-3:
            # Scaling by f then cropping hw = cropping hw / f, then resizing that window to hw.
            window = (min(h, int(round(self.hw[0] / factor))), min(w, int(round(self.hw[1] / factor))))
            sample = resize_sample(random_crop(sample, window, rng), self.hw)
        else:
            sample = random_crop(sample, self.hw, rng)
        if self.augment is not None:
            sample["images"] = self.augment(sample["images"], rng)
        return sample


class MixedBatchSampler(Sampler[list[int]]):
    """Endless batches over a ConcatDataset, each batch from one part (parts may differ in view
    count or size), the part drawn with probability proportional to ``weights``.

    Args:
        sizes: length of each part, in ConcatDataset order.
        weights: relative share of batches per part.
        batch_size: samples per batch.
        seed: base seed; batch k of a run started at ``start`` is fully determined by (seed, k).
        start: index of the first batch (resume).
    """

    def __init__(self, sizes: Sequence[int], weights: Sequence[float], batch_size: int, seed: int = 0,
                 start: int = 0) -> None:
        if len(sizes) != len(weights) or not sizes:
            raise ConfigError("MixedBatchSampler needs one weight per part")
        if min(sizes) < 1 or min(weights) < 0 or sum(weights) <= 0:
            raise ConfigError(f"parts need >= 1 sample and weights >= 0 with a positive sum: {sizes}, {weights}")
        self.sizes = [int(s) for s in sizes]
        self.offsets = np.concatenate([[0], np.cumsum(self.sizes)[:-1]]).astype(int)
        w = np.asarray(weights, dtype=np.float64)
        self.probabilities = w / w.sum()
        self.batch_size = int(batch_size)
        self.seed = int(seed)
        self.start = int(start)

    def batch(self, k: int) -> list[int]:
        """The indices of batch ``k``."""
        rng = np.random.default_rng((self.seed, k))
        part = int(rng.choice(len(self.sizes), p=self.probabilities))
        picks = rng.choice(self.sizes[part], size=self.batch_size, replace=self.sizes[part] < self.batch_size)
        return [int(self.offsets[part] + i) for i in picks]

    def __iter__(self) -> Iterator[list[int]]:
        k = self.start
        while True:
            yield self.batch(k)
            k += 1
