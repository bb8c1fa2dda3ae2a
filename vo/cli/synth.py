"""``vo-synth``: render a synthetic KITTI-format street sequence (odometry or raw layout)."""

from __future__ import annotations

import argparse
from pathlib import Path

from vo.data.synth.appearance import LOOKS
from vo.data.synth.writer import LAYOUTS, make_params, write_sequence
from vo.trajectory_io import read_trajectory


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vo-synth",
        description="Render a synthetic street sequence (stereo colour, ground-truth depth and poses) in the "
        "KITTI odometry layout (ROOT/sequences/NN, ROOT/poses/NN.txt) or the KITTI raw layout.",
    )
    p.add_argument("--out", required=True, type=Path, help="dataset root to write into (created if missing)")
    p.add_argument("--seq", required=True, help="sequence id, e.g. 03; every id is a different world")
    p.add_argument("--frames", type=int, default=None,
                   help="number of frames (default 200; with --poses, all the file's poses); a longer sequence "
                   "starts with the same frames, except where its path comes back near itself (a loop "
                   "keeps objects off every pass, so the first frames change too)")
    p.add_argument("--width", type=int, default=416, help="image width in pixels (default 416)")
    p.add_argument("--height", type=int, default=128, help="image height in pixels (default 128)")
    p.add_argument("--seed", type=int, default=0, help="extra seed mixed with the sequence id (default 0)")
    p.add_argument("--poses", type=Path, default=None,
                   help="drive the camera along this trajectory (KITTI or TUM file, camera to world); "
                   "the street is laid out around it, loops included (where it comes back to a place at "
                   "another height, each pass sees its own ground)")
    p.add_argument("--layout", choices=LAYOUTS, default="odometry",
                   help="odometry: ROOT/sequences/NN + ROOT/poses/NN.txt; raw: ROOT/DATE/DATE_drive_00NN_sync")
    p.add_argument("--exposure-changes", action="store_true", help="vary the exposure smoothly over time")
    p.add_argument("--moving-object", action="store_true", help="add a car driving ahead in the next lane")
    p.add_argument("--look", choices=LOOKS, default="classic",
                   help="classic: the one texture library, sun, sky and ideal camera of every world so far "
                   "(evaluation worlds); varied: textures, colours, sun, sky, white balance, gamma, vignetting, "
                   "blur and sensor noise drawn per world from its id and seed (training worlds that teach "
                   "geometry, not one look); the geometry and depth are the same for both")
    p.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    frames = args.frames
    if frames is None:
        frames = 200 if args.poses is None else len(read_trajectory(args.poses))
    params = make_params(
        args.seq, frames=frames, width=args.width, height=args.height, seed=args.seed, layout=args.layout,
        poses=args.poses, exposure_changes=args.exposure_changes, moving_object=args.moving_object, look=args.look,
    )
    target = write_sequence(args.out, params, progress=not args.no_progress)
    print(f"wrote {params.frames} frames ({params.width}x{params.height}) to {target}")
    return 0
