"""``vo-eval-depth``: single-image depth metrics of a checkpoint or ONNX model (Eigen or Make3D protocol).

    vo-eval-depth --model runs/hybrid/checkpoints/step_00100000.pt --kitti-object ../shared/data/kitti_object
    vo-eval-depth --model model.onnx --eigen-split eigen_test_files.txt --raw-root /data/kitti_raw
    vo-eval-depth --model model.onnx --list pairs.txt --protocol make3d     # lines: IMAGE DEPTH.png
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from vo.errors import ConfigError


def main(argv: list[str] | None = None) -> int:
    from tqdm import tqdm

    from training.depth_eval import (
        eigen_raw_samples,
        evaluate_predictor,
        kitti_object_samples,
        list_file_samples,
    )
    from training.depth_predict import load_predictor
    from vo.trajectory_io import atomic_write_text

    parser = argparse.ArgumentParser(prog="vo-eval-depth", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("--model", type=Path, required=True, help="training checkpoint (.pt) or exported model (.onnx)")
    src = parser.add_mutually_exclusive_group(required=True)
    src.add_argument("--list", type=Path, help="list file: 'IMAGE DEPTH.png' or 'IMAGE SCAN.bin CALIB.txt' per line")
    src.add_argument("--kitti-object", type=Path, help="KITTI object layout (image_2/, velodyne/, calib/): LiDAR ground truth")
    src.add_argument("--eigen-split", type=Path, help="Eigen test list (date/drive frame side); needs --raw-root")
    parser.add_argument("--raw-root", type=Path, help="KITTI raw root for --eigen-split (images, velodyne_points, calib)")
    parser.add_argument("--protocol", choices=("eigen", "make3d"), default="eigen",
                        help="eigen: Garg crop, 1e-3..80 m; make3d: central crop, < 70 m (both median-scaled)")
    parser.add_argument("--device", default="cpu", help="torch device for checkpoints (cpu, cuda)")
    parser.add_argument("--out", type=Path, help="write the mean and per-image metrics as JSON")
    args = parser.parse_args(argv)
    if args.eigen_split and not args.raw_root:
        raise ConfigError("--eigen-split needs --raw-root")
    if args.list:
        samples = list_file_samples(args.list)
    elif args.kitti_object:
        samples = kitti_object_samples(args.kitti_object)
    else:
        samples = eigen_raw_samples(args.eigen_split, args.raw_root)
    predict = load_predictor(args.model, args.device)
    mean, per_image = evaluate_predictor(tqdm(samples, desc="eval", unit="image"), predict, protocol=args.protocol)
    print(f"{args.protocol} protocol, {sum(m is not None for m in per_image)} images:")
    print(mean.format_table())
    if args.out:
        doc = {"protocol": args.protocol, "model": str(args.model), "mean": mean.to_dict(),
               "per_image": [None if m is None else m.to_dict() for m in per_image]}
        atomic_write_text(args.out, json.dumps(doc, indent=2))
    return 0
