"""Resolution study (issue 13): the Depth-CNN at 416x128 against 208x64, at the same width and a wider one.

    python tools/resolution_study.py                      # train what is missing, measure, write the page
    python tools/resolution_study.py train --time-limit 80  # train only, stop with a checkpoint after 80 min
    python tools/resolution_study.py measure page          # measure the trained variants, write the page
    python tools/resolution_study.py --variants 208x64-w0.25 416x128-w0.25 --steps 300 --out /tmp/r.md

Every variant gets the same budget: ``--steps`` steps of batch 4 of the real + synthetic recipe
(``training/configs/default_model_real.yaml``: varied-look vo-synth worlds 50-59, the real KITTI raw
drive 0095 at 30 % of the samples, colour jitter and grey conversion, Pose-CNN width 0.5, Adam lr
3e-4 constant), rendered and trained at the variant's own size; only the input size and the
Depth-CNN's width multiplier change. Runs are ``vo-train`` folders under ``runs/resolution/``,
resumed from their newest checkpoint, so ``--time-limit`` can cut the training into sessions.

Each trained variant is exported (``vo-export``, with its parity check) and measured with
``tools/depth_targets.py``'s cases, on data no variant trained on, a constant depth beside every depth
figure: ``real06`` (real KITTI 06, camera 0, SGBM stereo, dense), ``object`` (kitti_object LiDAR, Eigen
protocol), ``worlds`` (held-out vo-synth worlds 01-09 at 416x128) and ``run06`` (``vo-run`` on the real
clip 06, ATE after Sim(3), bundle adjustment off and on, with the loop's frames/s and the depth
stage's milliseconds per frame: the 2-core speed the issue asks for, 20 frames/s end to end).

The JSON of every measurement goes to ``--results`` (default ``docs/resolution/``, one file per variant
and case, reused unless ``--redo``); the page (``--out``, default ``docs/RESOLUTION.md``) has the table,
the validation curves (``resolution_val.png``) and the verdict by the rule stated on it.
"""

from __future__ import annotations

import argparse
import json
import math
import platform
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from repro.recipe import Budget, RunSpec, TimeUp, Trainer, quick_budget, read_csv, run_state  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
RUNS = REPO / "runs" / "resolution"
RESULTS = REPO / "docs" / "resolution"
CONFIG = "default_model_real.yaml"
CASES = ("real06", "object", "worlds", "run06")
STAGES = ("train", "measure", "page")
STEPS = 1500
FPS_GOAL = 20.0
VAL_ABS_REL = "depth/abs_rel"  # the validation log's columns (vo-train's val_log.csv)
VAL_CONSTANT = "depth_constant/abs_rel"


@dataclass(frozen=True)
class Variant:
    """One point of the study: the training and input size and the Depth-CNN's width multiplier."""

    name: str
    width: int
    height: int
    depth_width: float


VARIANTS = {v.name: v for v in (
    Variant("208x64-w0.25", 208, 64, 0.25),   # the shipped models' size and width
    Variant("416x128-w0.25", 416, 128, 0.25),  # the paper's size at the same width
    Variant("208x64-w0.5", 208, 64, 0.5),     # the shipped size, twice the channels
    Variant("416x128-w0.5", 416, 128, 0.5),   # both (about 8x the shipped cost per step; not in the default set)
)}
DEFAULT_VARIANTS = ("208x64-w0.25", "416x128-w0.25", "208x64-w0.5")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tools/resolution_study.py", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("stages", nargs="*", metavar="STAGE",
                   help=f"{', '.join(STAGES)}: any of them (default: all three, always in that order)")
    p.add_argument("--variants", nargs="+", choices=list(VARIANTS), default=list(DEFAULT_VARIANTS), metavar="NAME",
                   help=f"which variants (default {' '.join(DEFAULT_VARIANTS)}; also: 416x128-w0.5)")
    p.add_argument("--steps", type=int, default=STEPS, help=f"training steps of every variant (default {STEPS})")
    p.add_argument("--time-limit", type=float, metavar="MIN",
                   help="stop training after MIN minutes with a checkpoint (run again to go on)")
    p.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES), metavar="CASE",
                   help=f"depth_targets cases to measure (default {' '.join(CASES)})")
    p.add_argument("--shared", type=Path, default=SHARED, help="the shared data folder (default ../shared/data)")
    p.add_argument("--runs", type=Path, default=RUNS, help="training runs (default runs/resolution)")
    p.add_argument("--results", type=Path, default=RESULTS, help="measurement JSONs (default docs/resolution)")
    p.add_argument("--out", type=Path, default=REPO / "docs" / "RESOLUTION.md", help="the page (default docs/RESOLUTION.md)")
    p.add_argument("--redo", action="store_true", help="measure again instead of reusing --results")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.add_argument("--quick", action="store_true",
                   help="the test suite's setting: a few steps on one tiny synthetic world (no real drive), the "
                        "worlds case on one 12-frame world; every code path, figures that mean nothing")
    return p


def budget_of(variant: Variant, args: argparse.Namespace) -> Budget:
    """The study's budget at one variant's size and width (everything else equal)."""
    budget = replace(Budget(), steps=args.steps, width=variant.width, height=variant.height,
                     depth_width=variant.depth_width)
    return quick_budget(budget, args.runs / "quick_worlds") if args.quick else budget


def spec_of(variant: Variant) -> RunSpec:
    return RunSpec(variant.name, CONFIG)


def describe(steps: int) -> str:
    b = Budget()
    return (f"{steps} steps of batch {b.batch_size} ({steps * b.batch_size} samples) of `training/configs/{CONFIG}` "
            f"(posecnn, vo-synth worlds {b.worlds[0]}-{b.worlds[-1]} in varied looks, {b.world_frames} frames, cameras 2 "
            f"and 3, + the real KITTI raw drive 0095 at {b.real_share:.0%} of the samples, colour jitter p 0.5 and grey "
            f"p 0.25, flips), Pose-CNN width {b.pose_width}, Adam lr {b.lr:g} constant, seed {b.seed}, "
            f"{b.threads} threads; validation on world {b.val_world} ({b.val_frames} frames) at the variant's size "
            f"every {b.checkpoint_every} steps")


def train(variants: list[Variant], args: argparse.Namespace) -> bool:
    """Train every variant to ``--steps`` (True) or until the time limit (False: run again to go on)."""
    deadline = None if args.time_limit is None else time.monotonic() + 60 * args.time_limit
    for v in variants:
        left = None if deadline is None else deadline - time.monotonic()
        budget = budget_of(v, args)
        trainer = Trainer(budget, real_root=args.shared / "kitti_raw", time_limit_s=left,
                          runs=args.runs, progress=not args.no_progress)
        print(f"{v.name}: training to step {budget.steps} ...", flush=True)
        try:
            state = trainer.ensure(spec_of(v))
        except TimeUp as exc:
            print(f"{exc}; run again to go on")
            return False
        if state.stopped:
            print(f"{v.name}: stopped by a training guard at step {state.stopped['step']}: {state.stopped['message']}")
    return True


def measure(variants: list[Variant], args: argparse.Namespace) -> None:
    """Export each finished variant and measure it with depth_targets' cases (one JSON per variant and case)."""
    import depth_targets
    from repro.evaluate import export_model

    for v in variants:
        state = run_state(spec_of(v), budget_of(v, args), args.runs)
        if not state.finished:
            print(f"{v.name}: not trained to step {state.steps} yet ({state.done_steps}); run `train` first")
            continue
        onnx = export_model(state.last_checkpoint, state.out / "model.onnx")
        quick = ["--worlds", "01", "--world-frames", "12"] if args.quick else []
        targets = depth_targets.build_parser().parse_args(["--model", f"{v.name}={onnx}", "--shared", str(args.shared),
                                                           *quick])
        for case in args.cases:
            depth_targets.measure_cached(v.name, onnx, case, targets, args.results, redo=args.redo,
                                         extra={"steps": state.done_steps, "train_s": state.train_s,
                                                "params_m": _params_m(state.last_checkpoint)},
                                         scratch=args.runs / "scratch")


def _params_m(checkpoint: Path) -> float:
    """Millions of Depth-CNN parameters in a checkpoint."""
    import torch

    state = torch.load(checkpoint, map_location="cpu", weights_only=True)
    weights = state["depth_net"]
    return sum(t.numel() for t in weights.values() if hasattr(t, "numel")) / 1e6


def _load(results: Path, name: str, case: str) -> dict | None:
    path = results / f"{name}__{case}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _depth_cell(doc: dict | None) -> str:
    """'model (constant)' abs rel of a one-sequence depth case."""
    if doc is None:
        return ""
    r = doc["result"]
    return f"{r['model']['abs_rel']:.3f} ({r['constant']['abs_rel']:.3f})"


def _worlds_mean(doc: dict) -> tuple[float, float, float]:
    rows = doc["result"]["rows"]
    model = [r["model"]["abs_rel"] for r in rows]
    return sum(model) / len(model), max(model), sum(r["constant"]["abs_rel"] for r in rows) / len(rows)


def page(variants: list[Variant], args: argparse.Namespace) -> Path:
    """docs/RESOLUTION.md: the table, the curves and the verdict."""
    from repro.figures import plot_curves

    from vo.cpu_info import describe_cpu

    rows = []
    for v in variants:
        docs = {c: _load(args.results, v.name, c) for c in CASES}
        if all(d is None for d in docs.values()):
            continue
        rows.append((v, docs))
    if not rows:
        raise SystemExit(f"{args.results}: no measurements of {', '.join(v.name for v in variants)}; run `measure` first")
    curves = []
    for v, _ in rows:
        val = args.runs / v.name / "val_log.csv"
        if val.is_file():
            data = [r for r in read_csv(val) if r.get(VAL_ABS_REL, math.nan) == r.get(VAL_ABS_REL, math.nan)]
            curves.append((v.name, [r["step"] for r in data], [r[VAL_ABS_REL] for r in data]))
            if len(curves) == 1 and data and VAL_CONSTANT in data[0]:
                curves.append((f"constant depth ({v.name}'s images)", [r["step"] for r in data],
                               [r[VAL_CONSTANT] for r in data]))
    fig = None
    if curves:
        fig = plot_curves(args.out.parent / "resolution" / "resolution_val.png", [
            {"title": "validation world 64 (at the variant's size)", "ylabel": "abs rel", "lines": curves}],
            f"Resolution study: {args.steps} steps of the real + synthetic recipe")

    lines = ["# Resolution study: 416x128 against 208x64", "",
             f"Written by `python tools/resolution_study.py` ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}); "
             f"{describe_cpu()}, Python {platform.python_version()}.", "",
             *(["**Quick setting (the test suite's): a few steps on one tiny world; the figures mean nothing.**", ""]
               if args.quick else []),
             f"Budget of every variant: {describe(args.steps)}. The figures are for this short budget: the shipped "
             "real model had 12,000 + 1,000 steps (docs/DEPTH_TARGETS.md), so compare the rows with each other, not "
             "with it.", "",
             "Abs rel after per-image median scaling, beside a constant depth under the same protocol; ATE in metres "
             "after Sim(3) over the whole run of `vo-run --root ../shared/data/kitti --seq 06 --camera 0 --depth "
             "MODEL` (working size 416x128 for every variant: the network's depth is resized to it); frames/s is "
             "vo-run's loop (read, depth, tracking, graph) on this machine's 2 cores; depth ms is the depth stage per "
             "frame.", "",
             "| variant | Depth-CNN params | train s/step | real 06 abs rel (constant) | kitti_object abs rel (constant) | "
             "worlds 01-09 mean / worst (constant) | real 06 ATE BA off / on (m) | frames/s BA off / on | depth ms |",
             "|---|---|---|---|---|---|---|---|---|"]
    verdict_rows = []
    for v, d in rows:
        extra = next((x for x in d.values() if x is not None), {}).get("extra", {})

        worlds = "" if d["worlds"] is None else "{:.3f} / {:.3f} ({:.3f})".format(*_worlds_mean(d["worlds"]))
        run = {r["ba"]: r for r in d["run06"]["result"]["rows"]} if d["run06"] else {}
        ate = " / ".join(f"{run[b]['ate_sim3_m']:.3f}" for b in (False, True) if b in run)
        fps = " / ".join(f"{run[b].get('loop_fps', run[b]['frames_per_s']):.1f}" for b in (False, True) if b in run)
        depth_ms = f"{run[False]['depth_ms']:.1f}" if False in run and "depth_ms" in run[False] else ""
        per_step = extra.get("train_s", 0.0) / max(extra.get("steps", 1), 1)
        lines.append(f"| {v.name} | {extra.get('params_m', float('nan')):.2f} M | {per_step:.2f} | {_depth_cell(d['real06'])} | "
                     f"{_depth_cell(d['object'])} | {worlds} | {ate} | {fps} | {depth_ms} |")
        if d["real06"] and d["object"] and False in run:
            verdict_rows.append((v, d["real06"]["result"], d["object"]["result"], run[False]))
    lines.append("")
    if fig is not None:
        lines += [f"![validation curves](resolution/{fig.name})", ""]
    lines += ["## Verdict", "",
              f"Rule, stated before the figures: among the variants whose vo-run loop (BA off) keeps at least "
              f"{FPS_GOAL:.0f} frames/s, the best trade-off is the one with the lowest mean of real 06 and kitti_object "
              "abs rel, each divided by its constant (real images are what this issue is about; the worlds column "
              "says what is lost on vo-synth).", ""]
    if verdict_rows:
        def score(row: tuple) -> float:
            _, r06, obj, _ = row
            return 0.5 * (r06["model"]["abs_rel"] / r06["constant"]["abs_rel"] + obj["model"]["abs_rel"] / obj["constant"]["abs_rel"])

        for row in verdict_rows:
            v, _, _, run_off = row
            fast = run_off.get("loop_fps", run_off["frames_per_s"]) >= FPS_GOAL
            lines.append(f"- {v.name}: score {score(row):.3f} (1 = a constant depth), "
                         f"{'keeps' if fast else 'misses'} {FPS_GOAL:.0f} frames/s")
        fast_rows = [r for r in verdict_rows if r[3].get("loop_fps", r[3]["frames_per_s"]) >= FPS_GOAL]
        if fast_rows:
            best = min(fast_rows, key=score)
            lines += ["", f"Best trade-off at this budget: **{best[0].name}**."]
        else:
            lines += ["", f"No variant keeps {FPS_GOAL:.0f} frames/s."]
    lines.append("")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text("\n".join(lines))
    print(f"wrote {args.out}")
    return args.out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    unknown = [s for s in args.stages if s not in STAGES]
    if unknown:
        parser.error(f"unknown stage {unknown[0]!r} (choose from {', '.join(STAGES)})")
    stages = args.stages or list(STAGES)
    variants = [VARIANTS[n] for n in args.variants]
    if not args.quick and {"train", "measure"} & set(stages) and not (args.shared / "kitti_raw").is_dir():
        raise SystemExit(f"{args.shared / 'kitti_raw'}: not found (the recipe's real drive; see ../shared/data/README.md)")
    if "train" in stages and not train(variants, args):
        return 3
    if "measure" in stages:
        measure(variants, args)
    if "page" in stages:
        page(variants, args)
    return 0


if __name__ == "__main__":
    sys.exit(main())
