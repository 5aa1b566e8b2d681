"""DTU-style evaluation of a fused point cloud against ground-truth surface points, and a renderer.

Metrics (as in the DTU MVS benchmark, distances in scene units):

* accuracy: distance of every fused point to its nearest ground-truth point (mean, median);
* completeness: distance of every ground-truth point to its nearest fused point (mean, median);
* overall: (mean accuracy + mean completeness) / 2.

Distances are truncated at ``max_dist`` (a point farther than that counts as ``max_dist``), so a
few wild outliers cannot dominate the means; the fraction of points within ``max_dist`` and
within finer thresholds is reported too (precision / recall as in Tanks and Temples). Both
clouds are first voxel-downsampled at ``voxel`` (DTU evaluates at a fixed point density) and,
when larger than ``max_points``, randomly subsampled (fixed seed) to bound the time of the
nearest-neighbour search (a voxel hash, exact up to ``max_dist``: :func:`nearest_distances`).
``scene_size`` is the diagonal of the ground truth's 1st-99th percentile bounding box; every
distance is also given relative to it.

Ground truth comes from an input with depth maps (the shipped bags' ``/camera/depth_gt``, an
MVSNet folder's ``depth_gt/``): the GT depth of the reconstructed reference views, lifted to the
world with each frame's K and pose.

Command line (``python -m zipmvs_ros.tools.cloud_eval``)::

    python -m zipmvs_ros.tools.cloud_eval out/demo bags/space_flyaround --render out/demo/cloud.png

reads ``fused.ply`` and ``summary.json`` of a reconstruction directory, prints the metrics as
JSON and optionally renders the cloud (:func:`render_cloud`).
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from zipmvs_ros.core.camera import backproject, invert_pose
from zipmvs_ros.errors import ConfigError, InputError, ZipMVSError
from zipmvs_ros.core.frame import Frame
from zipmvs_ros.core.fusion import voxel_downsample
from zipmvs_ros.tools.cli_common import strict_json

LOG = logging.getLogger(__name__)

DEFAULT_THRESHOLDS_REL: tuple[float, ...] = (0.0025, 0.005, 0.01)


@dataclass(frozen=True)
class CloudMetrics:
    """Accuracy / completeness of a cloud, absolute (scene units) and relative to scene size.

    Attributes:
        accuracy_mean, accuracy_median: fused -> GT distances.
        completeness_mean, completeness_median: GT -> fused distances.
        overall: (accuracy_mean + completeness_mean) / 2.
        precision, recall: fractions of fused / GT points within each threshold (keys: the
            threshold in scene units, formatted).
        scene_size: GT bounding-box diagonal (1st-99th percentiles).
        max_dist: truncation distance.
        voxel: evaluation voxel.
        n_pred, n_gt: points evaluated after downsampling.
    """

    accuracy_mean: float
    accuracy_median: float
    completeness_mean: float
    completeness_median: float
    overall: float
    precision: dict[str, float]
    recall: dict[str, float]
    scene_size: float
    max_dist: float
    voxel: float
    n_pred: int
    n_gt: int

    def relative(self) -> dict[str, float]:
        """The five distances divided by ``scene_size``."""
        keys = ("accuracy_mean", "accuracy_median", "completeness_mean", "completeness_median", "overall")
        return {k: getattr(self, k) / self.scene_size for k in keys}

    def to_dict(self) -> dict[str, object]:
        """JSON-ready dict with a ``relative`` entry."""
        out: dict[str, object] = asdict(self)
        out["relative"] = self.relative()
        return out


def gt_cloud(frames: Sequence[Frame], pixel_stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth surface points of frames that carry ``depth_gt``.

    Args:
        frames: frames with depth_gt (NaN or <= 0 invalid); frames without it are skipped.
        pixel_stride: use every n-th pixel in both directions (>= 1).

    Returns:
        xyz (N, 3) float32 world points and rgb (N, 3) uint8 colours.
    """
    if pixel_stride < 1:
        raise ConfigError(f"pixel_stride must be >= 1, got {pixel_stride}")
    xyzs, rgbs = [], []
    for f in frames:
        if f.depth_gt is None:
            continue
        depth = np.asarray(f.depth_gt, dtype=np.float64)[::pixel_stride, ::pixel_stride]
        K = f.K.copy()
        K[:2] /= pixel_stride  # pixel (c, r) of the strided map is pixel (s c, s r) of the full one
        K[2] = [0.0, 0.0, 1.0]
        valid = np.isfinite(depth) & (depth > 0)
        pts = backproject(np.where(valid, depth, np.nan), K)[valid]
        xyzs.append(pts @ f.world_T_cam[:3, :3].T + f.world_T_cam[:3, 3])
        rgbs.append(f.image[::pixel_stride, ::pixel_stride][valid])
    if not xyzs:
        raise InputError("no frame carries ground-truth depth (depth_gt); cannot evaluate")
    return np.concatenate(xyzs).astype(np.float32), np.concatenate(rgbs).astype(np.uint8)


def scene_size(xyz: np.ndarray) -> float:
    """Diagonal of the 1st-99th percentile bounding box of (N, 3) points."""
    pts = np.asarray(xyz, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or pts.shape[0] == 0:
        raise InputError(f"need a non-empty (N, 3) cloud, got {pts.shape}")
    lo, hi = np.percentile(pts, [1.0, 99.0], axis=0)
    size = float(np.linalg.norm(hi - lo))
    if not size > 0:
        raise InputError("the cloud has zero extent; cannot define a scene size")
    return size


_OFFSETS = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), -1).reshape(-1, 3)
_KEY_BITS = 21
_KEY_HALF = 1 << (_KEY_BITS - 1)


def _cell_keys(cells: np.ndarray) -> np.ndarray:
    """(N, 3) int64 cell indices -> (N,) int64 keys (21 bits per axis)."""
    shifted = cells + _KEY_HALF
    if shifted.size and (shifted.min() < 0 or shifted.max() >= 2 * _KEY_HALF):
        raise ConfigError("the cloud spans more than 1e6 cells; use a larger max_dist")
    return (shifted[:, 0] << (2 * _KEY_BITS)) | (shifted[:, 1] << _KEY_BITS) | shifted[:, 2]


class _CellGrid:
    """Target points bucketed in cubic cells of edge ``cell`` (sorted by cell key)."""

    def __init__(self, target: np.ndarray, cell: float) -> None:
        self.cell = cell
        keys = _cell_keys(np.floor(target / cell).astype(np.int64))
        order = np.argsort(keys, kind="stable")
        self.points = target[order]
        self.keys, self.starts, self.counts = np.unique(keys[order], return_index=True, return_counts=True)

    def search(self, query: np.ndarray, best_d2: np.ndarray, max_pairs: int = 4_000_000) -> None:
        """Lower ``best_d2`` (N,) to the squared distance of the nearest point in the 27 cells
        around each query; exact for every query whose nearest point is closer than ``cell``."""
        qcells = np.floor(query / self.cell).astype(np.int64)
        last = self.keys.size - 1
        for off in _OFFSETS:
            keys = _cell_keys(qcells + off)
            pos = np.minimum(np.searchsorted(self.keys, keys), last)
            qi = np.flatnonzero(self.keys[pos] == keys)
            if qi.size == 0:
                continue
            cnt = self.counts[pos[qi]]
            st = self.starts[pos[qi]]
            block = (np.cumsum(cnt) - 1) // max_pairs  # blocks of about max_pairs candidate pairs
            splits = (np.flatnonzero(np.diff(block)) + 1).tolist()
            for lo, hi in zip([0, *splits], [*splits, qi.size]):
                c, s = cnt[lo:hi], st[lo:hi]
                first = np.cumsum(c) - c
                tidx = np.repeat(s - first, c) + np.arange(int(c.sum()))
                diff = np.repeat(query[qi[lo:hi]], c, axis=0) - self.points[tidx]
                seg = np.minimum.reduceat(np.einsum("ij,ij->i", diff, diff), first)
                rows = qi[lo:hi]
                best_d2[rows] = np.minimum(best_d2[rows], seg)


def nearest_distances(query: np.ndarray, target: np.ndarray, max_dist: float) -> np.ndarray:
    """Distance of every query point to its nearest target point, exact up to ``max_dist``.

    A voxel-hash search: targets are bucketed in cells of ``max_dist / 4`` and of ``max_dist``;
    a query is answered from the 27 cells around it on the fine grid when its nearest point
    there is within the fine cell size, else from the coarse grid. Queries with no target
    within ``max_dist`` get ``inf``.

    Args:
        query: (N, 3) points.
        target: (M, 3) points, M >= 1.
        max_dist: largest distance that must be exact (> 0).

    Returns:
        (N,) float64 distances (``inf`` beyond ``max_dist``).
    """
    q = np.asarray(query, dtype=np.float64)
    t = np.asarray(target, dtype=np.float64)
    if q.ndim != 2 or q.shape[1] != 3 or t.ndim != 2 or t.shape[1] != 3:
        raise InputError(f"query and target must be (N, 3), got {q.shape} and {t.shape}")
    if t.shape[0] == 0:
        raise InputError("target cloud is empty")
    if not (np.isfinite(max_dist) and max_dist > 0):
        raise ConfigError(f"max_dist must be positive, got {max_dist}")
    centre = t.mean(axis=0)
    q, t = q - centre, t - centre
    best = np.full(q.shape[0], np.inf)
    fine = _CellGrid(t, max_dist / 4.0)
    fine.search(q, best)
    open_q = np.flatnonzero(best > fine.cell ** 2)
    if open_q.size:
        sub = best[open_q]
        _CellGrid(t, max_dist).search(q[open_q], sub)
        best[open_q] = sub
    dist = np.sqrt(best)
    dist[dist > max_dist] = np.inf
    return dist


def _prepare(xyz: np.ndarray, voxel: float, max_points: int, rng: np.random.Generator) -> np.ndarray:
    pts = np.asarray(xyz, dtype=np.float32)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    if pts.shape[0] == 0:
        return pts
    pts, _ = voxel_downsample(pts, np.zeros(pts.shape, np.uint8), voxel)
    if pts.shape[0] > max_points:
        pts = pts[np.sort(rng.choice(pts.shape[0], max_points, replace=False))]
    return pts


def evaluate_cloud(pred_xyz: np.ndarray, gt_xyz: np.ndarray, max_dist: float | None = None,
                   voxel: float | None = None, max_points: int = 60000,
                   thresholds: Sequence[float] | None = None, seed: int = 0) -> CloudMetrics:
    """Accuracy and completeness of ``pred_xyz`` against ``gt_xyz``.

    Args:
        pred_xyz: (N, 3) fused points.
        gt_xyz: (M, 3) ground-truth surface points.
        max_dist: truncation distance; default 2% of the scene size.
        voxel: evaluation voxel; default scene size / 1000.
        max_points: most points per cloud after downsampling (random subset beyond).
        thresholds: precision / recall thresholds in scene units; default 0.25%, 0.5%, 1% of
            the scene size.
        seed: seed of the random subsets.
    """
    gt = np.asarray(gt_xyz, dtype=np.float32)
    gt = gt[np.all(np.isfinite(gt), axis=1)] if gt.ndim == 2 else gt
    size = scene_size(gt)
    max_dist = 0.02 * size if max_dist is None else float(max_dist)
    voxel = size / 1000.0 if voxel is None else float(voxel)
    if not (max_dist > 0 and voxel > 0):
        raise ConfigError(f"max_dist and voxel must be positive, got {max_dist}, {voxel}")
    if max_points < 1:
        raise ConfigError(f"max_points must be >= 1, got {max_points}")
    ths = [t * size for t in DEFAULT_THRESHOLDS_REL] if thresholds is None else [float(t) for t in thresholds]
    rng = np.random.default_rng(seed)
    pred = _prepare(pred_xyz, voxel, max_points, rng)
    gt = _prepare(gt, voxel, max_points, rng)
    if pred.shape[0] == 0:
        raise InputError("the fused cloud is empty; nothing to evaluate (were all points filtered out?)")
    acc = np.minimum(nearest_distances(pred, gt, max_dist), max_dist)
    comp = np.minimum(nearest_distances(gt, pred, max_dist), max_dist)
    keys = [f"{t:.4g}" for t in ths + [max_dist]]
    return CloudMetrics(
        accuracy_mean=float(acc.mean()), accuracy_median=float(np.median(acc)),
        completeness_mean=float(comp.mean()), completeness_median=float(np.median(comp)),
        overall=float((acc.mean() + comp.mean()) / 2.0),
        precision={k: float(np.mean(acc < t)) for k, t in zip(keys, ths + [max_dist])},
        recall={k: float(np.mean(comp < t)) for k, t in zip(keys, ths + [max_dist])},
        scene_size=size, max_dist=max_dist, voxel=voxel, n_pred=int(pred.shape[0]), n_gt=int(gt.shape[0]),
    )


# --------------------------------------------------------------------------------------------
# rendering
# --------------------------------------------------------------------------------------------


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """world_T_cam of an optical-frame camera (x right, y down, z forward) at ``eye`` facing ``target``."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    if not np.linalg.norm(z) > 0:
        raise InputError("eye and target coincide")
    z /= np.linalg.norm(z)
    down = -np.asarray(up, dtype=np.float64)
    y = down - np.dot(down, z) * z
    if not np.linalg.norm(y) > 1e-9:
        raise InputError("up is parallel to the viewing direction")
    y /= np.linalg.norm(y)
    T = np.eye(4)
    T[:3, :3] = np.stack([np.cross(y, z), y, z], axis=1)
    T[:3, 3] = eye
    return T


def overview_camera(xyz: np.ndarray, cameras: Sequence[np.ndarray], hw: tuple[int, int] = (480, 640),
                    fov_deg: float = 45.0, elevation_deg: float = 25.0) -> tuple[np.ndarray, np.ndarray]:
    """A virtual camera that sees the whole cloud from the side the input cameras looked from.

    Args:
        xyz: (N, 3) cloud.
        cameras: world_T_cam (4, 4) of the input views (their mean centre and mean "up" set the
            viewing side and roll).
        hw: (H, W) of the picture.
        fov_deg: horizontal field of view.
        elevation_deg: extra tilt above the mean camera direction.

    Returns:
        K (3, 3) and world_T_cam (4, 4) of the virtual camera.
    """
    pts = np.asarray(xyz, dtype=np.float64)
    target = np.median(pts, axis=0)
    radius = float(np.percentile(np.linalg.norm(pts - target, axis=1), 98))
    centres = np.array([T[:3, 3] for T in cameras])
    up = -np.mean([T[:3, 1] for T in cameras], axis=0)
    up /= max(np.linalg.norm(up), 1e-12)
    back = centres.mean(axis=0) - target
    if np.linalg.norm(back) < 1e-9:
        back = -np.mean([T[:3, 2] for T in cameras], axis=0)
    back /= np.linalg.norm(back)
    side = np.cross(up, back)
    if np.linalg.norm(side) > 1e-9:
        side /= np.linalg.norm(side)
        a = np.radians(elevation_deg)  # rotate 'back' towards 'up' about 'side' (Rodrigues)
        back = back * np.cos(a) + np.cross(side, back) * np.sin(a) + side * np.dot(side, back) * (1 - np.cos(a))
    h, w = hw
    f = (w / 2.0) / np.tan(np.radians(fov_deg) / 2.0)
    half_min = np.radians(fov_deg) / 2.0 * min(1.0, h / w)
    dist = 1.15 * radius / np.sin(half_min)
    K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    return K, look_at(target + back * dist, target, up)


def render_cloud(xyz: np.ndarray, rgb: np.ndarray, K: np.ndarray, world_T_cam: np.ndarray,
                 hw: tuple[int, int] = (480, 640), radius: int = 1, normals: np.ndarray | None = None,
                 background: tuple[int, int, int] = (255, 255, 255)) -> np.ndarray:
    """Draw a point cloud with square z-buffered splats.

    Args:
        xyz: (N, 3) world points; rgb: (N, 3) uint8 colours.
        K: (3, 3) intrinsics of the virtual camera; world_T_cam: its (4, 4) pose.
        hw: (H, W) of the picture.
        radius: splat half-size in pixels (0 = one pixel per point).
        normals: optional (N, 3) normals for headlight shading (0.35 + 0.65 |n . view|).
        background: RGB of empty pixels.

    Returns:
        (H, W, 3) uint8 RGB picture; nearer points hide farther ones.
    """
    pts = np.asarray(xyz, dtype=np.float64)
    cols = np.asarray(rgb)
    if pts.ndim != 2 or pts.shape[1] != 3 or cols.shape != pts.shape or cols.dtype != np.uint8:
        raise InputError(f"need (N, 3) xyz and (N, 3) uint8 rgb, got {pts.shape}, {cols.shape} {cols.dtype}")
    if radius < 0:
        raise ConfigError(f"radius must be >= 0, got {radius}")
    h, w = int(hw[0]), int(hw[1])
    img = np.empty((h, w, 3), np.uint8)
    img[:] = background
    cam_T_world = invert_pose(world_T_cam)
    cam = pts @ cam_T_world[:3, :3].T + cam_T_world[:3, 3]
    front = cam[:, 2] > 1e-6
    cam, cols = cam[front], cols[front].astype(np.float64)
    if normals is not None:
        nrm = np.asarray(normals, dtype=np.float64)[front] @ cam_T_world[:3, :3].T
        ray = cam / np.linalg.norm(cam, axis=1, keepdims=True)
        cols = cols * (0.35 + 0.65 * np.abs(np.sum(nrm * ray, axis=1)))[:, None]
    if cam.shape[0] == 0:
        return img
    uvw = cam @ np.asarray(K, dtype=np.float64).T
    u = np.rint(uvw[:, 0] / uvw[:, 2]).astype(np.int64)
    v = np.rint(uvw[:, 1] / uvw[:, 2]).astype(np.int64)
    z = cam[:, 2]
    pix, depth, src = [], [], []
    for dv in range(-radius, radius + 1):
        for du in range(-radius, radius + 1):
            uu, vv = u + du, v + dv
            ok = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
            pix.append(vv[ok] * w + uu[ok])
            depth.append(z[ok])
            src.append(np.flatnonzero(ok))
    pix_all, z_all, src_all = np.concatenate(pix), np.concatenate(depth), np.concatenate(src)
    order = np.lexsort((z_all, pix_all))  # by pixel, nearest first
    first = np.unique(pix_all[order], return_index=True)[1]
    winners = order[first]
    img.reshape(-1, 3)[pix_all[winners]] = np.clip(np.rint(cols[src_all[winners]]), 0, 255).astype(np.uint8)
    return img


def error_colours(distances: np.ndarray, max_dist: float) -> np.ndarray:
    """(N,) distances -> (N, 3) uint8 RGB on the turbo colormap over [0, max_dist]."""
    t = np.clip(np.asarray(distances, dtype=np.float64) / max_dist, 0.0, 1.0)
    lut = cv2.cvtColor(cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(256, 1), cv2.COLORMAP_TURBO),
                       cv2.COLOR_BGR2RGB).reshape(256, 3)
    return lut[np.rint(t * 255).astype(np.int64)]


# --------------------------------------------------------------------------------------------
# command line
# --------------------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface."""
    p = argparse.ArgumentParser(prog="python -m zipmvs_ros.tools.cloud_eval",
                                description="Evaluate (and render) a zipmvs-reconstruct result against GT depth.")
    p.add_argument("result", type=Path, help="reconstruction directory (fused.ply, summary.json)")
    p.add_argument("input", type=Path, help="the INPUT it was made from, with GT depth (bag or MVSNet folder)")
    p.add_argument("--max-dist", type=float, default=None, help="truncation distance (default 2%% of scene size)")
    p.add_argument("--voxel", type=float, default=None, help="evaluation voxel (default scene size / 1000)")
    p.add_argument("--max-points", type=int, default=60000, help="most points per cloud (default 60000)")
    p.add_argument("--render", type=Path, default=None, help="write a picture of the cloud (PNG)")
    p.add_argument("--render-error", type=Path, default=None,
                   help="write a picture coloured by distance to GT (PNG)")
    p.add_argument("--render-gt", type=Path, default=None,
                   help="write a picture of the ground-truth cloud from the same viewpoint (PNG)")
    p.add_argument("--size", default="480x640", help="picture size HxW (default 480x640)")
    p.add_argument("--json", type=Path, default=None, help="also write the metrics to this file")
    return p


def main(argv: list[str] | None = None) -> int:
    """Evaluate a reconstruction directory; print the metrics as JSON. Returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    from zipmvs_ros.data.inputs import load_input
    from zipmvs_ros.data.ply import read_ply
    from zipmvs_ros.core.preview import save_png

    try:
        h, w = (int(x) for x in args.size.lower().split("x"))
        summary = json.loads((args.result / "summary.json").read_text())
        cloud = read_ply(args.result / "fused.ply")
        scene = load_input(args.input)
        ids = {v["id"] for v in summary["views"]}
        refs = [f for f in scene.frames if f.name in ids]
        gt_xyz, _ = gt_cloud(refs)
        metrics = evaluate_cloud(cloud.xyz, gt_xyz, args.max_dist, args.voxel, args.max_points)
        out = metrics.to_dict()
        print(strict_json(out, indent=1))
        if args.json is not None:
            args.json.write_text(strict_json(out, indent=1) + "\n")
        if args.render is not None or args.render_error is not None or args.render_gt is not None:
            K, pose = overview_camera(cloud.xyz, [f.world_T_cam for f in refs], (h, w))
            if args.render is not None:
                rgb = cloud.rgb if cloud.rgb is not None else np.full(cloud.xyz.shape, 200, np.uint8)
                save_png(args.render, render_cloud(cloud.xyz, rgb, K, pose, (h, w), normals=cloud.normals))
            if args.render_gt is not None:
                gt_pts, gt_rgb = gt_cloud(refs, pixel_stride=2)
                save_png(args.render_gt, render_cloud(gt_pts, gt_rgb, K, pose, (h, w)))
            if args.render_error is not None:
                gt_pts = _prepare(gt_xyz, metrics.voxel, args.max_points, np.random.default_rng(0))
                dist = nearest_distances(cloud.xyz, gt_pts, metrics.max_dist)
                save_png(args.render_error, render_cloud(cloud.xyz, error_colours(dist, metrics.max_dist), K,
                                                         pose, (h, w)))
    except (ZipMVSError, OSError, KeyError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
