"""``zipmvs-reconstruct INPUT --out DIR``: depth maps, fused point cloud and previews from recorded data.

INPUT is a rosbag2 bag (directory with metadata.yaml, or a bare .mcap) with image, camera_info and
pose topics, or an MVSNet / DTU folder (images/, cams/, pair.txt); its kind is detected from its
contents. DIR receives::

    depth/<id>.npy        float32 z-depth at the input resolution, NaN where the network has none
    confidence/<id>.npy   float32 confidence in [0, 1]
    mask/<id>.png         pixels that survived the fusion filters (255)
    preview/<id>.png      image | depth | confidence, with colour bars
    fused.ply             binary PLY: x y z (nx ny nz) red green blue
    result.mcap           (bag input) input images + depth, confidence, points; opens in Foxglove
    summary.json          per view and global figures and the settings, written last

Example::

    zipmvs-reconstruct bags/space_flyaround --out out/space --height 256 --width 320 --num-views 5
"""
from __future__ import annotations

import argparse
import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from zipmvs_ros.errors import InputError, ZipMVSError
from zipmvs_ros.tools.cli_common import setup_logging
from zipmvs_ros.core.heap import retain_freed_memory

LOG = logging.getLogger("zipmvs.reconstruct")


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (np.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of zipmvs-reconstruct."""
    p = argparse.ArgumentParser(prog="zipmvs-reconstruct", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("input", type=Path, nargs="+",
                   help="rosbag2 bag directory, .mcap file or MVSNet folder; several go to --out/<name> each")
    p.add_argument("--skip-damaged", action="store_true",
                   help="bag input: leave out chunks whose CRC does not match (warned, counted in the summary) "
                        "instead of refusing the bag")
    p.add_argument("--out", type=Path, required=True, help="output directory")
    p.add_argument("--overwrite", action="store_true", help="replace an earlier result in --out")

    g = p.add_argument_group("network")
    g.add_argument("--weights", type=Path, default=None, help="checkpoint (default: the shipped weights)")
    g.add_argument("--device", default="cpu", help="torch device, e.g. cpu, cuda, cuda:1")
    g.add_argument("--num-views", type=int, default=5, help="images per depth map, reference included")
    g.add_argument("--max-dim", type=_positive_int, default=None,
                   help="cap of the inference size's long side (the memory planner picks the size)")
    g.add_argument("--height", type=_positive_int, default=None, help="fixed inference height (with --width)")
    g.add_argument("--width", type=_positive_int, default=None, help="fixed inference width (with --height)")
    g.add_argument("--max-memory-mb", type=_positive_float, default=None, help="peak memory budget per depth map")
    g.add_argument("--threads", type=_positive_int, default=None, help="CPU threads of torch (default: torch's)")
    g.add_argument("--memory", choices=("auto", "all", "first", "off"), default="auto",
                   help="peak-memory measurement: every view (all), first view per configuration, or off; "
                        "auto = all on CUDA, first on CPU")

    g = p.add_argument_group("views")
    g.add_argument("--views", type=str, default=None,
                   help="reference view ids, comma-separated (e.g. 00000000,00000004 or 0,4); default all")
    g.add_argument("--stride", type=_positive_int, default=1, help="use every n-th input image")
    g.add_argument("--max-frames", type=_positive_int, default=None, help="use at most this many input images")

    g = p.add_argument_group("fusion")
    g.add_argument("--conf-threshold", type=float, default=0.3, help="keep pixels with confidence above this")
    g.add_argument("--geo-pixel", type=float, default=1.0, help="largest reprojection error (pixels)")
    g.add_argument("--geo-depth", type=float, default=0.01, help="largest relative depth difference")
    g.add_argument("--min-consistent", type=int, default=3, help="least number of consistent source views")
    g.add_argument("--fusion-sources", type=_positive_int, default=10,
                   help="reference views each view is checked against")
    g.add_argument("--voxel", type=_positive_float, default=None, help="voxel downsampling edge (scene units)")
    g.add_argument("--min-intensity", type=int, default=0,
                   help="do not fuse pixels with no channel above this (0-255) within 1 px, e.g. 10 for black "
                        "sky; 0 = off")
    g.add_argument("--no-normals", action="store_true", help="do not write normals to fused.ply")

    g = p.add_argument_group("bag input")
    g.add_argument("--image-topic", default="/camera/image_raw",
                   help="sensor_msgs/Image or CompressedImage; when the bag lacks it but has <topic>/compressed "
                        "(image_transport), that is used")
    g.add_argument("--camera-info-topic", default="/camera/camera_info", help="sensor_msgs/CameraInfo")
    g.add_argument("--pose-topic", default="/camera/pose",
                   help="pose of the camera optical frame: PoseStamped, PoseWithCovarianceStamped, Odometry "
                        "or TransformStamped")
    g.add_argument("--depth-gt-topic", default="/camera/depth_gt", help="optional ground-truth depth (32FC1)")
    g.add_argument("--depth-min", type=_positive_float, default=None,
                   help="nearest scene depth; default: the bag's /zipmvs/info, else estimated by triangulating "
                        "image features with the poses")
    g.add_argument("--depth-max", type=_positive_float, default=None, help="farthest scene depth")
    g.add_argument("--pose-tolerance", type=_positive_float, default=0.2,
                   help="largest gap between pose samples that is interpolated (seconds)")
    g.add_argument("--no-result-bag", action="store_true", help="do not write result.mcap for bag input")

    g = p.add_argument_group("distributed (Ray; pip install '.[distributed]')")
    g.add_argument("--ray", nargs="?", const="local", default=None, metavar="auto|ADDRESS|local[:N]",
                   help="compute depth maps on Ray actors: local[:N] starts Ray on this machine's loopback with "
                        "N CPUs (default all), auto joins the cluster `ray start` runs here, ADDRESS (host:port) "
                        "joins that cluster's head")
    g.add_argument("--ray-workers", type=_positive_int, default=None,
                   help="number of actors (default: as many as the cluster's CPUs / --ray-cpus allow)")
    g.add_argument("--ray-cpus", type=_positive_float, default=1.0,
                   help="CPUs each actor reserves; also its torch threads unless --threads is given")
    g.add_argument("--ray-gpus", type=float, default=None,
                   help="GPUs each actor reserves (default 1 with a cuda --device, else 0)")
    g.add_argument("--ray-retries", type=int, default=3,
                   help="times a view is tried again on another actor after its actor died")
    g.add_argument("--ray-fusion", choices=("driver", "cluster"), default="driver",
                   help="where each input's fusion and writing run: a thread of this process, or a Ray task of "
                        "1 CPU (the output folder must then be at the same path on every machine)")
    g.add_argument("--resume", action="store_true",
                   help="(with --ray) keep the views an interrupted run finished (<out>/.zipmvs-views) and "
                        "compute only the rest; inputs already complete are skipped")

    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    return p


def parse_view_ids(text: str | None, names: Sequence[str]) -> tuple[str, ...] | None:
    """'00000003,7' -> ('00000003', '00000007'); plain numbers match zero-padded ids."""
    if text is None:
        return None
    known = set(names)
    out = []
    for token in (t.strip() for t in text.split(",")):
        if not token:
            continue
        if token not in known and token.isdigit():
            padded = f"{int(token):08d}"
            token = padded if padded in known else token
        out.append(token)
    if not out:
        raise InputError("--views is empty; give view ids like 00000000,00000004")
    return tuple(out)


def inference_size(args: argparse.Namespace) -> tuple[int, int] | None:
    """The fixed (height, width) of --height/--width, or None for the memory planner (InputError if inconsistent)."""
    if (args.height is None) != (args.width is None):
        raise InputError("give --height and --width together (or --max-dim alone)")
    if args.height is None:
        return None
    if args.max_dim is not None:
        raise InputError("--max-dim and --height/--width exclude each other")
    if min(args.height, args.width) < 16:
        raise InputError(f"inference size must be at least 16x16, got {args.height}x{args.width}")
    return int(args.height), int(args.width)


def _image_topic(path: Path, topic: str) -> str:
    """``topic``, or ``topic/compressed`` when a bag has only that (as ``ros2 bag record`` of image_transport)."""
    from zipmvs_ros.data.bags import read_bag_info
    from zipmvs_ros.data.inputs import InputKind, detect_input_kind

    if detect_input_kind(path) is InputKind.MVSNET:
        return topic
    have = read_bag_info(path).topics
    if topic not in have and f"{topic}/compressed" in have:
        LOG.info("bag has no %s; reading %s/compressed", topic, topic)
        return f"{topic}/compressed"
    return topic


def weights_info(path: Path | None) -> dict[str, Any]:
    """Path and checkpoint metadata of the weights, for summary.json."""
    from zipmvs_ros.model.checkpoint import default_weights_path, read_checkpoint

    resolved = default_weights_path() if path is None else path
    meta = read_checkpoint(resolved).get("metadata", {})
    return {"path": str(resolved), "shipped": path is None,
            "metadata": {k: v for k, v in meta.items() if isinstance(v, (str, int, float, bool))}}


def progress_bar(total: int, disabled: bool, initial: int = 0) -> Any:
    """One tqdm bar over ``total`` views on stderr (views/s, ETA); silent when not a terminal."""
    from tqdm import tqdm

    return tqdm(total=total, initial=initial, unit="view", desc="depth maps",
                disable=disabled or not sys.stderr.isatty(), file=sys.stderr, dynamic_ncols=True)


def _input_name(path: Path) -> str:
    """``bags/run1`` -> run1, ``x/run2.mcap`` -> run2, ``bags/run3/metadata.yaml`` -> run3."""
    path = Path(os.path.abspath(path))
    if path.name == "metadata.yaml":
        path = path.parent
    return path.stem if path.suffix == ".mcap" else path.name


def output_dirs(inputs: Sequence[Path], out: Path) -> list[Path]:
    """Output folder of each input: ``out`` itself for one input, ``out/<input name>`` for several.

    Raises:
        InputError: two inputs would share an output folder (same name).
    """
    if len(inputs) == 1:
        return [out]
    names = [_input_name(p) for p in inputs]
    seen: dict[str, Path] = {}
    for name, path in zip(names, inputs):
        if name in seen:
            raise InputError(f"inputs {seen[name]} and {path} would both write to {out / name}; "
                             "give each input a distinct name (rename or link one)")
        seen[name] = path
    return [out / name for name in names]


@dataclass
class PreparedInput:
    """One loaded INPUT with its view selection.

    Attributes:
        path: the INPUT as given.
        scene: its frames, depth ranges, pairs.
        config: the reconstruction settings.
        ranked: per frame, candidate sources best first.
        refs: reference frame indices, input order.
    """

    path: Path
    scene: Any  # zipmvs_ros.data.inputs.SceneInput
    config: Any  # zipmvs_ros.offline.OfflineConfig
    ranked: list[list[int]]
    refs: list[int]


def prepare_input(args: argparse.Namespace, path: Path) -> PreparedInput:
    """Load ``path`` and select its reference views and their sources (no network)."""
    from zipmvs_ros.core.fusion import FusionConfig
    from zipmvs_ros.data.inputs import BagTopics, load_input
    from zipmvs_ros.offline import OfflineConfig, estimate_depth_ranges, rank_sources, select_references

    fusion = FusionConfig(conf_threshold=args.conf_threshold, geo_pixel=args.geo_pixel, geo_depth=args.geo_depth,
                          min_consistent=args.min_consistent)
    topics = BagTopics(image=_image_topic(path, args.image_topic), camera_info=args.camera_info_topic,
                       pose=args.pose_topic, depth_gt=args.depth_gt_topic)
    scene = load_input(path, topics, args.depth_min, args.depth_max, stride=args.stride,
                       max_frames=args.max_frames, pose_tolerance_ns=int(round(args.pose_tolerance * 1e9)),
                       range_estimator=estimate_depth_ranges, skip_damaged=args.skip_damaged)
    config = OfflineConfig(num_views=args.num_views, references=parse_view_ids(args.views, scene.names),
                           fusion=fusion, fusion_sources=args.fusion_sources, voxel=args.voxel,
                           memory=args.memory, normals=not args.no_normals, min_intensity=args.min_intensity)
    ranked = rank_sources(scene.frames, scene.depth_ranges, scene.pairs)
    refs = select_references(scene.frames, config.references)
    LOG.info("%s input %s: %d frames %dx%d, %d reference views, depth %.4g..%.4g (%s)", scene.kind.value,
             path, len(scene.frames), *scene.frames[0].hw, len(refs), *scene.depth_ranges[0],
             scene.depth_range_origin)
    return PreparedInput(path=path, scene=scene, config=config, ranked=ranked, refs=refs)


def write_result(out: Any, prep: PreparedInput, views: Sequence[Any], args: argparse.Namespace,
                 extra: dict[str, Any], t_start: float, clock: Callable[[], float] = time.perf_counter) -> dict[str, Any]:
    """Fuse ``views`` and write every output of one input into the open ResultDir ``out``, then commit it.

    ``extra`` goes into summary.json after the input's description; ``wall_time_s`` counts from ``t_start``
    on ``clock`` (``time.time`` where the start was taken on another machine).
    """
    from zipmvs_ros.data.inputs import InputKind
    from zipmvs_ros.data.result_bag import ResultView, write_result_mcap
    from zipmvs_ros.offline import fuse_views, summary_dict, write_cloud, write_summary, write_view_files

    scene = prep.scene
    rec = fuse_views(scene.frames, views, prep.ranked, prep.config)
    write_view_files(out, scene.frames, rec, prep.config)
    write_cloud(out, rec)
    outputs = ["depth/", "confidence/", "mask/", "preview/", "fused.ply"]
    if scene.kind in (InputKind.BAG, InputKind.MCAP) and not args.no_result_bag:
        offsets = np.concatenate([[0], np.cumsum(rec.fusion.kept_counts)])
        result_views = [ResultView(v.index, v.depth, v.confidence, v.K,
                                   rec.fusion.xyz[offsets[k]:offsets[k + 1]],
                                   rec.fusion.rgb[offsets[k]:offsets[k + 1]]) for k, v in enumerate(rec.views)]
        write_result_mcap(out.path("result.mcap"), scene.frames, result_views, rec.xyz, rec.rgb,
                          world_frame=scene.world_frame)
        outputs.append("result.mcap")
    described = {
        "input": {"path": str(prep.path), "kind": scene.kind.value, "frames": len(scene.frames),
                  "image_hw": list(scene.frames[0].hw), "depth_range_origin": scene.depth_range_origin,
                  "world_frame": scene.world_frame, "damaged_chunks_skipped": scene.damage.chunks,
                  "damaged_messages_skipped": scene.damage.messages},
        **extra,
        "wall_time_s": round(clock() - t_start, 2),
        "outputs": outputs + ["summary.json"],
    }
    summary = summary_dict(scene.frames, scene.depth_ranges, rec, prep.config, described)
    write_summary(out, summary)
    out.commit()
    return summary


def load_estimator(weights: Path | None, device: str, max_memory_mb: float | None,
                   inference_hw: tuple[int, int] | None, max_dim: int | None) -> Any:
    """A DepthEstimator (InputError for an unusable device); the arguments are the CLI's network options."""
    from zipmvs_ros.core.pipeline import DepthEstimator

    try:
        return DepthEstimator.from_weights(weights, device=device, max_memory_mb=max_memory_mb,
                                           inference_hw=inference_hw, max_dim=max_dim)
    except RuntimeError as err:  # torch: unknown device string, CUDA init failures
        raise InputError(f"cannot use device {device!r}: {err}") from err


def run(args: argparse.Namespace, path: Path | None = None, out_dir: Path | None = None) -> dict[str, Any]:
    """Reconstruct one input in this process (default: the first of ``args.input`` into ``args.out``);
    return the summary written.

    ``--threads`` applies to this call only (torch's thread count is restored afterwards).
    """
    import torch

    threads_before = torch.get_num_threads()
    if args.threads is not None:
        torch.set_num_threads(args.threads)
    try:
        return _run(args, args.input[0] if path is None else path, args.out if out_dir is None else out_dir)
    finally:
        torch.set_num_threads(threads_before)


def _run(args: argparse.Namespace, path: Path, out_dir: Path) -> dict[str, Any]:
    from zipmvs_ros.offline import ResultDir, estimate_views

    import torch

    t_start = time.perf_counter()
    inference_hw = inference_size(args)
    out = ResultDir(out_dir, overwrite=args.overwrite)  # refuses an earlier result before any work
    prep = prepare_input(args, path)
    weights = weights_info(args.weights)
    estimator = load_estimator(args.weights, args.device, args.max_memory_mb, inference_hw, args.max_dim)

    with out:
        bar = progress_bar(len(prep.refs), args.no_progress)
        try:
            views = estimate_views(estimator, prep.scene.frames, prep.scene.depth_ranges, prep.refs, prep.ranked,
                                   prep.config, on_view=lambda v: bar.update(1))
        finally:
            bar.close()
        extra = {"weights": weights, "device": str(estimator.device), "torch_threads": torch.get_num_threads(),
                 "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY")}
        return write_result(out, prep, views, args, extra, t_start)


def summary_line(summary: dict[str, Any]) -> str:
    """One line: views, points, mean runtime per depth map, inference size."""
    hw = summary["views"][0]["inference_hw"] if summary["views"] else ["?", "?"]
    peak = summary.get("max_peak_mb")
    peak_text = f", peak {peak:.0f} MB" if peak is not None else ""
    chunks = summary.get("input", {}).get("damaged_chunks_skipped", 0)
    damage = (f"; skipped {chunks} damaged chunk(s), {summary['input']['damaged_messages_skipped']} message(s)"
              if chunks else "")
    why = f" ({summary['empty_reason']})" if summary.get("empty_reason") else ""
    return (f"{summary['num_views']} views, {summary['total_points']} points{why}, "
            f"{summary['mean_runtime_s']:.2f} s per depth map at {hw[0]}x{hw[1]}{peak_text}{damage}")


def _run_inputs(args: argparse.Namespace) -> int:
    """The single-process path: each input in turn; a failed input is reported and the next one runs."""
    outs = output_dirs(args.input, args.out)
    failed = 0
    for path, out in zip(args.input, outs):
        try:
            summary = run(args, path, out)
        except (ZipMVSError, OSError) as err:
            LOG.error("%s", err)
            LOG.error("no result was written to %s", out)
            failed += 1
            continue
        print(f"wrote {out}: {summary_line(summary)}")
    if failed and len(outs) > 1:
        LOG.error("%d of %d inputs failed", failed, len(outs))
    return 1 if failed else 0


def main(argv: list[str] | None = None) -> int:
    """Entry point of zipmvs-reconstruct. Returns the exit status (0 ok, 1 error or some input failed,
    2 usage or Ray missing, 130 interrupt)."""
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.resume and args.ray is None:
        parser.error("--resume needs --ray (the single-process run writes its result in one step)")
    if args.ray_retries < 0:
        parser.error(f"--ray-retries must be >= 0, got {args.ray_retries}")
    setup_logging(args.verbose)
    retain_freed_memory()  # forwards back to back reuse their freed pages (core/heap.py)
    # OpenMP threads that spin while waiting make a 2-thread forward 10-30x slower when another
    # process keeps the cores busy (measured here: 14 s instead of 0.4 s at 256x320). Sleeping
    # waits cost next to nothing on an idle machine. Takes effect only before torch is loaded;
    # an OMP_WAIT_POLICY set by the user wins.
    os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
    if args.ray is not None:
        from zipmvs_ros.distributed.cluster import INSTALL_HINT, ray_available

        if not ray_available():
            LOG.error("--ray needs Ray, which is not installed: %s", INSTALL_HINT)
            return 2
    try:
        if args.ray is None:
            return _run_inputs(args)
        from zipmvs_ros.distributed.job import run_job

        return run_job(args).exit_code
    except KeyboardInterrupt:
        if args.ray is None and len(args.input) == 1:
            LOG.error("interrupted; nothing was written to %s", args.out)
        elif args.ray is None:
            LOG.error("interrupted; inputs not finished have no result in %s", args.out)
        else:
            LOG.error("interrupted; inputs not finished have no result in %s, their finished views are kept: "
                      "rerun with --resume", args.out)
        return 130
    except (ZipMVSError, OSError) as err:
        LOG.error("%s", err)
        LOG.error("no result was written to %s", args.out)
        return 1


if __name__ == "__main__":
    sys.exit(main())
