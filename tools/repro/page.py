"""``docs/REPRODUCTION.md`` from the experiments' JSON files (never from anything else).

Each section shows what its experiment measured beside the paper's figure, and a verdict the
numbers decide (the rules are written next to each verdict). An experiment without its JSON is
listed with the command that produces it.
"""

from __future__ import annotations

import json
import math
import platform
import subprocess
from datetime import datetime, timezone
from pathlib import Path

from vo.trajectory_io import atomic_write_text

COMMAND = "python tools/reproduce.py"
DIFFERENCES = [
    ("data", "KITTI raw, 28 Eigen training drives (about 40,000 triplets) (CS+K: Cityscapes first)",
     "10 vo-synth worlds (50-59, 200 frames, 2 cameras: about 3,960 triplets) + 1 real KITTI raw drive (0095, 266 "
     "triplets at 30 % of the samples)"),
    ("evaluation", "KITTI Eigen test split (697 images, LiDAR); odometry 09/10 for poses",
     "held-out vo-synth worlds 01-03 (rendered depth) and the real KITTI odometry clip 06, camera 0 (51 frames, SGBM "
     "stereo as reference); no LiDAR of an Eigen test drive is available here"),
    ("resolution", "416x128", "208x64 (the shipped model's)"),
    ("networks", "full width (Depth-CNN 31.6 M parameters)", "Depth-CNN width 0.25 (2.0 M), Pose-CNN width 0.5"),
    ("budget", "10 epochs at batch 1 (about 400,000 samples); hybrid + 2 epochs", "see each experiment (a fixed "
     "number of steps at batch 4, equal for every configuration)"),
    ("machine", "GPU", "2 CPU cores"),
]


def _load(results: Path, name: str) -> dict | None:
    path = results / f"{name}.json"
    return json.loads(path.read_text()) if path.is_file() else None


def _f(value: object, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "-"
    return f"{value:.{digits}f}" if isinstance(value, float) else str(value)


def _git_revision() -> str:
    try:
        return subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True,
                              cwd=Path(__file__).resolve().parents[2]).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def _run_line(run: dict) -> str:
    stopped = run.get("stopped")
    state = f"stopped at step {stopped['step']} ({stopped['error']})" if stopped else \
        "finished" if run["finished"] else f"at step {run['done_steps']} (not finished)"
    return f"{run['done_steps']}/{run['steps']} steps, {state}, {run['train_s'] / 60:.0f} min"


#: Relative difference of two mean abs rel figures below which one seed cannot rank them.
TIE = 0.02
#: A depth that beats a constant depth by less than this (relative abs rel) has learnt too little to compare.
DEPTH_GAIN = 0.05


def _mean(values: list[float]) -> float:
    return sum(values) / len(values)


def _mean_depth(rows: list[dict], key: str, *, real: bool) -> float | None:
    vals = [r[key]["abs_rel"] for r in rows if (r["reference"] == "stereo") == real]
    return sum(vals) / len(vals) if vals else None


def _verdict_lines(rule: str, verdicts: list[tuple[str, str]]) -> list[str]:
    """The rule a section's verdicts follow, then one bullet per verdict."""
    return [f"Rule: {rule}", ""] + [f"- {claim}: {verdict}" for claim, verdict in verdicts] + [""]


def _section_scale(doc: dict | None) -> tuple[list[str], list[tuple[str, str]]]:
    lines = ["## 1. Scale collapse without normalisation (paper Fig. 3)", ""]
    if doc is None:
        return lines + [f"Not run yet: `{COMMAND} scale_collapse`.", ""], []
    lines += [f"Budget: {doc['budget']}.", "",
              "| run | training | mean raw inverse depth: first / min / last | validation abs rel (last) | held-out "
              "worlds abs rel (constant) | real 06 abs rel (constant) |", "|---|---|---|---|---|---|"]
    verdicts = []
    for label, row in doc["rows"].items():
        val = row["validation"][-1].get("depth/abs_rel") if row["validation"] else None
        first = row["scale_first"][0] if row["scale_first"] else None
        last = row["scale_last"][0] if row["scale_last"] else None
        lines.append(f"| {label} | {_run_line(row['run'])} | {_f(first)} / {_f(row['scale_min'])} / {_f(last)} | "
                     f"{_f(val)} | {_f(_mean_depth(row['depth'], 'model', real=False))} "
                     f"({_f(_mean_depth(row['depth'], 'constant', real=False))}) | "
                     f"{_f(_mean_depth(row['depth'], 'model', real=True))} "
                     f"({_f(_mean_depth(row['depth'], 'constant', real=True))}) |")
    lines += ["", f"![scale curves]({Path('reproduction') / doc['figure']})", ""]
    rows = doc["rows"]
    for anchor in ("anchor off", "anchor 0.01"):
        base, pose = rows.get(f"baseline, {anchor}"), rows.get(f"posecnn, {anchor}")
        if not base or not pose or not base.get("scale_windows") or not pose.get("scale_windows"):
            continue
        bw, pw = base["scale_windows"], pose["scale_windows"]
        b_drop, p_drop = bw[-1] / bw[0], pw[-1] / pw[0]
        falling = all(b < a for a, b in zip(bw[:-1], bw[1:], strict=True))
        pose_falling = all(b < a for a, b in zip(pw[:-1], pw[1:], strict=True))
        broke = base["run"].get("stopped")
        holds = broke is not None or (falling and not pose_falling and b_drop < p_drop)
        text = (f"mean over each {base['window_steps']}-step window, baseline "
                + " -> ".join(f"{v:.2f}" for v in bw) + f" (x{b_drop:.2f}); posecnn "
                + " -> ".join(f"{v:.2f}" for v in pw) + f" (x{p_drop:.2f})"
                + (f"; the baseline was stopped by the guard at step {broke['step']} ({broke['error']})" if broke else ""))
        verdicts.append((f"Fig. 3, {anchor}: without eq. 7 the scale decreases throughout training, with it it "
                         "stabilises", ("holds" if holds else "not seen at this budget") + f": {text}"))
    lines += _verdict_lines("the claim holds where the baseline's windowed mean raw inverse depth falls in every window, "
              "posecnn's does not, and the baseline's last/first ratio is below posecnn's (the paper's wording: the "
              "scale \"decreases throughout each epoch\", with normalisation it \"stabilizes within a reasonable "
              "range\"), or where the collapse guard stops the baseline. No collapse to zero is expected at this "
              "budget (the paper's breaks before the 15th epoch).", verdicts)
    return lines, verdicts


def _section_ddvo(doc: dict | None) -> tuple[list[str], list[tuple[str, str]]]:
    lines = ["## 2. Differentiable against non-differentiable DVO (supplement Fig. 1)", ""]
    if doc is None:
        return lines + [f"Not run yet: `{COMMAND} ddvo_vs_dvo`.", ""], []
    clip = doc["clip"]
    lines += [f"One clip: vo-synth world {clip['world']}, camera {clip['camera']}, {clip['frames']} frames, "
              f"{clip['steps']} steps of the ddvo configuration from scratch (batch and networks as the budget), "
              "evaluated on the clip's own frames against its rendered depth.", "",
              "| run | training | loss: first / last (mean of 10) | abs rel at the end | best abs rel (step) | "
              "constant depth |", "|---|---|---|---|---|---|"]
    finals = {}
    for label, row in doc["rows"].items():
        curve = row["depth_curve"]
        best = min(curve, key=lambda c: c["abs_rel"]) if curve else None
        finals[label] = row["final"]["abs_rel"] if row["final"] else None
        lines.append(f"| {label} | {_run_line(row['run'])} | {_f(row['loss_first'], 4)} / "
                     f"{_f(row['loss_last_mean10'], 4)} | {_f(finals[label])} | "
                     f"{_f(best['abs_rel']) if best else '-'} ({best['step'] if best else '-'}) | "
                     f"{_f(row['final']['constant_abs_rel']) if row['final'] else '-'} |")
    lines += [""] + [f"![{name}]({Path('reproduction') / name})" for name in doc["figures"]] + [""]
    verdicts = []
    ddvo, dvo = doc["rows"].get("DDVO"), doc["rows"].get("DVO (pose detached)")
    if ddvo and dvo and ddvo.get("loss_curve") and dvo["loss_last_mean10"] is not None:
        target = dvo["loss_last_mean10"]
        curve = ddvo["loss_curve"]
        above = [i for i, v in enumerate(curve["loss_mean10"]) if v > target]  # from then on it stays below
        reached = int(curve["step"][above[-1] + 1]) if above and above[-1] + 1 < len(curve["step"]) else None
        lower = ddvo["loss_last_mean10"] < (1 - TIE) * target
        other = dict(zip(dvo["loss_curve"]["step"], dvo["loss_curve"]["loss_mean10"], strict=True)) \
            if dvo.get("loss_curve") else {}
        pairs = [(v, other[st]) for st, v in zip(curve["step"], curve["loss_mean10"], strict=True) if st in other]
        ahead = sum(a < b for a, b in pairs) / len(pairs) if pairs else None
        verdicts.append(("Supplement Fig. 1: DDVO converges faster and to a lower loss than DVO",
                         f"{'holds' if lower else 'does not hold here'}: final loss {ddvo['loss_last_mean10']:.4f} "
                         f"against {target:.4f}" + (f"; DDVO's running mean stays below DVO's final loss from step {reached} of "
                                                    f"{doc['clip']['steps']}" if reached and lower else "")
                         + (f"; at the same step DDVO's running mean is the lower one at {100 * ahead:.0f} % of the "
                            "steps" if ahead is not None else "")))
    d, n = finals.get("DDVO"), finals.get("DVO (pose detached)")
    constant = ddvo["final"]["constant_abs_rel"] if ddvo and ddvo["final"] else None
    if d is not None and n is not None and constant is not None:
        if min(d, n) > (1 - DEPTH_GAIN) * constant:
            verdict = (f"cannot be told here: neither run's depth beats a constant depth by more than "
                       f"{100 * DEPTH_GAIN:.0f} % (abs rel {d:.3f} and {n:.3f}, constant {constant:.3f})")
        elif abs(d - n) <= TIE * min(d, n):
            verdict = f"too close to call here (abs rel {d:.3f} against {n:.3f})"
        else:
            verdict = f"{'holds' if d < n else 'does not hold here'}: abs rel {d:.3f} against {n:.3f} at the end"
        verdicts.append(("Supplement Fig. 1: DDVO reaches a better depth than DVO (which 'stucks in a poor local "
                         "minimum')", verdict))
    lines += _verdict_lines(f"the loss claim holds where DDVO's final loss (mean of the last 10 steps) is more than "
                            f"{100 * TIE:.0f} % below DVO's; the depth claim where DDVO's final abs rel on the clip "
                            f"is below DVO's, once either run is more than {100 * DEPTH_GAIN:.0f} % better than a "
                            "constant depth.", verdicts)
    return lines, verdicts


def _section_table1(doc: dict | None) -> tuple[list[str], list[tuple[str, str]]]:
    lines = ["## 3. The four configurations (paper Table 1, small)", ""]
    if doc is None:
        return lines + [f"Not run yet: `{COMMAND} table1`.", ""], []
    lines += [f"Budget: {doc['budget']}. Split: {doc['hybrid_split']}.", ""]
    seqs = list(dict.fromkeys(d["sequence"] for row in doc["rows"].values() for d in row["depth"]))
    metric_names = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")
    header = "| configuration | " + " | ".join(m.replace("a1", "d<1.25").replace("a2", "d<1.25^2")
                                               .replace("a3", "d<1.25^3") for m in metric_names) + " |"
    for seq in seqs:
        first = next(d for row in doc["rows"].values() for d in row["depth"] if d["sequence"] == seq)
        lines += [f"**{seq}** ({first['protocol']} protocol, {first['reference']} reference, every "
                  f"{first['every']}th frame, {first['images']} images, per-image median scaling)", "", header,
                  "|" + "---|" * (len(metric_names) + 1)]
        for name, row in doc["rows"].items():
            d = next(x for x in row["depth"] if x["sequence"] == seq)
            lines.append(f"| {name} | " + " | ".join(_f(d["model"][m]) for m in metric_names) + " |")
        lines.append("| constant depth | " + " | ".join(_f(first["constant"][m]) for m in metric_names) + " |")
        lines.append("")
    lines += ["Paper (KITTI Eigen split, LiDAR, K (M)):", "", header, "|" + "---|" * (len(metric_names) + 1)]
    for name, vals in doc["paper"].items():
        lines.append(f"| {name} | " + " | ".join(_f(vals[m]) for m in metric_names) + " |")
    lines += ["", "Trajectories with each model (`vo-run`'s front end with the paper's DVO, `ba.enabled=false "
              "tracking.dvo.depth_relative_error=0`; ATE after Sim(3); "
              "snippet ATE of the supplement's protocol: each 5-frame snippet tracked on its own, per-snippet scale):", "",
              "| configuration | " + " | ".join(f"{s['sequence']}: ATE Sim(3) m / failed | snippet ATE m"
                                                for s in next(iter(doc["rows"].values())).get("vo_run", [])) + " |",
              "|---|" + "---|---|" * len(next(iter(doc["rows"].values())).get("vo_run", []))]
    for name, row in doc["rows"].items():
        cells = []
        for run, snip in zip(row.get("vo_run", []), row.get("snippets", []), strict=True):
            cells.append(f"{_f(run['ate_sim3_m'])} / {run['failed']} | {_f(snip['mean_m'], 4)} +- {_f(snip['std_m'], 4)}")
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    lines.append("")
    lines += [f"- {name}: {_run_line(row['run'])}" for name, row in doc["rows"].items()] + [""]
    if doc.get("figure"):
        lines += [f"![Table 1 figures]({Path('reproduction') / doc['figure']})", ""]
    score = {name: _mean([d["model"]["abs_rel"] for d in row["depth"]]) for name, row in doc["rows"].items()}
    worlds = {name: _mean_depth(row["depth"], "model", real=False) for name, row in doc["rows"].items()}
    real = {name: _mean_depth(row["depth"], "model", real=True) for name, row in doc["rows"].items()}

    def order(values: dict[str, float | None]) -> str:
        known = {k: v for k, v in values.items() if v is not None}
        return " < ".join(f"{n} {known[n]:.3f}" for n in sorted(known, key=known.get))

    def better(a: str, b: str) -> str:
        """Whether ``a`` beats ``b`` on the mean abs rel, with ties called as such."""
        x, y = score[a], score[b]
        if abs(x - y) <= TIE * min(x, y):
            return f"too close to call here (within {100 * TIE:.0f} %)"
        return "holds" if x < y else "does not hold here"

    verdicts = []
    paper_four = [n for n in ("baseline", "posecnn", "ddvo", "hybrid") if n in score]
    if len(paper_four) == 4:
        best = min(paper_four, key=score.get)
        runner_up = min((n for n in paper_four if n != "hybrid"), key=score.get)
        hybrid_best = "holds" if best == "hybrid" else "does not hold here"
        if hybrid_best == "holds" or abs(score["hybrid"] - score[best]) <= TIE * score[best]:
            hybrid_best = better("hybrid", runner_up if best == "hybrid" else best)
        verdicts.append(("Table 1: Pose-CNN + DDVO (hybrid) is the best configuration",
                         f"{hybrid_best} (mean abs rel over the evaluation sequences: {order(score)}; held-out worlds "
                         f"alone: {order(worlds)}; real 06 alone: {order(real)})"))
        verdicts.append(("Table 1: DDVO alone is behind Pose-CNN",
                         f"{better('posecnn', 'ddvo')} (ddvo {score['ddvo']:.3f}, posecnn {score['posecnn']:.3f})"))
        verdicts.append(("Table 1: normalisation (posecnn) beats the baseline",
                         f"{better('posecnn', 'baseline')} (posecnn {score['posecnn']:.3f}, baseline "
                         f"{score['baseline']:.3f})"))
        if "posecnn+" in score:
            verdicts.append(("the hybrid's gain over posecnn is DDVO's, not its extra steps",
                             f"{better('hybrid', 'posecnn+')} (hybrid {score['hybrid']:.3f}, posecnn "
                             f"{score['posecnn']:.3f}, posecnn+ {score['posecnn+']:.3f} after the same extra steps)"))
    lines += _verdict_lines(f"configurations are ranked by their mean abs rel over every evaluation sequence above "
                            f"(one seed each: a difference of {100 * TIE:.0f} % or less is called too close).", verdicts)
    return lines, verdicts


def _spearman(a: list[float], b: list[float]) -> float:
    """Spearman's rank correlation (no ties expected; ties get their order of appearance)."""
    import numpy as np

    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    return float(np.corrcoef(ra, rb)[0, 1]) if np.std(ra) > 0 and np.std(rb) > 0 else 0.0


def _section_snippets(doc: dict | None, table1: dict | None) -> tuple[list[str], list[tuple[str, str]]]:
    lines = ["## 4. The supplement's pose protocol: DVO on each 5-frame snippet", ""]
    if doc is None:
        return lines + [f"Not run yet: `{COMMAND} snippets`.", ""], []
    lines += ["Each snippet tracked on its own from its first frame by `vo-run`'s tracker (no graph, no BA, the paper's DVO: depth taken as exact); "
              "alignment: per snippet (first frame, least-squares scale); mean +- std over all snippets.", "",
              "| sequence | depth | snippets | snippet ATE m (mean +- std) | snippets lost | DVO failures |",
              "|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        lines.append(f"| {r['sequence']} | {r['label']} | {r['snippets']} | {_f(r['mean_m'], 4)} +- "
                     f"{_f(r['std_m'], 4)} | {r['lost_snippets']} | {r['dvo_failed_frames']} |")
    lines += ["", "Supplement Table 1 (KITTI odometry, Depth-CNN trained on Cityscapes + KITTI):", "",
              "| method | 09 | 10 |", "|---|---|---|"]
    for name, vals in doc["paper"].items():
        lines.append(f"| {name} | {vals['09'][0]:.3f} +- {vals['09'][1]:.3f} | {vals['10'][0]:.3f} +- {vals['10'][1]:.3f} |")
    lines += ["", f"![snippet ATE]({Path('reproduction') / doc['figure']})", ""]
    verdicts = []
    for seq in dict.fromkeys(r["sequence"] for r in doc["rows"]):
        pairs = []  # (abs rel, snippet ATE) of each Table 1 model on this sequence
        for r in doc["rows"]:
            name = r["label"].removeprefix("table 1: ")
            if r["sequence"] != seq or r["mean_m"] is None or table1 is None or name not in table1["rows"]:
                continue
            depth = next((d for d in table1["rows"][name]["depth"] if d["sequence"] == seq), None)
            if depth is not None:
                pairs.append((depth["model"]["abs_rel"], r["mean_m"], name))
        if len(pairs) >= 3:
            rho = _spearman([p[0] for p in pairs], [p[1] for p in pairs])
            listed = ", ".join(f"{n} {a:.3f} / {m:.4f} m" for a, m, n in sorted(pairs))
            verdicts.append((f"supplement section 2 on {seq}: better depth gives better DVO poses",
                             f"{'holds' if rho > 0.5 else 'does not hold here'}: rank correlation {rho:.2f} between "
                             f"the Table 1 models' abs rel and their snippet ATE ({listed})"))
    lines += _verdict_lines("the claim holds on a sequence where the Table 1 models' abs rel and snippet ATE have a rank "
              "correlation above 0.5 (a better depth map, a better pose).", verdicts)
    return lines, verdicts


def _section_moving(doc: dict | None) -> tuple[list[str], list[tuple[str, str]]]:
    lines = ["## 5. The named failure mode: a moving object (paper section 5.2)", ""]
    if doc is None:
        return lines + [f"Not run yet: `{COMMAND} moving_object`.", ""], []
    clip = doc["clip"]
    lines += [f"Training: posecnn overfits world {clip['world']} ({clip['frames']} frames, camera 2, {clip['steps']} "
              f"steps) with the car (about {100 * clip['car_pixel_share']:.1f} % of the pixels) and without it; both "
              "measured on the frames with the car (per-image median scaling).", "",
              "| model | abs rel on the car | abs rel elsewhere | median predicted / true depth on the car |",
              "|---|---|---|---|"]
    for label, row in doc["training"].items():
        lines.append(f"| {label} | {_f(row['abs_rel_car'])} | {_f(row['abs_rel_rest'])} | {_f(row['depth_ratio_car'])} |")
    lines += ["", "`vo-run` on a held-out world with and without the car (ATE after Sim(3), m; DVO failures):", "",
              "| depth | DVO weights / back end | without the car | with the car |", "|---|---|---|---|"]
    runs = doc["vo_run"]
    for depth in dict.fromkeys(r["depth"] for r in runs):
        for config in dict.fromkeys(r["config"] for r in runs):
            cell = {m: next((r for r in runs if r["depth"] == depth and r["config"] == config
                             and r["moving_object"] == m), None) for m in (False, True)}
            lines.append(f"| {depth} | {config} | " + " | ".join(
                f"{_f(c['ate_sim3_m'])} ({c['failed']})" if c else "-" for c in cell.values()) + " |")
    lines.append("")
    lines += [f"![{name}]({Path('reproduction') / name})" for name in doc.get("figures", [])]
    lines += [""] if doc.get("figures") else []
    verdicts = []
    car = doc["training"].get("trained with the car")
    if car and car["abs_rel_car"] is not None:
        verdicts.append(("section 5.2: a moving object breaks the photometric assumption (its depth is wrong)",
                         f"{'holds' if car['abs_rel_car'] > 1.5 * car['abs_rel_rest'] else 'not seen here'}: abs rel "
                         f"{car['abs_rel_car']:.3f} on the car against {car['abs_rel_rest']:.3f} elsewhere "
                         f"(predicted/true depth on the car {car['depth_ratio_car']:.2f})"))
    ate = {(r["depth"], r["config"], r["moving_object"]): r["ate_sim3_m"] for r in doc["vo_run"]}

    def growth(config: str) -> float | None:
        a, b = ate.get(("gt", config, True)), ate.get(("gt", config, False))
        return None if a is None or not b else a / b

    configs = list(dict.fromkeys(r["config"] for r in doc["vo_run"]))
    huber, lsq = (growth(c) for c in configs[:2]) if len(configs) >= 2 else (None, None)
    if huber is not None and lsq is not None:
        verdicts.append(("vo-run: the robust (Huber) weights limit what the car does to the trajectory (exact depth)",
                         f"{'holds' if huber < lsq else 'not seen here'}: ATE x{huber:.1f} with the car under "
                         f"{configs[0]}, x{lsq:.1f} under {configs[1]}"))
    if len(configs) >= 3 and huber is not None and growth(configs[2]) is not None:
        ba = growth(configs[2])
        verdicts.append(("vo-run: the bundle adjustment (its outlier points dropped) limits it further (exact depth)",
                         f"{'holds' if ba < huber * (1 - TIE) else 'not seen here'}: ATE x{ba:.1f} with the car "
                         f"with the bundle adjustment, x{huber:.1f} without"))
    lines += _verdict_lines("the failure is seen where the car's abs rel is over 1.5x the rest's; in vo-run, a back end "
                            "limits the car where its ATE grows less with the car than the other's (ground-truth "
                            "depth, so that only the car differs).", verdicts)
    return lines, verdicts


UNTESTABLE = [
    ("Table 1 at full scale (KITTI raw Eigen split, 416x128, full width, 10 epochs)",
     "vo-train --config training/configs/posecnn.yaml --out runs/posecnn data.root=/data/kitti_raw "
     "data.eigen_test_split=../shared/data/splits/eigen_test_files.txt schedule.device=cuda (then ddvo.yaml, baseline.yaml, "
     "and hybrid.yaml with model.init_checkpoint=runs/posecnn/checkpoints/step_XXXXXXXX.pt); evaluate with "
     "vo-eval-depth --model runs/hybrid/checkpoints/step_XXXXXXXX.pt --eigen-split "
     "../shared/data/splits/eigen_test_files.txt --raw-root /data/kitti_raw"),
    ("Cityscapes pre-training (the CS+K rows and the supplement's pose table)",
     "vo-train --config training/configs/posecnn.yaml data.source=cityscapes data.root=/data/cityscapes, then "
     "fine-tune on KITTI raw as above with model.init_checkpoint"),
    ("the supplement's pose table on KITTI odometry 09 and 10 (not in ../shared)",
     "python tools/reproduce.py snippets --kitti-root /data/kitti_odometry --real-seqs 09 10"),
]


def write_page(results: Path, page: Path) -> Path:
    """Write the page from every JSON in ``results`` (missing experiments say how to run them)."""
    docs = {name: _load(results, name) for name in ("scale_collapse", "ddvo_vs_dvo", "table1", "snippets",
                                                   "moving_object")}
    quick = any(d and d.get("quick") for d in docs.values())
    lines = ["# Reproducing the paper's claims at small scale", "",
             f"Written by `{COMMAND} all` ({datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, git {_git_revision()}, "
             f"{platform.processor() or platform.machine()}); every number and figure below comes from "
             "`docs/reproduction/*.json` and `*.png`, which that command writes. Wang et al., \"Learning Depth from "
             "Monocular Videos using Direct Methods\", CVPR 2018, and its supplement.", ""]
    if quick:
        lines += ["**This page was written with `--quick` (a tiny budget for the test suite): its figures mean "
                  "nothing.**", ""]
    lines += ["What differs from the paper:", "", "| | paper | here |", "|---|---|---|"]
    lines += [f"| {k} | {a} | {b} |" for k, a, b in DIFFERENCES] + [""]
    verdicts = []
    for section, doc in ((_section_scale, docs["scale_collapse"]), (_section_ddvo, docs["ddvo_vs_dvo"]),
                         (_section_table1, docs["table1"]),
                         (lambda d: _section_snippets(d, docs["table1"]), docs["snippets"]),
                         (_section_moving, docs["moving_object"])):
        body, found = section(doc)
        lines += body
        verdicts += found
    lines += ["## Summary", ""]
    holds = [f"- {c}: {v}" for c, v in verdicts if v.startswith("holds")]
    fails = [f"- {c}: {v}" for c, v in verdicts if not v.startswith("holds")]
    lines += ["Claims that hold here:", ""] + (holds or ["- none measured yet"]) + [""]
    lines += ["Claims that do not hold here, or are not decided by a rule:", ""] + (fails or ["- none"]) + [""]
    lines += ["What this machine cannot test (no KITTI raw beyond one drive, no Cityscapes, no GPU), and the command "
              "a user with the data and a GPU would run:", ""]
    lines += [f"- {what}: `{cmd}`" for what, cmd in UNTESTABLE] + [""]
    page.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(page, "\n".join(lines))
    return page
