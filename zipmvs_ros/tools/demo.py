"""``zipmvs-demo`` (``make demo``): reconstruct the shipped space fly-around bag with the shipped weights.

Runs ``zipmvs-reconstruct bags/space_flyaround --out out/demo`` at the bag's native 256x320 with
5 views per depth map (reference + 4 sources) for all 30 frames; black sky pixels are not fused
(``--min-intensity 10``). Then it scores the fused cloud against the bag's ground-truth depth
(:mod:`zipmvs_ros.tools.cloud_eval`), renders a picture of it, and prints where the results are
and a one-line summary. An earlier demo result in the same directory is replaced.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

import zipmvs_ros
from zipmvs_ros.errors import ZipMVSError
from zipmvs_ros.tools import reconstruct

LOG = logging.getLogger("zipmvs.demo")


def default_bag() -> Path:
    """bags/space_flyaround of the source checkout this package runs from."""
    return Path(zipmvs_ros.__file__).resolve().parents[1] / "bags" / "space_flyaround"


def build_parser() -> argparse.ArgumentParser:
    """Command-line interface of zipmvs-demo."""
    p = argparse.ArgumentParser(prog="zipmvs-demo", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--out", type=Path, default=Path("out/demo"), help="output directory")
    p.add_argument("--bag", type=Path, default=None, help="input bag (default: the checkout's bags/space_flyaround)")
    p.add_argument("--height", type=int, default=256, help="inference height")
    p.add_argument("--width", type=int, default=320, help="inference width")
    p.add_argument("--num-views", type=int, default=5, help="images per depth map")
    p.add_argument("--min-intensity", type=int, default=10, help="do not fuse darker pixels (black sky)")
    p.add_argument("--conf-threshold", type=float, default=0.3, help="fuse pixels with confidence above this")
    p.add_argument("--min-consistent", type=int, default=3, help="fuse pixels consistent with at least this many views")
    p.add_argument("--device", default="cpu", help="torch device")
    p.add_argument("--threads", type=int, default=None, help="CPU threads of torch (default: torch's)")
    p.add_argument("--no-eval", action="store_true", help="skip the comparison with ground truth")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def evaluate_and_render(out: Path, bag: Path) -> dict | None:
    """Score out/fused.ply against the bag's GT depth (evaluation.json) and draw cloud.png."""
    from zipmvs_ros.core.preview import save_png
    from zipmvs_ros.data.inputs import load_input
    from zipmvs_ros.data.ply import read_ply
    from zipmvs_ros.tools.cloud_eval import evaluate_cloud, gt_cloud, overview_camera, render_cloud

    summary = json.loads((out / "summary.json").read_text())
    ids = {v["id"] for v in summary["views"]}
    refs = [f for f in load_input(bag).frames if f.name in ids]
    cloud = read_ply(out / "fused.ply")
    if cloud.xyz.shape[0] == 0:
        LOG.warning("the fused cloud is empty; nothing to evaluate or render")
        return None
    hw = (480, 640)
    K, pose = overview_camera(cloud.xyz, [f.world_T_cam for f in refs], hw)
    save_png(out / "cloud.png", render_cloud(cloud.xyz, cloud.rgb, K, pose, hw, normals=cloud.normals))
    if not all(f.depth_gt is not None for f in refs):
        return None
    metrics = evaluate_cloud(cloud.xyz, gt_cloud(refs)[0]).to_dict()
    (out / "evaluation.json").write_text(json.dumps(metrics, indent=1) + "\n")
    return metrics


def main(argv: list[str] | None = None) -> int:
    """Run the demo. Returns the exit status."""
    args = build_parser().parse_args(argv)
    bag = default_bag() if args.bag is None else args.bag
    if not bag.exists():
        print(f"error: demo bag {bag} not found; run from a source checkout or pass --bag", file=sys.stderr)
        return 1
    for stale in ("cloud.png", "evaluation.json"):  # written after the reconstruction; never mix runs
        (args.out / stale).unlink(missing_ok=True)
    rc = reconstruct.main([
        str(bag), "--out", str(args.out), "--overwrite", "--height", str(args.height), "--width", str(args.width),
        "--num-views", str(args.num_views), "--min-intensity", str(args.min_intensity), "--device", args.device,
        "--conf-threshold", str(args.conf_threshold), "--min-consistent", str(args.min_consistent),
        *(["--no-progress"] if args.no_progress else []),
        *(["--threads", str(args.threads)] if args.threads is not None else []),
    ])
    if rc != 0:
        return rc
    summary = json.loads((args.out / "summary.json").read_text())
    metrics = None
    if not args.no_eval:
        try:
            metrics = evaluate_and_render(args.out, bag)
        except (ZipMVSError, OSError) as err:
            LOG.warning("evaluation skipped: %s", err)
    print(f"\ndemo results in {args.out}/: fused.ply (point cloud), depth/ confidence/ mask/ preview/ (per view), "
          f"result.mcap (open in Foxglove), summary.json" + (", cloud.png, evaluation.json" if metrics else ""))
    line = f"{bag.name}: {reconstruct.summary_line(summary)}"
    if metrics:
        rel = metrics["relative"]
        line += (f"; vs GT: accuracy {metrics['accuracy_mean']:.3g} m, completeness "
                 f"{metrics['completeness_mean']:.3g} m ({100 * rel['overall']:.2f}% of scene size)")
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
