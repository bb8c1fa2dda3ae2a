"""``vo-adapt``: fine-tune the depth model on your own frames (self-supervised, on a CPU), then export it.

    vo-adapt my_drive.mp4 --calib 718.9 718.9 607.2 185.2 --out my_drive.onnx
    vo-adapt ../shared/data/video/kitti_raw_2011_09_26_91f --out boulevard.onnx      # calib.txt beside the frames
    vo-adapt --root $KITTI_ROOT --seq 06 --camera 0 --out kitti06.onnx --minutes 30
    vo-run --root $KITTI_ROOT --seq 06 --camera 0 --depth kitti06.onnx                 # use it

Trains the shipped Depth-CNN (or --model) with the paper's self-supervised loss (photometric
reconstruction of each frame from its neighbours, SSIM + L1, edge-aware smoothness, eq. 7
normalisation) on the given frames, with DDVO giving the poses, for at most --steps steps and
--minutes minutes, with a progress bar. Checkpoints go to a work folder (default: OUT without
.onnx, plus .adapt/), written atomically: after a kill or when the time is up, run the same
command again and it continues where it stopped (--steps may be raised). Then the model is
exported to OUT with the export's parity check (onnxruntime against torch, tolerance 1e-4, on
random and on your frames), and the photometric loss on up to 64 of your triplets is printed
before and after. Adapting to the frames you then evaluate on is transductive: say so when
reporting such figures. Extra key=value arguments override the training config (vo-train's keys,
e.g. augment.enabled=true data.height=128 data.width=416).
"""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from vo.errors import ConfigError


def _calib(values: list[str]) -> Path | tuple[float, float, float, float]:
    if len(values) == 1:
        return Path(values[0])
    if len(values) == 4:
        try:
            fx, fy, cx, cy = (float(v) for v in values)
        except ValueError:
            raise ConfigError(f"--calib {' '.join(values)}: expected four numbers fx fy cx cy") from None
        return fx, fy, cx, cy
    raise ConfigError(f"--calib takes a file or four numbers fx fy cx cy, got {len(values)} values")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vo-adapt", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("video", nargs="?", type=Path,
                        help="a video file or a folder of images (sorted by name); or use --root and --seq")
    parser.add_argument("--calib", nargs="+", metavar="V",
                        help="intrinsics of the video at its native size: a file with one line 'fx fy cx cy' "
                             "(as vo-run --calib) or the four numbers; default: calib.txt in the image folder, "
                             "or VIDEO.txt beside a video file")
    parser.add_argument("--root", type=Path, help="a KITTI odometry root (sequences/NN/), instead of a video")
    parser.add_argument("--seq", help="the KITTI sequence, e.g. 06 (intrinsics from its calib.txt)")
    parser.add_argument("--camera", type=int, choices=(0, 1, 2, 3), default=2,
                        help="KITTI camera: 0/1 grey, 2/3 colour (default 2)")
    parser.add_argument("--out", type=Path, required=True, help="the adapted model to write (an .onnx file)")
    parser.add_argument("--model", type=Path,
                        help="model to start from: an ONNX file written by vo-export or a vo-train checkpoint "
                             "(default: the shipped vo/models/depth.onnx)")
    parser.add_argument("--work", type=Path, help="work folder (checkpoints, logs, prepared frames); default OUT.adapt/")
    parser.add_argument("--steps", type=int, default=1000, help="training steps in all (default 1000)")
    parser.add_argument("--minutes", type=float, default=10.0,
                        help="training time of this invocation; rerun to continue (default 10; 0 = no limit)")
    parser.add_argument("--every", type=int, default=1, help="use every N-th frame (default 1; e.g. 3 for 30 fps video)")
    parser.add_argument("--max-frames", type=int, default=2000, help="use at most this many frames (default 2000)")
    parser.add_argument("--batch-size", type=int, default=4, help="triplets per step (default 4)")
    parser.add_argument("--lr", type=float, default=1e-4, help="Adam learning rate (default 1e-4, the paper's)")
    parser.add_argument("--checkpoint-every", type=int, default=25, help="steps between checkpoints (default 25)")
    parser.add_argument("--threads", type=int, default=0, help="torch CPU threads (default: torch's choice)")
    parser.add_argument("--restart", action="store_true", help="discard the work folder and start again")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="training config overrides")
    return parser


def main(argv: list[str] | None = None) -> int:
    from training.adapt import AdaptRequest, run_adapt

    args = build_parser().parse_intermixed_args(argv)
    if args.video is not None and "=" in args.video.name and not args.video.exists():
        args.overrides.insert(0, str(args.video))  # with --root/--seq the first key=value lands here
        args.video = None
    if args.video is not None and (args.root is not None or args.seq is not None):
        raise ConfigError("give either a video / image folder or --root and --seq, not both")
    if args.video is None and args.calib:
        raise ConfigError("--calib is for a video or image folder; a KITTI sequence has its calib.txt")
    if args.checkpoint_every < 1:
        raise ConfigError("--checkpoint-every must be at least 1")
    request = AdaptRequest(
        out=args.out, video=args.video, calib=_calib(args.calib) if args.calib else None, root=args.root,
        seq=args.seq, camera=args.camera, model=args.model, work=args.work, steps=args.steps, minutes=args.minutes,
        every=args.every, max_frames=args.max_frames, batch_size=args.batch_size, lr=args.lr,
        checkpoint_every=args.checkpoint_every, threads=args.threads, overrides=tuple(args.overrides),
        restart=args.restart, progress=not args.no_progress,
    )
    logging.getLogger("training.adapt").setLevel(logging.INFO)
    result = run_adapt(request)
    resumed = f", resumed from step {result.start_step}" if result.start_step else ""
    print(f"{result.frames} moving frames, {result.triplets} triplets; trained to step {result.steps} of "
          f"{result.target_steps}{resumed}")
    if result.time_limited or result.stopped_by:
        why = result.stopped_by or "--minutes"
        print(f"stopped by {why}; run the same command again to continue to step {result.target_steps}")
    print(f"photometric loss on {min(result.triplets, 64)} of the triplets: {result.loss_before:.4f} before, "
          f"{result.loss_after:.4f} after")
    print(f"wrote {result.out} (parity checked):")
    for line in result.parity:
        print(f"  {line}")
    print(f"use it: vo-run ... --depth {result.out}   (work folder: {result.work})")
    return 0


if __name__ == "__main__":
    import sys

    from vo.cli.entry_points import _launch

    sys.exit(_launch("training.cli_adapt"))
