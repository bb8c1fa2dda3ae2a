"""Measure depth models against the real-image depth targets, beside a constant depth, and write a page.

    python tools/depth_targets.py --model shipped=vo/models/depth.onnx --model new=runs/x/checkpoints/step_00018000.pt
    python tools/depth_targets.py --model new=model.onnx --cases real06 worlds       # some cases only
    python tools/depth_targets.py --model new=model.onnx --work outputs/dt --redo    # measure again

Every case of every model is one JSON file in ``--work`` (default ``outputs/depth_targets``), so an
interrupted run goes on where it stopped; ``--out`` (default ``outputs/depth_targets/DEPTH_TARGETS.md``)
gets the table, a constant depth's figure beside every depth figure, and whether each target is met.

Cases (the real data is read in place from ``../shared/data``; evaluation data is never training data):

- ``real06``: KITTI odometry 06, camera 0 (grey), every 5th frame, against SGBM stereo on the
  full-size pair, dense protocol (whole image, 1-80 m), per-image median scaling. Target: abs rel at
  most 0.2 and under half the constant's.
- ``object``: ``kitti_object`` LiDAR (P2 R0_rect Tr_velo_to_cam), Eigen protocol (Garg crop,
  under 80 m), per-image median scaling. Target: abs rel at most 0.18.
- ``worlds``: held-out vo-synth worlds 01-09 (classic look, 200 frames at 416x128, every 10th frame,
  rendered depth, Eigen protocol). Target: abs rel at most 0.12 on every world.
- ``looks``: worlds 01-03 rendered with ``--look varied`` (textures, light, sky and camera no
  training world had): does the depth survive another look? No target; compare with ``worlds``.
- ``grey``: world 01 with every image converted to grey (three equal channels, as ``vo-run`` feeds
  KITTI's cameras 0/1): the grey figure beside the colour one of ``worlds``.
- ``run06``: ``vo-run --root ../shared/data/kitti --seq 06 --camera 0 --depth MODEL``, ATE after
  Sim(3), bundle adjustment off and on. Target (off): at most 0.3 m.
- ``raw``: ``vo-run --video`` on the real KITTI raw drive (268 frames, no poses): DVO failures and the
  direction of travel (final position in the first camera's frame: +z is forward, -y is up).
  Target: at most 3 failures and a forward trajectory (z above 3 times |y| and |x|).
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from repro.evaluate import Sequence, depth_metrics, metrics_summary  # noqa: E402

from vo.trajectory_io import atomic_write_text  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
CASES = ("real06", "object", "worlds", "looks", "grey", "run06", "raw")
WORLDS = tuple(f"{i:02d}" for i in range(1, 10))
LOOK_WORLDS = ("01", "02", "03")
WORLD_FRAMES, WORLD_EVERY = 200, 10
RAW_DRIVE = "2011_09_26/2011_09_26_drive_0095_sync"


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tools/depth_targets.py", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("--model", action="append", required=True, metavar="NAME=PATH",
                   help="a model to measure (checkpoint .pt or exported .onnx) and its column name; repeat for more")
    p.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES), metavar="CASE",
                   help=f"which cases to measure (default all: {', '.join(CASES)})")
    p.add_argument("--shared", type=Path, default=SHARED, help="the shared data folder (default ../shared/data)")
    p.add_argument("--work", type=Path, default=REPO / "outputs" / "depth_targets",
                   help="one JSON per model and case, reused by the next run (default outputs/depth_targets)")
    p.add_argument("--out", type=Path, help="the page (default WORK/DEPTH_TARGETS.md)")
    p.add_argument("--redo", action="store_true", help="measure every case again instead of reusing --work")
    p.add_argument("--worlds", nargs="+", default=list(WORLDS), metavar="NN",
                   help="held-out vo-synth worlds of the worlds case (default 01-09)")
    p.add_argument("--world-frames", type=int, default=WORLD_FRAMES, help="frames per world (default 200)")
    return p


def _models(specs: list[str]) -> dict[str, Path]:
    models = {}
    for spec in specs:
        name, sep, path = spec.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"--model {spec!r}: expected NAME=PATH")
        if not Path(path).is_file():
            raise SystemExit(f"--model {spec!r}: {path} is not a file")
        models[name] = Path(path)
    return models


def _world_root(look: str, frames: int) -> Path:
    """Where the evaluation worlds are rendered (the synthetic cache; varied looks in a subfolder)."""
    from vo.data.synth import default_cache_dir

    base = default_cache_dir() / f"depth_targets_{frames}"
    return base if look == "classic" else base / f"look-{look}"


def _object_metrics(model: Path, folder: Path) -> dict:
    from training.depth_eval import evaluate_with_baseline, kitti_object_samples
    from training.depth_predict import load_predictor

    result = evaluate_with_baseline(kitti_object_samples(folder), load_predictor(model, "cpu"), protocol="eigen")
    return metrics_summary(result, "kitti_object (LiDAR)", "eigen", "lidar")


def _run(argv: list[str], out: Path) -> tuple[float, dict, np.ndarray]:
    from bench import vo_run_in_process

    from vo.trajectory_io import read_kitti

    wall, info = vo_run_in_process(argv, out)
    trajectory = next(p for p in sorted(out.glob("*.txt")) if not p.stem.endswith(("_tum", "_raw", "_gt")))
    T = read_kitti(trajectory).T_world_cam
    shutil.rmtree(out, ignore_errors=True)
    return wall, info, T


def measure(case: str, model: Path, args: argparse.Namespace, scratch: Path) -> dict:
    """One case of one model (the JSON written to ``--work``)."""
    from vo.data.synth import ensure_sequence

    shared = args.shared
    if case == "real06":
        return depth_metrics(model, Sequence("KITTI 06 (real)", shared / "kitti", "06", 0, "stereo"), every=5)
    if case == "object":
        return _object_metrics(model, shared / "kitti_object")
    if case in ("worlds", "looks", "grey"):
        look = "varied" if case == "looks" else "classic"
        worlds = {"worlds": args.worlds, "looks": LOOK_WORLDS, "grey": args.worlds[:1]}[case]
        root = _world_root(look, args.world_frames)
        rows = []
        for world in worlds:
            ensure_sequence(root, world, frames=args.world_frames, look=look, progress=False)
            seq = Sequence(f"vo-synth {world}{' (varied look)' if look == 'varied' else ''}", root, world, 2, "gt")
            rows.append(depth_metrics(model, seq, WORLD_EVERY, grey=case == "grey"))
        return {"rows": rows}
    if case == "run06":
        rows = []
        for ba in (False, True):
            argv = ["--root", str(shared / "kitti"), "--seq", "06", "--camera", "0", "--depth", str(model),
                    "--no-progress", "--rerun", "off", f"ba.enabled={str(ba).lower()}"]
            wall, info, _ = _run(argv, scratch / "run06")
            ev = info.get("evaluation") or {}
            rows.append({"ba": ba, "frames": int(info["num_frames"]), "failed": int(info["num_failed_frames"]),
                         "ate_sim3_m": ev.get("ate_rmse_m[sim3]"),
                         "snippet_ate_m": ev.get("snippet_ate_mean_m[5-frame,per-snippet-scale]"),
                         "path_m": ev.get("gt_path_length_m"), "frames_per_s": int(info["num_frames"]) / wall,
                         "loop_fps": float(info["fps"]),
                         "depth_ms": 1000.0 * float(info["timings_s"].get("depth", 0.0)) / max(int(info["num_frames"]), 1)})
        return {"rows": rows}
    if case == "raw":
        drive = shared / "kitti_raw" / RAW_DRIVE
        calib = scratch / "raw_calib.txt"
        calib.parent.mkdir(parents=True, exist_ok=True)
        calib.write_text(f"{_raw_intrinsics(drive.parent / 'calib_cam_to_cam.txt')}\n")
        argv = ["--video", str(drive / "image_02" / "data"), "--calib", str(calib), "--depth", str(model),
                "--no-progress", "--rerun", "off"]
        wall, info, T = _run(argv, scratch / "raw")
        end = np.linalg.inv(T[0]) @ T[-1]
        steps = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
        x, y, z = (float(v) for v in end[:3, 3])
        return {"frames": int(info["num_frames"]), "failed": int(info["num_failed_frames"]), "end_xyz": [x, y, z],
                "path_units": float(steps.sum()), "forward": bool(z > 3.0 * max(abs(x), abs(y))),
                "frames_per_s": int(info["num_frames"]) / wall}
    raise ValueError(case)


def measure_cached(name: str, model: Path, case: str, args: argparse.Namespace, work: Path, *, redo: bool = False,
                   extra: dict | None = None, scratch: Path | None = None) -> dict:
    """One case of one model as its ``work/NAME__CASE.json`` document: read when it was measured on the same
    model file (and not ``redo``), else measured and written (``extra`` is kept beside the result; vo-run's
    outputs go to ``scratch``, default ``work/scratch``, and are removed)."""
    file = work / f"{name}__{case}.json"
    if file.is_file() and not redo:
        doc = json.loads(file.read_text())
        if doc.get("model_path") == str(model):
            return doc
    print(f"{name}: {case} ...", flush=True)
    start = time.perf_counter()
    result = measure(case, model, args, scratch or work / "scratch")
    doc = {"model": name, "model_path": str(model), "case": case, "seconds": time.perf_counter() - start,
           "result": result, **({"extra": extra} if extra else {})}
    work.mkdir(parents=True, exist_ok=True)
    atomic_write_text(file, json.dumps(doc, indent=2))
    return doc


def _raw_intrinsics(calib_file: Path) -> str:
    """'fx fy cx cy' of P_rect_02 in the shared drive's calibration (already at its 621x187 size)."""
    for line in calib_file.read_text().splitlines():
        if line.startswith("P_rect_02:"):
            P = np.array([float(v) for v in line.split(":", 1)[1].split()]).reshape(3, 4)
            return f"{P[0, 0]} {P[1, 1]} {P[0, 2]} {P[1, 2]}"
    raise SystemExit(f"{calib_file}: no P_rect_02 line")


def _fmt(x: float | None, digits: int = 3) -> str:
    return "" if x is None else f"{x:.{digits}f}"


def page(models: dict[str, Path], results: dict[tuple[str, str], dict], cases: list[str]) -> str:
    """The Markdown page: one table per case, models as columns, and each target's verdict."""
    names = list(models)
    lines = ["# Real-image depth targets", "",
             f"Written by `python tools/depth_targets.py` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}). "
             "Abs rel after per-image median scaling; the constant is a constant depth on the same pixels under the "
             "same scaling (each image's median reference depth). Models:", ""]
    lines += [f"- **{n}**: `{p}`" for n, p in models.items()] + [""]

    def depth_table(title: str, rows_of: dict[str, list[dict]], target: float | None, half: bool = False) -> None:
        lines.extend([f"## {title}", "", "| sequence | " + " | ".join(names) + " | constant |",
                      "|---|" + "---|" * (len(names) + 1)])
        first = next(iter(rows_of.values()))
        for i, row in enumerate(first):
            vals = [_fmt(rows_of[n][i]["model"]["abs_rel"]) if n in rows_of else "" for n in names]
            lines.append(f"| {row['sequence']} ({row['images']} images, {row['protocol']}) | " + " | ".join(vals)
                         + f" | {_fmt(row['constant']['abs_rel'])} |")
        lines.append("")
        if target is not None:
            for n, rows in rows_of.items():
                ok = all(r["model"]["abs_rel"] <= target and (not half or r["model"]["abs_rel"] < 0.5 * r["constant"]["abs_rel"])
                         for r in rows)
                worst = max(r["model"]["abs_rel"] for r in rows)
                lines.append(f"- {n}: target abs rel <= {target}{' and under half the constant' if half else ''}: "
                             f"{'met' if ok else 'not met'} (worst {worst:.3f})")
        lines.append("")

    for case in cases:
        got = {n: results[(n, case)] for n in names if (n, case) in results}
        if not got:
            continue
        if case == "real06":
            depth_table("Real KITTI 06, camera 0, against full-size SGBM stereo (dense, 1-80 m)",
                        {n: [d] for n, d in got.items()}, 0.2, half=True)
        elif case == "object":
            depth_table("kitti_object LiDAR (Eigen protocol)", {n: [d] for n, d in got.items()}, 0.18)
        elif case == "worlds":
            depth_table("Held-out vo-synth worlds (classic look, rendered depth)", {n: d["rows"] for n, d in got.items()}, 0.12)
        elif case == "looks":
            depth_table("Held-out worlds in a look no training world had (`--look varied`)",
                        {n: d["rows"] for n, d in got.items()}, None)
        elif case == "grey":
            depth_table("Grey input (world 01, every image converted to grey)", {n: d["rows"] for n, d in got.items()}, None)
        elif case == "run06":
            lines += ["## vo-run on real KITTI 06, camera 0 (ATE after Sim(3))", "",
                      "| model | BA | ATE (m) | snippet ATE (m) | DVO failures | frames/s |", "|---|---|---|---|---|---|"]
            for n, d in got.items():
                for r in d["rows"]:
                    lines.append(f"| {n} | {'on' if r['ba'] else 'off'} | {_fmt(r['ate_sim3_m'])} | "
                                 f"{_fmt(r['snippet_ate_m'], 4)} | {r['failed']}/{r['frames']} | {r['frames_per_s']:.1f} |")
            lines.append("")
            for n, d in got.items():
                off = next(r for r in d["rows"] if not r["ba"])
                lines.append(f"- {n}: target ATE <= 0.3 m without BA: {'met' if off['ate_sim3_m'] <= 0.3 else 'not met'} "
                             f"({off['ate_sim3_m']:.3f} m)")
            lines.append("")
        elif case == "raw":
            lines += ["## vo-run --video on the real KITTI raw drive 0095 (no ground truth)", "",
                      "This drive is training data of the real + synthetic recipe (self-supervised, no labels), so for a "
                      "model trained on it this is not a held-out figure.", "",
                      "| model | DVO failures | end position x, y, z (first camera frame, units) | path (units) | frames/s |",
                      "|---|---|---|---|---|"]
            for n, d in got.items():
                x, y, z = d["end_xyz"]
                lines.append(f"| {n} | {d['failed']}/{d['frames']} | {x:.2f}, {y:.2f}, {z:.2f} | {d['path_units']:.2f} | "
                             f"{d['frames_per_s']:.1f} |")
            lines.append("")
            for n, d in got.items():
                ok = d["failed"] <= 3 and d["forward"]
                lines.append(f"- {n}: target at most 3 failures and a forward trajectory (z > 3 max(|x|, |y|)): "
                             f"{'met' if ok else 'not met'}")
            lines.append("")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    models = _models(args.model)
    args.work.mkdir(parents=True, exist_ok=True)
    results: dict[tuple[str, str], dict] = {}
    for name, path in models.items():
        for case in args.cases:
            results[(name, case)] = measure_cached(name, path, case, args, args.work, redo=args.redo)["result"]
    out = args.out or args.work / "DEPTH_TARGETS.md"
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(page(models, results, args.cases))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
