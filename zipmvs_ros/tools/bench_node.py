"""``zipmvs-bench-node``: replay a bag into zipmvs_node and measure latency, drops and memory.

Starts ``zipmvs_node`` and ``zipmvs-replay --loop`` as child processes and listens to the camera
image and the depth output in this process. Latency is the time from an image's arrival here to
the arrival of the depth map with the same stamp (both on this process's clock, so it includes
DDS transport both ways). The node's resident memory is read from /proc every few seconds; drops
come from the node's /diagnostics. When the bag has a ground-truth depth topic, each depth map is
compared with the GT of its stamp (nearest-resized): share of GT pixels within 2 % and 10 %, median
relative error. The node runs with the params file as it is (no depth range given: the shipped
``depth.mode: auto`` finds it); ``--recorded-range`` passes the bag's recorded range instead.
Example (the shipped bags are recorded at 5 Hz)::

    zipmvs-bench-node --bag bags/space_flyaround --duration 60 --json space.json

A real sequence with GT: ``--gt DIR`` on a bag from ``zipmvs-make-bag --sevenscenes DIR`` plays
the bag once (``--once``), waits for the node to finish its last inference, keeps every published
map and scores it against the frame's GT depth and against the offline network on the same
reference with the recorded range and the best sources (:mod:`zipmvs_ros.tools.node_gt`)::

    zipmvs-make-bag out/7s --sevenscenes ../shared/data/sevenscenes_seq --hz 10
    zipmvs-bench-node --bag out/7s --gt ../shared/data/sevenscenes_seq --rate 0.25 --json 7s.json

Children run with ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and, unless ROS_DOMAIN_ID is set, a
domain derived from this process id, so a benchmark never talks to the network.
"""
from __future__ import annotations

import argparse
import logging
import os
import signal
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from zipmvs_ros.errors import ZipMVSError
from zipmvs_ros.tools.cli_common import parse_size, setup_logging, strict_json
from zipmvs_ros.core.heap import retain_freed_memory

LOG = logging.getLogger("zipmvs.bench_node")
NS = "/zipmvs"
RSS_PERIOD_S = 5.0


@dataclass
class BenchReport:
    """What one benchmark run measured (times in seconds, memory in MB)."""

    bag: str
    duration_s: float
    rate: float
    inference_hw: str
    images_received: int = 0
    depth_received: int = 0
    latency_median_s: float = float("nan")
    latency_p90_s: float = float("nan")
    latency_max_s: float = float("nan")
    depth_share_of_images: float = float("nan")
    gt_maps: int = 0
    gt_within_2pct: float = float("nan")
    gt_within_10pct: float = float("nan")
    gt_median_rel_error: float = float("nan")
    node_diagnostics: dict[str, str] = field(default_factory=dict)
    rss_samples: list[tuple[float, float]] = field(default_factory=list)  # (t since start, MB)
    rss_first_quarter_mb: float = float("nan")
    rss_last_quarter_mb: float = float("nan")
    node_exit_status: int | None = None
    gt_summary: dict[str, float] = field(default_factory=dict)  # --gt: tools/node_gt.GTReport.summary
    gt_frames: list[dict[str, object]] = field(default_factory=list)  # --gt: one FrameScore per map


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zipmvs-bench-node", description=__doc__.split("\n\n")[0])
    repo = Path(__file__).resolve().parents[2]
    p.add_argument("--bag", type=Path, default=repo / "bags" / "space_flyaround", help="rosbag2 bag to loop")
    p.add_argument("--rate", type=float, default=1.0, help="replay speed factor (1.0: the recorded 5 Hz)")
    p.add_argument("--duration", type=float, default=120.0, help="seconds of replay to measure")
    p.add_argument("--inference-hw", type=parse_size, default=None, metavar="HxW",
                   help="fixed inference size (default: the planner's choice)")
    p.add_argument("--params-file", type=Path, default=repo / "config" / "zipmvs.yaml")
    p.add_argument("-p", "--param", action="append", default=[], metavar="NAME:=VALUE",
                   help="extra node parameter override (repeatable)")
    p.add_argument("--recorded-range", action="store_true",
                   help="pass the bag's recorded depth range (widened by --depth-margin) as depth.min/max")
    p.add_argument("--depth-margin", type=float, default=0.2, help="widening of --recorded-range (default 0.2)")
    p.add_argument("--gt-topic", default="/camera/depth_gt", help="ground-truth depth topic of the bag")
    p.add_argument("--gt", type=Path, default=None, metavar="DIR",
                   help="7-Scenes folder of a zipmvs-make-bag --sevenscenes bag: score every map against its "
                        "GT and the offline network (implies --once)")
    p.add_argument("--once", action="store_true",
                   help="play the bag once (not looped) and stop after the node's last inference")
    p.add_argument("--no-offline", action="store_true", help="with --gt: skip the offline network")
    p.add_argument("--offline-sources", choices=("both", "past"), default="both",
                   help="with --gt: the offline network's sources come from frames before and after the "
                        "reference (both) or only before it (past, what a live node can have)")
    p.add_argument("--offline-cache", type=Path, default=None, metavar="JSON",
                   help="with --gt: offline scores kept here between runs (same weights)")
    p.add_argument("--save-maps", type=Path, default=None, metavar="NPZ",
                   help="with --gt: also save every map (key: its stamp in ns) to rescore it later")
    p.add_argument("--drain-timeout", type=float, default=60.0,
                   help="--once: longest wait for the node's last inference after the bag ends (s)")
    p.add_argument("--json", type=Path, default=None, help="also write the report as JSON here")
    p.add_argument("--start-timeout", type=float, default=120.0, help="seconds to wait for the node")
    p.add_argument("--node-log-level", default=None, choices=("debug", "info", "warn", "error"),
                   help="the node's log level (debug: the sources and scores of every keyframe)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _rss_mb(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def _child_env() -> dict[str, str]:
    env = dict(os.environ)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("ROS_DOMAIN_ID", str(1 + os.getpid() % 100))
    fastdds = Path(__file__).resolve().parents[2] / "config" / "fastdds.xml"
    if fastdds.exists():
        env.setdefault("FASTRTPS_DEFAULT_PROFILES_FILE", str(fastdds))
    return env


def depth_range_overrides(bag: Path, margin: float) -> list[str]:
    """``-p depth.min/max`` from the bag's recorded depth range widened by ``margin`` ([] if absent)."""
    from zipmvs_ros.errors import BagError
    from zipmvs_ros.data.bags import read_sequence_info

    try:
        info = read_sequence_info(bag)
    except BagError:
        return []
    if "depth_min" not in info or "depth_max" not in info:
        return []
    lo, hi = float(info["depth_min"]) * (1.0 - margin), float(info["depth_max"]) * (1.0 + margin)
    return ["-p", f"depth.min:={lo:.6g}", "-p", f"depth.max:={hi:.6g}"]


def gt_agreement(depth_hw: np.ndarray, gt_HW: np.ndarray) -> tuple[float, float, float]:
    """(share within 2 %, share within 10 %, median relative error) of a depth map against GT.

    Args:
        depth_hw: (h, w) estimated z-depth, NaN invalid.
        gt_HW: (H, W) ground-truth z-depth, NaN / <= 0 invalid; nearest-resized to (h, w).
    """
    import cv2

    h, w = depth_hw.shape
    gt = cv2.resize(np.asarray(gt_HW, np.float32), (w, h), interpolation=cv2.INTER_NEAREST)
    valid = np.isfinite(gt) & (gt > 0)
    if not valid.any():
        return float("nan"), float("nan"), float("nan")
    d = np.where(np.isfinite(depth_hw), depth_hw, np.inf)[valid]
    rel = np.abs(d - gt[valid]) / gt[valid]
    return float(np.mean(rel <= 0.02)), float(np.mean(rel <= 0.10)), float(np.median(rel))


def _stop(proc: subprocess.Popen, timeout_s: float = 30.0) -> int | None:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)
    return proc.returncode


def run(args: argparse.Namespace) -> BenchReport:
    """Run the benchmark and return its report (children are always stopped)."""
    env = _child_env()
    os.environ.update({k: env[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID")})
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image

    from zipmvs_ros.ros.conversions import stamp_to_ns
    from zipmvs_ros.ros.images import image_to_depth

    hw = f"{args.inference_hw[0]}x{args.inference_hw[1]}" if args.inference_hw else "planner"
    report = BenchReport(str(args.bag), args.duration, args.rate, hw)
    node_cmd = [sys.executable, "-m", "zipmvs_ros.ros.node", "--ros-args", "-r", f"__ns:={NS}",
                "--params-file", str(args.params_file), "-r", "image:=/camera/image_raw",
                "-r", "camera_info:=/camera/camera_info", "-r", "pose:=/camera/pose"]
    if args.inference_hw:
        node_cmd += ["-p", f"model.inference_hw:=[{args.inference_hw[0]},{args.inference_hw[1]}]"]
    if args.recorded_range:
        node_cmd += depth_range_overrides(args.bag, args.depth_margin)
    for override in args.param:
        node_cmd += ["-p", override]
    if args.node_log_level:
        node_cmd += ["--log-level", f"{NS.strip('/').replace('/', '.')}.zipmvs_node:={args.node_log_level}"]
    LOG.info("ROS domain %s (localhost only); node: %s", env["ROS_DOMAIN_ID"], " ".join(node_cmd[3:]))

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    listener = rclpy.create_node("zipmvs_bench_listener", context=ctx)
    executor = SingleThreadedExecutor(context=ctx)
    executor.add_node(listener)
    image_arrival: dict[int, float] = {}
    latencies: list[float] = []
    diag: dict[str, str] = {}
    gt_by_stamp: dict[int, np.ndarray] = {}
    once = args.once or args.gt is not None
    maps: dict[int, np.ndarray] = {}  # --gt: every published map by stamp
    last_depth = [time.monotonic()]
    agreement: list[tuple[float, float, float]] = []

    def on_image(msg: Image) -> None:
        report.images_received += 1
        image_arrival[stamp_to_ns(msg.header.stamp)] = time.monotonic()
        if len(image_arrival) > 1000:  # bounded: a looping bag repeats stamps anyway
            image_arrival.pop(next(iter(image_arrival)))

    def on_depth(msg: Image) -> None:
        report.depth_received += 1
        last_depth[0] = time.monotonic()
        stamp = stamp_to_ns(msg.header.stamp)
        if args.gt is not None:
            maps[stamp] = image_to_depth(msg)
        t_img = image_arrival.get(stamp)
        if t_img is not None:
            latencies.append(time.monotonic() - t_img)
        gt = gt_by_stamp.get(stamp)
        if gt is not None:
            agreement.append(gt_agreement(image_to_depth(msg), gt))

    def on_gt(msg: Image) -> None:
        gt_by_stamp[stamp_to_ns(msg.header.stamp)] = image_to_depth(msg)
        if len(gt_by_stamp) > 100:  # bounded: a looping bag repeats stamps anyway
            gt_by_stamp.pop(next(iter(gt_by_stamp)))

    def on_diag(msg: DiagnosticArray) -> None:
        for st in msg.status:
            if st.name.startswith("zipmvs_node"):
                diag.clear()
                diag.update({kv.key: kv.value for kv in st.values})

    reliable = QoSProfile(depth=20, reliability=ReliabilityPolicy.RELIABLE)
    listener.create_subscription(Image, "/camera/image_raw", on_image, reliable)
    listener.create_subscription(Image, f"{NS}/depth", on_depth, reliable)
    listener.create_subscription(Image, args.gt_topic, on_gt, reliable)
    listener.create_subscription(DiagnosticArray, "/diagnostics", on_diag, QoSProfile(depth=20))

    node = subprocess.Popen(node_cmd, env=env)
    replay = None
    try:
        deadline = time.monotonic() + args.start_timeout
        while not diag and node.poll() is None and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.1)
        if not diag:
            raise RuntimeError(f"zipmvs_node did not come up within {args.start_timeout:g} s "
                               f"(exit status {node.poll()})")
        replay = subprocess.Popen([sys.executable, "-m", "zipmvs_ros.tools.replay", str(args.bag),
                                   *([] if once else ["--loop"]),
                                   "--rate", str(args.rate), "--wait-subscribers", "2", "--wait-timeout", "60"],
                                  env=env, stdout=subprocess.DEVNULL)
        while report.images_received == 0 and replay.poll() is None and time.monotonic() < deadline + 60:
            executor.spin_once(timeout_sec=0.1)
        t0 = time.monotonic()
        next_rss = t0
        while time.monotonic() - t0 < args.duration and node.poll() is None and replay.poll() is None:
            executor.spin_once(timeout_sec=0.05)
            now = time.monotonic()
            if now >= next_rss:
                report.rss_samples.append((round(now - t0, 1), round(_rss_mb(node.pid), 1)))
                next_rss += RSS_PERIOD_S
        if once:
            _drain(executor, node, diag, last_depth, args.drain_timeout)
        report.duration_s = round(time.monotonic() - t0, 1)
        end = time.monotonic() + 3.0
        while time.monotonic() < end:  # last diagnostics report
            executor.spin_once(timeout_sec=0.1)
    finally:
        if replay is not None:
            _stop(replay)
        report.node_exit_status = _stop(node)
        executor.shutdown()
        listener.destroy_node()
        rclpy.try_shutdown(context=ctx)
    if latencies:
        lat = np.asarray(latencies)
        report.latency_median_s = round(float(np.median(lat)), 3)
        report.latency_p90_s = round(float(np.percentile(lat, 90)), 3)
        report.latency_max_s = round(float(lat.max()), 3)
    if report.images_received:
        report.depth_share_of_images = round(report.depth_received / report.images_received, 3)
    if agreement:
        arr = np.asarray(agreement)
        report.gt_maps = len(agreement)
        report.gt_within_2pct, report.gt_within_10pct, report.gt_median_rel_error = (
            round(float(x), 3) for x in np.median(arr, axis=0))
    rss = [m for _, m in report.rss_samples if np.isfinite(m)]
    if len(rss) >= 4:
        q = len(rss) // 4
        report.rss_first_quarter_mb = round(float(np.median(rss[:q])), 1)
        report.rss_last_quarter_mb = round(float(np.median(rss[-q:])), 1)
    report.node_diagnostics = dict(diag)
    if args.gt is not None:
        from zipmvs_ros.tools.node_gt import format_gt_report, score_maps

        if args.save_maps is not None:
            np.savez_compressed(args.save_maps, **{str(k): v for k, v in maps.items()})
        n_views = _param_value(args, "views.n_views", 5)
        gt = score_maps(maps, args.bag, args.gt, offline=not args.no_offline, n_views=int(n_views),
                        cache=args.offline_cache, sources=args.offline_sources)
        report.gt_summary = gt.summary()
        report.gt_frames = [asdict(f) | {"meets_target": f.meets_target} for f in gt.frames]
        LOG.info("%s", format_gt_report(gt))
    return report


def _param_value(args: argparse.Namespace, name: str, default: float) -> float:
    """A numeric node parameter from the -p overrides (the params file's value is not read)."""
    for override in args.param:
        key, _, value = override.partition(":=")
        if key == name:
            return float(value)
    return default


def _drain(executor: object, node: subprocess.Popen, diag: dict[str, str], last_depth: list[float],
           timeout_s: float) -> None:
    """After a single pass: spin until the node reports no job pending or running (and 2 s passed
    without a map), the node exits, or ``timeout_s``."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end and node.poll() is None:
        executor.spin_once(timeout_sec=0.1)  # type: ignore[attr-defined]
        idle = diag.get("jobs_pending") == "0" and diag.get("worker_busy") == "False"
        if idle and time.monotonic() - last_depth[0] > 2.0:
            return
    LOG.warning("node still busy %.0f s after the bag ended", timeout_s)


def format_report(r: BenchReport) -> str:
    d = r.node_diagnostics
    keys = ("device", "inference_hw", "depth_range_m", "depth_range_source", "feature_ranges", "images", "keyframes",
            "jobs_submitted", "dropped_newest_wins", "depth_saturated", "confidence_collapsed", "silent_windows",
            "jobs_processed", "dropped_no_pose", "dropped_duplicate", "time_resets", "inference_median_s",
            "latency_median_s", "latency_p90_s", "max_rss_mb")
    lines = [
        f"bag {r.bag} at rate {r.rate:g} for {r.duration_s:g} s, inference {r.inference_hw}",
        f"images received {r.images_received}, depth maps received {r.depth_received} "
        f"(share {r.depth_share_of_images})",
        f"GT agreement over {r.gt_maps} maps (median): within 2 % {r.gt_within_2pct}, within 10 % "
        f"{r.gt_within_10pct}, median relative error {r.gt_median_rel_error}",
        f"latency image arrival -> depth arrival: median {r.latency_median_s} s, p90 {r.latency_p90_s} s, "
        f"max {r.latency_max_s} s",
        f"node RSS: first quarter {r.rss_first_quarter_mb} MB, last quarter {r.rss_last_quarter_mb} MB, "
        f"samples {r.rss_samples[:1]} ... {r.rss_samples[-1:]}",
        "node diagnostics: " + ", ".join(f"{k}={d[k]}" for k in keys if k in d),
        f"node exit status after SIGTERM: {r.node_exit_status}",
    ]
    if r.gt_summary:
        g = r.gt_summary
        lines.append(f"GT frames: {g['refs_covered']} of {g['frames_in_bag']} covered; node within 1/2/5 % "
                     f"{_pct(g, 'node')}, abs rel {g.get('node_abs_rel', float('nan')):.3f}; offline "
                     f"{_pct(g, 'offline')}, abs rel {g.get('offline_abs_rel', float('nan')):.3f}; "
                     f"meeting the target {g.get('meets_target', float('nan')):.0%}")
    return "\n".join(lines)


def _pct(summary: dict[str, float], who: str) -> str:
    return " / ".join(f"{100 * summary.get(f'{who}_{k}', float('nan')):.1f}"
                      for k in ("within_1pct", "within_2pct", "within_5pct"))


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    setup_logging(args.verbose)
    retain_freed_memory()  # forwards back to back reuse their freed pages (core/heap.py)
    if not args.duration > 0 or not args.rate > 0:
        print("zipmvs-bench-node: error: --duration and --rate must be > 0", file=sys.stderr)
        return 2
    try:
        report = run(args)
    except (RuntimeError, OSError, ZipMVSError) as err:
        print(f"zipmvs-bench-node: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("zipmvs-bench-node: interrupted", file=sys.stderr)
        return 1
    print(format_report(report))
    if args.json:
        args.json.write_text(strict_json(asdict(report)) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
