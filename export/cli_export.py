"""``vo-export``: a training checkpoint's Depth-CNN to one ONNX file, checked, with optional variants.

    vo-export runs/ddvo/checkpoints/step_00100000.pt --out vo/models/depth.onnx --int8 --fp16

Writes the finest-scale inverse depth network (dynamic batch, height and width; metadata per the
project's depth-model contract), then checks it: onnx.checker, and onnxruntime against torch on
random inputs at two sizes and on frames of --calib-frames (max abs difference under 1e-4, or under
twice torch's own float32 rounding error, measured against float64, where that is larger). With
--int8 / --fp16 it also writes MODEL.int8.onnx / MODEL.fp16.onnx beside it (int8 calibrated on
the first --calib-count frames) and reports each file's size, speed (--threads, batch 1, at the
training size) and depth change on the remaining frames (abs rel against the fp32 depth after
median scaling; against ground truth too when the frames have depth, e.g. ``synthetic``).
int8 stores weights as --int8-scheme says (default u8u8: the same exact integer arithmetic on
x86 CPUs with and without VNNI; u8s8 saturates on CPUs without VNNI). The variants' figures
depend on the CPU, so its line (model, AVX2, AVX-512, VNNI) heads them and goes into --json.
A failed check leaves any earlier file at --out untouched.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

#: Frames of the calibration source used for the real-image parity check.
PARITY_FRAMES = 4
#: Kept in step with export.quantize.INT8_SCHEMES (imported lazily there: onnx is a training extra).
INT8_SCHEME_CHOICES = ("u8u8", "u8s8-reduce-range", "u8s8")


def _width(text: str) -> float | None:
    if text == "auto":
        return None
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected 'auto' or a number, got {text!r}") from None
    if value <= 0:
        raise argparse.ArgumentTypeError(f"width multiplier must be positive, got {value}")
    return value


def variant_path(out: Path, precision: str) -> Path:
    """``model.onnx`` -> ``model.<precision>.onnx`` beside it."""
    return out.with_name(f"{out.stem}.{precision}{out.suffix or '.onnx'}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="vo-export", description=__doc__.splitlines()[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    parser.add_argument("checkpoint", type=Path, help="training checkpoint (.pt written by vo-train)")
    parser.add_argument("--out", type=Path, required=True, help="the ONNX file to write (e.g. model.onnx)")
    parser.add_argument("--width-mult", type=_width, default=None, metavar="auto|W",
                        help="Depth-CNN channel multiplier; 'auto' (default) takes the checkpoint's")
    parser.add_argument("--opset", type=int, default=17, help="ONNX opset, 17 or newer (default 17)")
    parser.add_argument("--int8", action="store_true", help="also write MODEL.int8.onnx (static int8 quantisation)")
    parser.add_argument("--fp16", action="store_true", help="also write MODEL.fp16.onnx (float16 weights and compute)")
    parser.add_argument("--calib-frames", default="synthetic", metavar="DIR|synthetic",
                        help="frames for the real-image check, int8 calibration and the variants' evaluation: "
                             "a KITTI sequence folder, a folder of images, or 'synthetic' (default; a short "
                             "rendered training-world sequence with depth)")
    parser.add_argument("--calib-count", type=int, default=24,
                        help="frames used for int8 calibration (default 24); the later ones evaluate the variants")
    parser.add_argument("--calib-method", choices=("percentile", "minmax", "entropy"), default="percentile",
                        help="int8 activation range calibration (default percentile)")
    parser.add_argument("--int8-scheme", choices=INT8_SCHEME_CHOICES, default=INT8_SCHEME_CHOICES[0],
                        help="int8 weights: u8u8 (default; uint8, right with and without VNNI), u8s8-reduce-range "
                             "(7-bit int8), u8s8 (8-bit int8; saturates on x86 CPUs without VNNI)")
    parser.add_argument("--threads", type=int, default=2, help="onnxruntime threads for the speed report (default 2)")
    parser.add_argument("--runs", type=int, default=20, help="timed runs per variant (median reported; default 20)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bars")
    parser.add_argument("--json", type=Path, help="also write the checks and variant reports to this JSON file")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from export.frames import load_frames
    from export.onnx import (
        PARITY_TOLERANCE,
        export_depth_onnx,
        load_depth_net,
        normalize_images,
        read_metadata,
    )
    from export.quantize import convert_fp16, quantize_int8
    from export.variants import evaluate_variants
    from vo.cpu_info import describe_cpu, read_cpu_info
    from vo.errors import ConfigError, DataError
    from vo.trajectory_io import atomic_write_text

    if args.opset < 17:
        raise ConfigError(f"--opset {args.opset}: the depth-model contract needs opset 17 or newer")
    loaded = load_depth_net(args.checkpoint, args.width_mult)
    height, width = loaded.input_size
    print(f"{args.checkpoint}: DepthNet width {loaded.width}, trained at {width}x{height}, step {loaded.step}")
    frames = load_frames(args.calib_frames, (width, height), progress=not args.no_progress)
    checks = export_depth_onnx(loaded, args.out, opset=args.opset, real_images=frames.images[:PARITY_FRAMES])
    print(f"{args.out}: written and checked (onnx.checker full check; metadata; onnxruntime vs torch, "
          f"tolerance {PARITY_TOLERANCE:.0e} or twice torch's float32 error; real images from {frames.source})")
    for check in checks:
        print(f"  {check.describe()}")
    report: dict[str, object] = {"model": str(args.out), "checkpoint": str(args.checkpoint),
                                 "parity": [{"name": c.name, "shape": list(c.shape), "max_abs_diff": c.max_abs_diff,
                                             "tolerance": c.tolerance}
                                            for c in checks]}
    if args.int8 or args.fp16:
        calib, held_out = frames.split(args.calib_count)
        if len(calib) == 0 or len(held_out) == 0:
            raise DataError(f"{frames.source}: {len(frames)} frames; need more than --calib-count {args.calib_count} "
                            "(calibration and evaluation frames are disjoint)")
        props = read_metadata(args.out)
        cpu = read_cpu_info()
        report["cpu"] = cpu.to_dict()
        paths = {"fp32": args.out}
        if args.fp16:
            paths["fp16"] = convert_fp16(args.out, variant_path(args.out, "fp16"))
        if args.int8:
            paths["int8"] = quantize_int8(args.out, variant_path(args.out, "int8"), normalize_images(calib.images, props),
                                          method=args.calib_method, scheme=args.int8_scheme,
                                          calibration_source=calib.source, progress=not args.no_progress)
        print(describe_cpu(cpu))
        int8_note = f", int8 {args.int8_scheme}" if args.int8 else ""
        print(f"variants at {width}x{height}, batch 1, {args.threads} threads; depth change on {len(held_out)} frames "
              f"not used for calibration ({len(calib)} calibration frames, {args.calib_method}{int8_note}):")
        variants = evaluate_variants(paths, normalize_images(held_out.images, props), held_out.depths,
                                     threads=args.threads, runs=args.runs)
        for variant in variants:
            print(f"  {variant.describe()}")
        report["variants"] = [v.to_dict() for v in variants]
    if args.json:
        atomic_write_text(args.json, json.dumps(report, indent=2) + "\n")
    return 0
