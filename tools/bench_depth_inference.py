"""Benchmark Depth-CNN inference: onnxruntime fp32 / fp16 / int8 against torch eager, same weights.

Usage: python tools/bench_depth_inference.py [--widths 1.0 0.5 0.25] [--runs 10] [--threads 2]
       [--frames synthetic|DIR] [--checkpoint W=PATH ...] [--int8-schemes u8u8 ...] [--json bench.json]
       python tools/bench_depth_inference.py --onnx vo/models/depth.onnx [--frames DIR] [--int8-schemes ...]

The first line of the output (and ``cpu`` in the JSON) names the CPU and whether it has AVX2,
AVX-512 and VNNI: int8 speed, and with the ``u8s8`` scheme int8 depth too, differ between CPUs
with and without VNNI, so figures are comparable only between runs on the same kind.

For each width multiplier the network (random weights, seed 0, unless a checkpoint is given for
that width) is exported with vo-export's code (self-check included),
converted to fp16 and quantised to int8 (scheme: the first of --int8-schemes, default u8u8;
calibrated on the first --calib-count frames, at the size the network runs at). It then
measures, batch 1, with --threads threads for torch (``torch.set_num_threads``) and onnxruntime
(``intra_op_num_threads``), the median ms per frame of --runs rounds after --warmup rounds (each
round runs torch and the three onnxruntime models once in turn, so load changes hit all) at the
size it was trained at (what vo-run feeds it), at 416x128 and at full KITTI size 1242x375 (the
network takes any size); and, on the frames not used for
calibration, each variant's abs rel against the fp32 depth after median scaling (and against
ground truth when the frames have depth). With ``--profile`` it also prints onnxruntime's time per
operator type for fp32 at 416x128 (where the time goes).

With ``--onnx PATH`` it instead takes an exported fp32 model (e.g. the shipped one), quantises
it with each of --int8-schemes (default all of export.quantize.INT8_SCHEMES) and reports, at the
model's input size, each variant's size, ms per frame and abs rel change against fp32 on the
frames not used for calibration.

Random weights give representative speed but not representative accuracy changes (an untrained
net's depth hardly varies): pass the trained checkpoint for the shipped width for those. The cores
may be shared with other work while this runs: the numbers are what the machine gave then; the
ratios within one run are the comparable figures.
"""

from __future__ import annotations

import argparse  # noqa: E402
import json  # noqa: E402
import logging  # noqa: E402
import os
import tempfile  # noqa: E402
import time  # noqa: E402
from collections import defaultdict  # noqa: E402
from collections.abc import Callable  # noqa: E402
from functools import partial  # noqa: E402
from pathlib import Path  # noqa: E402

import cv2  # noqa: E402
import numpy as np  # noqa: E402
import onnxruntime as ort  # noqa: E402
import torch  # noqa: E402

from export.frames import load_frames  # noqa: E402
from export.onnx import (  # noqa: E402
    LoadedDepthNet,
    export_depth_onnx,
    load_depth_net,
    make_session,
    normalize_images,
    read_metadata,
)
from export.quantize import (  # noqa: E402
    CALIBRATION_METHODS,
    DEFAULT_INT8_SCHEME,
    INT8_SCHEMES,
    convert_fp16,
    quantize_int8,
)
from export.variants import evaluate_variants, gt_abs_rel, median_scaled_abs_rel, predict_inverse_depth  # noqa: E402
from training.nets.depth import DepthNet  # noqa: E402
from vo.cpu_info import describe_cpu, read_cpu_info  # noqa: E402
from vo.depth.onnx_model import INPUT_NAME, OUTPUT_NAME  # noqa: E402
from vo.trajectory_io import atomic_write_text  # noqa: E402

TRAIN_HW = (128, 416)
FULL_HW = (375, 1242)
GOAL_FPS = 30.0
GOAL_ABS_REL_CHANGE = 0.01


def time_interleaved(
    runners: dict[str, Callable[[], object]], *, runs: int, warmup: int
) -> dict[str, tuple[float, float]]:
    """(median, min) ms of each runner over ``runs`` rounds after ``warmup`` rounds.

    Each round runs every runner once in turn, so a change in the machine's load (shared cores)
    hits all of them alike and their ratios stay comparable.
    """
    for _ in range(warmup):
        for run in runners.values():
            run()
    times: dict[str, list[float]] = {name: [] for name in runners}
    for _ in range(runs):
        for name, run in runners.items():
            t0 = time.perf_counter()
            run()
            times[name].append(time.perf_counter() - t0)
    return {name: (1000.0 * float(np.median(t)), 1000.0 * float(np.min(t))) for name, t in times.items()}


def op_profile(path: Path, x: np.ndarray, threads: int, runs: int) -> dict[str, float]:
    """Share of onnxruntime's node time per operator type over ``runs`` runs (fractions summing to 1)."""
    options = ort.SessionOptions()
    options.intra_op_num_threads = threads
    options.inter_op_num_threads = 1
    options.enable_profiling = True
    options.log_severity_level = 3
    with tempfile.TemporaryDirectory() as tmp:
        options.profile_file_prefix = str(Path(tmp) / "ort")
        session = ort.InferenceSession(str(path), options, providers=["CPUExecutionProvider"])
        session.run([OUTPUT_NAME], {INPUT_NAME: x})
        for _ in range(runs):
            session.run([OUTPUT_NAME], {INPUT_NAME: x})
        events = json.loads(Path(session.end_profiling()).read_text())
    per_op: dict[str, float] = defaultdict(float)
    for event in events:
        if event.get("cat") == "Node" and event.get("name", "").endswith("_kernel_time"):
            per_op[event["args"]["op_name"]] += event["dur"]
    total = sum(per_op.values()) or 1.0
    return {op: d / total for op, d in sorted(per_op.items(), key=lambda kv: -kv[1])}


def network(width: float, checkpoints: dict[float, Path]) -> LoadedDepthNet:
    if width in checkpoints:
        return load_depth_net(checkpoints[width], width)
    torch.manual_seed(0)
    return LoadedDepthNet(DepthNet(width=width).eval(), width, TRAIN_HW, {"benchmark": "random weights, seed 0"},
                          "benchmark", -1)


def bench_width(width: float, args: argparse.Namespace, frames, checkpoints: dict[float, Path], tmp: Path) -> dict:
    loaded = network(width, checkpoints)
    params = sum(p.numel() for p in loaded.net.parameters())
    fp32 = tmp / f"w{width}.onnx"
    export_depth_onnx(loaded, fp32, real_images=frames.images[:2])
    calib, held_out = frames.split(args.calib_count)
    props = {"ddvo.pixel_mean": "[127.0, 127.0, 127.0]", "ddvo.pixel_std": "[127.0, 127.0, 127.0]"}
    h, w = loaded.input_size  # calibration and accuracy at the size the network runs at in vo-run

    def at_input_size(images: np.ndarray) -> np.ndarray:
        return normalize_images(np.stack([cv2.resize(im, (w, h), interpolation=cv2.INTER_AREA) for im in images]), props)

    # Calibrating at another size than the network runs at misjudges its activation ranges
    # (calibrated at 416x128, the shipped 208x64 model's int8 depth changed by 61 %).
    paths = {"fp32": fp32, "fp16": convert_fp16(fp32, tmp / f"w{width}.fp16.onnx"),
             "int8": quantize_int8(fp32, tmp / f"w{width}.int8.onnx", at_input_size(calib.images),
                                   scheme=args.int8_schemes[0], method=args.calib_method,
                                   calibration_source=frames.source, progress=False)}
    x_eval = at_input_size(held_out.images)
    sessions = {name: make_session(p, args.threads) for name, p in paths.items()}
    H0, W0 = held_out.images.shape[1:3]  # depth back at the frames' (and their ground truth's) size
    depth = {name: np.stack([cv2.resize(d, (W0, H0), interpolation=cv2.INTER_LINEAR)
                             for d in 1.0 / predict_inverse_depth(s, x_eval)]) for name, s in sessions.items()}
    rows = []
    for hw in dict.fromkeys((loaded.input_size, TRAIN_HW, FULL_HW)):
        rng = np.random.default_rng(0)
        x = rng.standard_normal((1, 3, *hw), dtype=np.float32)
        x_torch = torch.from_numpy(x)
        runners: dict[str, Callable[[], object]] = {"torch": partial(loaded.net, x_torch)}
        for name, session in sessions.items():
            runners[name] = partial(session.run, [OUTPUT_NAME], {INPUT_NAME: x})
        with torch.inference_mode():
            ms = time_interleaved(runners, runs=args.runs, warmup=args.warmup)
        row = {"width": width, "params_m": params / 1e6, "size": f"{hw[1]}x{hw[0]}"}
        for name in runners:
            row[f"{name}_ms"], row[f"{name}_min_ms"] = ms[name]
        for name in sessions:
            row[f"{name}_mb"] = os.path.getsize(paths[name]) / 1e6
        for name in ("fp16", "int8"):
            row[f"{name}_abs_rel_vs_fp32"] = float(np.mean(
                [median_scaled_abs_rel(r, d) for r, d in zip(depth["fp32"], depth[name], strict=True)]))
            if held_out.depths is not None:
                row[f"{name}_abs_rel_gt"] = gt_abs_rel(held_out.depths, depth[name])
        if held_out.depths is not None:
            row["fp32_abs_rel_gt"] = gt_abs_rel(held_out.depths, depth["fp32"])
        row["weights"] = str(checkpoints[width]) if width in checkpoints else "random (seed 0)"
        rows.append(row)
    profile = op_profile(fp32, np.random.default_rng(0).standard_normal((1, 3, *TRAIN_HW), dtype=np.float32),
                         args.threads, args.runs) if args.profile else None
    return {"rows": rows, "profile_fp32_416x128": profile}


def bench_int8_schemes(model: Path, args: argparse.Namespace, tmp: Path) -> list[dict]:
    """Each int8 scheme of the fp32 ONNX ``model`` against it, at the model's input size (rows of VariantReport)."""
    props = read_metadata(model)
    size = (int(props["ddvo.input_width"]), int(props["ddvo.input_height"]))
    frames = load_frames(args.frames, size, progress=False)
    calib, held_out = frames.split(args.calib_count)
    calibration = normalize_images(calib.images, props)
    paths = {"fp32": model}
    for scheme in args.int8_schemes:
        paths[f"int8 {scheme}"] = quantize_int8(model, tmp / f"{scheme}.int8.onnx", calibration, scheme=scheme,
                                                method=args.calib_method, calibration_source=frames.source,
                                                progress=False)
    reports = evaluate_variants(paths, normalize_images(held_out.images, props), held_out.depths,
                                threads=args.threads, runs=args.runs)
    print(f"{model} at {size[0]}x{size[1]}, batch 1, {args.threads} threads, median of {args.runs} runs; abs rel "
          f"change against fp32 on {len(held_out)} frames of {frames.source} ({len(calib)} others calibrate, "
          f"{args.calib_method}):")
    for report in reports:
        note = INT8_SCHEMES[report.name.split()[1]].note if report.name.startswith("int8 ") else "the reference"
        print(f"  {report.describe()}\n      {note}")
    return [r.to_dict() for r in reports]


def format_table(rows: list[dict], stat: str = "") -> str:
    """The table of ``{name}{stat}_ms`` (``stat`` "" = median, "_min" = fastest round)."""
    rows = [r | {f"{n}_ms": r[f"{n}{stat}_ms"] for n in ("torch", "fp32", "fp16", "int8")} for r in rows]
    head = (f"{'width':>5} {'params':>7} {'size':>9} | {'torch':>8} {'ort fp32':>8} {'ort fp16':>8} {'ort int8':>8} ms"
            f" | {'fp32 fps':>8} {'int8 fps':>8} | {'fp16 d%':>8} {'int8 d%':>8} | {'fp32 MB':>7} {'int8 MB':>7}")
    lines = [head, "-" * len(head)]
    for r in rows:
        lines.append(
            f"{r['width']:5.2f} {r['params_m']:6.2f}M {r['size']:>9} | {r['torch_ms']:8.1f} {r['fp32_ms']:8.1f} "
            f"{r['fp16_ms']:8.1f} {r['int8_ms']:8.1f}    | {1000 / r['fp32_ms']:8.1f} {1000 / r['int8_ms']:8.1f} | "
            f"{100 * r['fp16_abs_rel_vs_fp32']:8.3f} {100 * r['int8_abs_rel_vs_fp32']:8.3f} | "
            f"{r['fp32_mb']:7.1f} {r['int8_mb']:7.1f}")
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    """This script's options (tools/bench.py parses its settings with them too)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--widths", type=float, nargs="+", default=[1.0, 0.5, 0.25],
                   help="width multipliers to measure (default 1.0 0.5 0.25)")
    p.add_argument("--checkpoint", action="append", default=[], metavar="W=PATH",
                   help="use this training checkpoint's weights for width W (repeatable)")
    p.add_argument("--frames", default="synthetic", help="calibration/evaluation frames: synthetic (default) or a folder")
    p.add_argument("--calib-count", type=int, default=24, help="frames for int8 calibration (default 24); the rest evaluate")
    p.add_argument("--runs", type=int, default=10, help="timed runs per measurement (median reported; default 10)")
    p.add_argument("--warmup", type=int, default=2, help="untimed runs first (default 2)")
    p.add_argument("--threads", type=int, default=2, help="threads for torch and onnxruntime (default 2)")
    p.add_argument("--profile", action="store_true", help="also print onnxruntime's time per operator type (fp32, 416x128)")
    p.add_argument("--int8-schemes", nargs="+", choices=tuple(INT8_SCHEMES), default=None, metavar="SCHEME",
                   help=f"int8 weight schemes ({', '.join(INT8_SCHEMES)}): the width table uses the first "
                        f"(default {DEFAULT_INT8_SCHEME}), --onnx measures each (default all)")
    p.add_argument("--calib-method", choices=tuple(CALIBRATION_METHODS), default="percentile",
                   help="int8 activation range calibration (default percentile)")
    p.add_argument("--onnx", type=Path, help="measure the int8 schemes of this exported fp32 model instead")
    p.add_argument("--json", type=Path, help="write the table (and profiles) to this JSON file")
    return p


def main() -> None:
    args = build_parser().parse_args()
    logging.basicConfig(level=logging.WARNING)
    cpu = read_cpu_info()
    print(describe_cpu(cpu))
    if args.onnx is not None:
        args.int8_schemes = args.int8_schemes or list(INT8_SCHEMES)
        with tempfile.TemporaryDirectory(prefix="bench-depth-") as tmp:
            variants = bench_int8_schemes(args.onnx, args, Path(tmp))
        if args.json:
            payload = {"cpu": cpu.to_dict(), "model": str(args.onnx), "threads": args.threads, "runs": args.runs,
                       "calib_count": args.calib_count, "calib_method": args.calib_method, "variants": variants}
            atomic_write_text(args.json, json.dumps(payload, indent=2) + "\n")
        return
    args.int8_schemes = args.int8_schemes or [DEFAULT_INT8_SCHEME]
    torch.set_num_threads(args.threads)
    checkpoints = {float(w): Path(path) for w, path in (c.split("=", 1) for c in args.checkpoint)}
    frames = load_frames(args.frames, (TRAIN_HW[1], TRAIN_HW[0]), progress=False)
    results = {}
    with tempfile.TemporaryDirectory(prefix="bench-depth-") as tmp:
        for width in args.widths:
            results[width] = bench_width(width, args, frames, checkpoints, Path(tmp))
    rows = [r for res in results.values() for r in res["rows"]]
    load = os.getloadavg()
    print(f"batch 1, {args.threads} threads, median of {args.runs} runs after {args.warmup}; "
          f"ATEN_CPU_CAPABILITY={os.environ.get('ATEN_CPU_CAPABILITY', 'default')}; load average {load[0]:.1f} on {os.cpu_count()} cores")
    print(f"d% = abs rel of the variant's depth against fp32's (median-scaled) on {len(frames) - args.calib_count} "
          f"frames of {frames.source} not used for calibration; int8 scheme {args.int8_schemes[0]}, {args.calib_method}")
    print("median ms per frame:")
    print(format_table(rows))
    print("fastest round (closest to an unloaded machine):")
    print(format_table(rows, "_min"))
    for r in rows:
        if r["size"] == "416x128":
            ok = 1000 / r["int8_ms"] >= GOAL_FPS and r["int8_abs_rel_vs_fp32"] < GOAL_ABS_REL_CHANGE
            best = min(("fp32", "fp16", "int8"), key=lambda n: r[f"{n}_ms"])
            print(f"width {r['width']}: fastest onnxruntime variant {best} at {1000 / r[f'{best}_ms']:.1f} frames/s; "
                  f"int8 goal (>= {GOAL_FPS:.0f} frames/s, < 1 % abs rel change) {'met' if ok else 'not met'}")
    for width, res in results.items():
        if res["profile_fp32_416x128"]:
            shares = ", ".join(f"{op} {100 * s:.0f} %" for op, s in list(res["profile_fp32_416x128"].items())[:6])
            print(f"width {width} fp32 416x128 time by operator: {shares}")
    if args.json:
        payload = {"cpu": cpu.to_dict(), "int8_scheme": args.int8_schemes[0], "calib_method": args.calib_method,
                   "threads": args.threads, "runs": args.runs, "warmup": args.warmup, "load_average": load,
                   "cpu_count": os.cpu_count(), "frames": frames.source, "rows": rows,
                   "profiles": {str(w): res["profile_fp32_416x128"] for w, res in results.items()}}
        atomic_write_text(args.json, json.dumps(payload, indent=2) + "\n")


if __name__ == "__main__":
    main()
