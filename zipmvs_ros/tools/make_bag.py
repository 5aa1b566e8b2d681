"""``zipmvs-make-bag``: render a synthetic camera sequence (or a 7-Scenes block) as a rosbag2 MCAP bag.

Example::

    zipmvs-make-bag bags/space_flyaround --family space --motion orbit --frames 30 --hz 5 \\
        --size 256x320 --seed 1
    zipmvs-make-bag out/sevenscenes_heldback --sevenscenes ../shared/data/sevenscenes_seq --hz 10

``--sevenscenes DIR`` writes the sequence's held-back block (the last 20 %, the frames zipmvs-train
validates on; ``--positions A:B`` for another block) instead of rendering: the real images with
their colour intrinsics and tracked poses, no GT depth and no depth range in the bag info (the
node must find the range itself); the info records ``sevenscenes_root`` and the ``positions``, so
``zipmvs-bench-node --gt`` can score each map against the folder's GT depth. ``--size`` resizes
(default: 480x640 as recorded); ``--frames``, ``--family``, ``--seed`` and ``--motion`` do not apply.

Topics (header.frame_id "camera_optical_frame" unless told otherwise):

* ``/camera/image_raw``   sensor_msgs/Image rgb8, or with ``--compressed [jpeg|png]``
  ``/camera/image_raw/compressed`` sensor_msgs/CompressedImage (as image_transport records it)
* ``/camera/camera_info`` sensor_msgs/CameraInfo (plumb_bob, zero distortion)
* ``/camera/pose``        geometry_msgs/PoseStamped (``--pose-type`` PoseWithCovarianceStamped or
  Odometry), world_T_camera-optical, or world_T_body with ``--body-T-camera``, frame_id "world"
* ``/camera/depth_gt``    sensor_msgs/Image 32FC1 metres, NaN invalid
* ``/zipmvs/info``        std_msgs/String JSON (latched): depth_min, depth_max, generator settings,
  also in metadata.yaml ``custom_data`` (see :mod:`zipmvs_ros.data.bags`).

Frame ``i`` is stamped ``start + i / hz`` seconds; header stamps equal the bag's log times.
"""
from __future__ import annotations

import argparse
import logging
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from zipmvs_ros.core.frame import Frame
from zipmvs_ros.data.bags import POSE_TYPES, write_sequence
from zipmvs_ros.errors import ZipMVSError

LOG = logging.getLogger(__name__)

FAMILIES = ("space", "ground")
MOTIONS = ("orbit", "forward", "sideways")
DEFAULT_MOTION = {"space": "orbit", "ground": "forward"}


def parse_size(text: str) -> tuple[int, int]:
    """"HxW" (e.g. "256x320") -> (H, W)."""
    parts = text.lower().split("x")
    try:
        h, w = (int(p) for p in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"size must be HEIGHTxWIDTH like 256x320, got {text!r}") from None
    if h < 8 or w < 8:
        raise argparse.ArgumentTypeError(f"size must be at least 8x8, got {text!r}")
    return h, w


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of zipmvs-make-bag."""
    p = argparse.ArgumentParser(prog="zipmvs-make-bag", description=__doc__.split("\n\n")[0])
    p.add_argument("out", type=Path, help="bag directory to create")
    p.add_argument("--family", choices=FAMILIES, default="space", help="scene family (default space)")
    p.add_argument("--frames", type=int, default=30, help="number of frames (default 30)")
    p.add_argument("--hz", type=float, default=5.0, help="frame rate of the stamps (default 5)")
    p.add_argument("--size", type=parse_size, default=None,
                   help="HxW (default 256x320; with --sevenscenes the recorded 480x640)")
    p.add_argument("--seed", type=int, default=0, help="scene seed (default 0)")
    p.add_argument("--motion", choices=MOTIONS, default=None,
                   help="camera motion (default: orbit for space, forward for ground)")
    p.add_argument("--start-sec", type=float, default=1_700_000_000.0,
                   help="stamp of the first frame in seconds since the epoch (default 1.7e9)")
    p.add_argument("--frame-id", default="camera_optical_frame", help="header.frame_id of camera topics")
    p.add_argument("--no-depth", action="store_true", help="omit /camera/depth_gt")
    p.add_argument("--compress", action="store_true", help="zstd-compress the MCAP chunks")
    p.add_argument("--compressed", nargs="?", const="jpeg", default=None, choices=("jpeg", "png"),
                   help="write images as sensor_msgs/CompressedImage on /camera/image_raw/compressed "
                        "(default format jpeg)")
    p.add_argument("--pose-type", choices=POSE_TYPES, default="PoseStamped", help="pose message type")
    p.add_argument("--body-T-camera", type=float, nargs=7, default=None, metavar=("X", "Y", "Z", "QX", "QY", "QZ", "QW"),
                   help="camera optical frame in the body frame: the pose topic then carries world_T_body")
    p.add_argument("--sevenscenes", type=Path, default=None, metavar="DIR",
                   help="write this 7-Scenes sequence's held-back block instead of rendering a scene")
    p.add_argument("--positions", default=None, metavar="A:B",
                   help="with --sevenscenes: positions A..B-1 of the sorted frames (default: the held-back block)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing bag directory")
    return p


def main(argv: list[str] | None = None) -> int:
    """Render, write the bag, print a one-line summary. Returns the exit status."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    if args.frames < 2:
        print("error: --frames must be at least 2", file=sys.stderr)
        return 2
    if not args.hz > 0:
        print("error: --hz must be positive", file=sys.stderr)
        return 2
    if args.sevenscenes is not None:
        return _sevenscenes_bag(args)
    args.size = args.size or (256, 320)
    motion = args.motion or DEFAULT_MOTION[args.family]
    try:
        from zipmvs_ros.data.synthetic import render_sequence
    except ImportError as err:
        print(f"error: the synthetic scene generator is not available ({err})", file=sys.stderr)
        return 2
    from zipmvs_ros.core.poses import extrinsic_from_params

    try:
        frames, depth_min, depth_max = render_sequence(
            seed=args.seed, family=args.family, n_frames=args.frames, hw=args.size, motion=motion)
        start_ns = int(round(args.start_sec * 1e9))
        for i, frame in enumerate(frames):
            frame.stamp_ns = start_ns + int(round(i * 1e9 / args.hz))
            frame.frame_id = args.frame_id
            if args.no_depth:
                frame.depth_gt = None
        info = {
            "depth_min": float(depth_min), "depth_max": float(depth_max), "family": args.family,
            "motion": motion, "seed": args.seed, "frames": len(frames), "hz": args.hz,
            "size": list(args.size), "generator": "zipmvs-make-bag",
            "image_format": args.compressed or "raw", "pose_type": args.pose_type,
        }
        body_T_cam = None
        if args.body_T_camera is not None:
            body_T_cam = extrinsic_from_params(args.body_T_camera[:3], args.body_T_camera[3:])
            info["body_T_camera"] = list(args.body_T_camera)
        out, size_mb = _write(args, frames, info, body_T_cam)
    except ZipMVSError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"wrote {out}: {len(frames)} frames {args.size[0]}x{args.size[1]} at {args.hz:g} Hz, "
          f"depth {depth_min:.3f}..{depth_max:.3f}, {size_mb:.1f} MB")
    return 0


def _write(args: argparse.Namespace, frames: Sequence[Frame], info: dict[str, Any],
           body_T_cam: np.ndarray | None = None) -> tuple[Path, float]:
    """Write ``frames`` as the bag ``args.out`` with the flags' image format, pose type and
    compression; the bag folder and its size in MB."""
    out = write_sequence(args.out, frames, info, overwrite=args.overwrite, compress=args.compress,
                         image_format=args.compressed or "raw", pose_type=args.pose_type, body_T_cam=body_T_cam)
    return out, sum(f.stat().st_size for f in out.iterdir()) / 1e6


def _parse_positions(text: str | None, n_frames: int) -> list[int] | None:
    if text is None:
        return None
    try:
        a, b = (int(x) for x in text.split(":"))
    except ValueError:
        raise ZipMVSError(f"--positions must be A:B (two integers), got {text!r}") from None
    if not 0 <= a < b <= n_frames:
        raise ZipMVSError(f"--positions {text}: need 0 <= A < B <= {n_frames} (frames in the sequence)")
    return list(range(a, b))


def _sevenscenes_bag(args: argparse.Namespace) -> int:
    """Write a block of a 7-Scenes sequence as a camera stream (see the module docstring)."""
    from zipmvs_ros.data.sevenscenes import heldback_positions, open_sequence, stream_frames

    try:
        seq = open_sequence(args.sevenscenes)
        positions = _parse_positions(args.positions, len(seq.numbers)) or heldback_positions(seq)
        frames = stream_frames(seq, positions, args.hz, int(round(args.start_sec * 1e9)), args.size, args.frame_id)
        info = {"generator": "zipmvs-make-bag --sevenscenes", "sevenscenes_root": str(seq.root.resolve()),
                "sequence": seq.name, "positions": positions, "frame_numbers": [seq.numbers[p] for p in positions],
                "frames": len(frames), "hz": args.hz, "size": list(frames[0].hw),
                "image_format": args.compressed or "raw", "pose_type": args.pose_type}
        out, size_mb = _write(args, frames, info)
    except ZipMVSError as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    print(f"wrote {out}: {len(frames)} frames of {seq.name} (positions {positions[0]}..{positions[-1]}) "
          f"{frames[0].hw[0]}x{frames[0].hw[1]} at {args.hz:g} Hz, no depth, {size_mb:.1f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
