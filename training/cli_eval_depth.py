"""``vo-eval-depth``: single-image depth metrics of a checkpoint or ONNX model, beside a constant depth's.

    vo-eval-depth --model runs/hybrid/checkpoints/step_00100000.pt --kitti-object ../shared/data/kitti_object
    vo-eval-depth --model model.onnx --eigen-split eigen_test_files.txt --raw-root /data/kitti_raw
    vo-eval-depth --model model.onnx --list pairs.txt --protocol make3d     # lines: IMAGE DEPTH.png
    vo-eval-depth --model model.onnx --odometry ~/.cache/ddvo-vo/synthetic --seq 01 --every 10
    vo-eval-depth --model model.onnx --odometry ../shared/data/kitti --seq 06 --camera 0 --reference stereo --every 5

Every figure comes with the figure of a constant depth under the same protocol (same pixels, same
per-image median scaling, so the constant becomes each image's median reference depth): a model
that does not beat it has learnt no depth. Protocols: eigen (Garg crop, 1e-3..80 m; for LiDAR and
rendered depth), dense (whole image, 1..80 m; for SGBM stereo, which covers the whole image),
make3d (central crop, < 70 m). The default, auto, is dense with --reference stereo and eigen
otherwise (docs/evaluation.md, "Depth").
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
        evaluate_with_baseline,
        kitti_object_samples,
        list_file_samples,
        odometry_samples,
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
    src.add_argument("--odometry", type=Path, help="KITTI odometry root (sequences/NN/); needs --seq")
    parser.add_argument("--raw-root", type=Path, help="KITTI raw root for --eigen-split (images, velodyne_points, calib)")
    parser.add_argument("--seq", help="sequence id for --odometry, e.g. 01")
    parser.add_argument("--camera", type=int, default=2, help="camera of --odometry (default 2; 0 for grey KITTI)")
    parser.add_argument("--reference", choices=("gt", "stereo"), default="gt",
                        help="reference depth for --odometry: gt = depth_N/ PNGs, stereo = SGBM on the stereo pair")
    parser.add_argument("--every", type=int, default=1, help="evaluate every N-th frame of --odometry (default 1)")
    parser.add_argument("--protocol", choices=("auto", "eigen", "dense", "make3d"), default="auto",
                        help="eigen: Garg crop, 1e-3..80 m; dense: whole image, 1..80 m; make3d: central crop, "
                             "< 70 m (all median-scaled per image); auto (default): dense with --reference stereo, "
                             "else eigen")
    parser.add_argument("--grey", action="store_true",
                        help="convert every image to grey (three equal channels, as vo-run feeds a grey camera) "
                             "before predicting: the colour model's figure on grey input")
    parser.add_argument("--device", default="cpu", help="torch device for checkpoints (cpu, cuda)")
    parser.add_argument("--out", type=Path, help="write the mean and per-image metrics as JSON")
    args = parser.parse_args(argv)
    if args.eigen_split and not args.raw_root:
        raise ConfigError("--eigen-split needs --raw-root")
    if args.odometry and not args.seq:
        raise ConfigError("--odometry needs --seq (e.g. --seq 01)")
    if args.list:
        samples = list_file_samples(args.list)
    elif args.kitti_object:
        samples = kitti_object_samples(args.kitti_object)
    elif args.odometry:
        samples = odometry_samples(args.odometry, args.seq, camera=args.camera, reference=args.reference,
                                   every=args.every)
    else:
        samples = eigen_raw_samples(args.eigen_split, args.raw_root)
    protocol = args.protocol
    if protocol == "auto":
        protocol = "dense" if args.odometry and args.reference == "stereo" else "eigen"
    predict = load_predictor(args.model, args.device)
    if args.grey:
        import cv2
        import numpy as np

        from vo.data.images import to_rgb

        colour_predict = predict

        def predict(image: np.ndarray) -> np.ndarray:
            return colour_predict(to_rgb(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)))
    result = evaluate_with_baseline(tqdm(samples, desc="eval", unit="image"), predict, protocol=protocol)
    reference = f", {args.reference} reference depth" if args.odometry else ""
    grey = ", grey input" if args.grey else ""
    print(f"{protocol} protocol{reference}{grey}, {result.count} images, per-image median scaling "
          "(constant: a constant depth on the same pixels):")
    print(result.format_table())
    if args.out:
        doc = {"protocol": protocol, "model": str(args.model), "alignment": "per-image median scaling", "grey": args.grey,
               **({"reference": args.reference, "sequence": args.seq, "every": args.every} if args.odometry else {}),
               "mean": result.mean.to_dict(), "constant": result.constant.to_dict(),
               "per_image": [None if p is None else p[0].to_dict() for p in result.per_image],
               "per_image_constant": [None if p is None else p[1].to_dict() for p in result.per_image]}
        atomic_write_text(args.out, json.dumps(doc, indent=2))
    return 0
