"""``vo-run``: direct visual odometry on predicted (or ground-truth, or stereo) depth.

Examples::

    vo-run --dataset synthetic --seq 00 --out outputs/demo
    vo-run --seq 09 --root $KITTI_ROOT --depth stereo --rerun save --out outputs/09
    vo-run --video clip.mp4 --calib clip.txt --depth model --rerun live
    vo-run --seq 06 --camera 0 --depth stereo graph.enabled=false tracking.dvo.levels=4
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from vo.config import load_config
from vo.depth import DEPTH_CHOICES
from vo.pipeline import DATASETS, RunRequest, run_to_folder
from vo.run_config import RERUN_MODES, RunConfig


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vo-run",
        description="Track a camera with direct visual odometry on a depth source, smooth the trajectory "
        "with a pose graph, write it (KITTI and TUM) with run.json, and evaluate it when ground truth exists.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Config keys (see vo/configs/default.yaml) can follow as key=value, e.g. graph.enabled=false.",
    )
    parser.add_argument("--dataset", choices=DATASETS[:2], default="kitti",
                        help="kitti: a KITTI odometry root; synthetic: render sequence --seq on first use "
                        "(cached, no download). Default: kitti")
    parser.add_argument("--seq", help="sequence id, e.g. 09")
    parser.add_argument("--root", type=Path, default=None,
                        help="KITTI odometry root holding sequences/ and poses/ (default $KITTI_ROOT); "
                        "with --dataset synthetic, the cache folder (default ~/.cache/ddvo-vo/synthetic)")
    parser.add_argument("--camera", type=int, choices=(0, 1, 2, 3), default=2,
                        help="KITTI camera: 0/1 grey left/right, 2/3 colour left/right (default 2)")
    parser.add_argument("--video", type=Path, help="run on a video file or an image folder instead (needs --calib)")
    parser.add_argument("--calib", type=Path, help="for --video: a file with one line 'fx fy cx cy' (pixels)")
    parser.add_argument("--depth", metavar="{" + ",".join(DEPTH_CHOICES) + ",PATH.onnx}",
                        help="depth source: model (the shipped network), gt (depth_N/ ground truth), stereo "
                        "(SGBM on the stereo pair) or an ONNX model file. Default: gt on synthetic, model elsewhere")
    parser.add_argument("--out", type=Path, help="output folder (default outputs/<dataset>_<seq>)")
    parser.add_argument("--rerun", choices=RERUN_MODES, help="Rerun view: off, save (an .rrd file) or live (a viewer)")
    parser.add_argument("--rerun-file", type=Path, help="where --rerun save writes (default OUT/NN.rrd)")
    parser.add_argument("--rerun-url", help="with --rerun live: connect to this viewer (gRPC URL) instead of spawning one")
    parser.add_argument("--max-frames", type=int, help="process at most N frames")
    parser.add_argument("--synthetic-frames", type=int, default=200,
                        help="with --dataset synthetic: frames rendered on first use (default 200)")
    parser.add_argument("--config", type=Path, help="YAML config file over the defaults (vo/configs/default.yaml)")
    parser.add_argument("--camera-height", type=float, metavar="M",
                        help="camera height above the ground in metres: fixes the metric scale from the ground plane")
    parser.add_argument("--threads", type=int, help="CPU threads for OpenCV and onnxruntime (default: library choice)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides, applied last")
    return parser


def _flag_overrides(args: argparse.Namespace) -> list[str]:
    """Options that are shortcuts for config keys, as overrides (they win over the config file)."""
    pairs = {
        "depth.source": args.depth,
        "rerun.mode": args.rerun,
        "rerun.url": args.rerun_url,
        "max_frames": args.max_frames,
        "tracking.camera_height": args.camera_height,
        "threads": args.threads,
    }
    # JSON-quoted so that YAML keeps strings such as "off" or a path as they are
    return [f"{key}={json.dumps(value)}" for key, value in pairs.items() if value is not None]


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    config = load_config(RunConfig, args.config, [*args.overrides, *_flag_overrides(args)])
    dataset = "video" if args.video is not None else args.dataset
    root = args.root
    if root is None and dataset == "kitti" and os.environ.get("KITTI_ROOT"):
        root = Path(os.environ["KITTI_ROOT"])
    name = args.video.stem if args.video is not None else args.seq
    request = RunRequest(
        dataset=dataset, seq=args.seq, root=root, camera=args.camera, video=args.video, calib=args.calib,
        out=args.out or Path("outputs") / f"{dataset}_{name}", rerun_file=args.rerun_file,
        synthetic_frames=args.synthetic_frames, progress=not args.no_progress,
    )
    summary = run_to_folder(request, config)
    result = summary.result
    stages = ", ".join(f"{k} {v:.1f}s" for k, v in summary.run_info["timings_s"].items())
    state = " (interrupted: partial run)" if result.interrupted else " (stopped by a failure: partial run)" \
        if result.failure is not None else ""
    failed = summary.run_info["num_failed_frames"]
    rest = summary.run_info["num_tracked_from_rest"]
    outliers = summary.run_info["num_unit_outliers"]
    deferred = (f", {outliers} with their depth's unit off (kept from becoming keyframes, or rescaled)"
                if outliers else "")
    print(f"{len(result.frames)} frames at {result.fps:.1f} frames/s{state}; {failed} not tracked by DVO "
          f"({rest} more tracked from rest), {len(result.dropped_frames)} dropped{deferred}; {stages}")
    if summary.evaluation is not None:
        print(summary.evaluation.format_table())
    print(f"wrote {summary.out}")
    if result.failure is not None:
        print(f"error: {result.failure.message()} (what was tracked is in {summary.out})", file=sys.stderr)
        return 1
    if result.interrupted:
        return 143 if result.stopped_by == "SIGTERM" else 130  # 128 + the signal, as a shell reports it
    return 0
