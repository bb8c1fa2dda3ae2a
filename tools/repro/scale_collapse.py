"""Experiment 1 (paper Fig. 3): the scale of the raw inverse depth without and with eq. 7.

``baseline`` (no normalisation) and ``posecnn`` (eq. 7), same data and budget, each with the scale
anchor off (``optim.scale_anchor_weight=0``, the paper's setting) and on (this project's default,
0.01: a weak pull of each image's mean raw inverse depth towards the sigmoid's middle). The curve is
the mean raw (un-normalised) finest inverse depth per step, as in Fig. 3 (top right); depth quality
at the end is measured on the held-out worlds and the real clip. A run the collapse guard stops
(mean raw inverse depth under 0.02 for 200 steps: the "training breaks" of Fig. 3) keeps its curve
up to that step.
"""

from __future__ import annotations

from repro.evaluate import write_json
from repro.figures import plot_curves
from repro.recipe import Context, RunSpec, read_csv, smoothed
from repro.table1 import measure, specs

RUNS = {  # label -> run (the anchored two are Table 1's runs)
    "baseline, anchor off": RunSpec("baseline_anchor0", "baseline.yaml", ("optim.scale_anchor_weight=0",)),
    "posecnn, anchor off": RunSpec("posecnn_anchor0", "posecnn.yaml", ("optim.scale_anchor_weight=0",)),
}


def _runs(ctx: Context) -> dict[str, RunSpec]:
    table = specs(ctx)
    return {**RUNS, "baseline, anchor 0.01": table["baseline"], "posecnn, anchor 0.01": table["posecnn"]}


def run(ctx: Context) -> dict:
    """Train the four runs (resumable), plot the scale curves and validation depth, write ``scale_collapse.json``."""
    rows, scale_lines, val_lines = {}, [], []
    for label, spec in _runs(ctx).items():
        state = ctx.trainer.ensure(spec)
        log = read_csv(state.out / "train_log.csv")
        steps = [r["step"] for r in log]
        scale = [r["mean_inv_depth"] for r in log]
        scale_lines.append((label, steps, smoothed(scale, 25)))
        val = read_csv(state.out / "val_log.csv") if (state.out / "val_log.csv").is_file() else []
        val_lines.append((label, [r["step"] for r in val], [r.get("depth/abs_rel") for r in val]))
        window = ctx.budget.checkpoint_every
        windows = [sum(scale[i:i + window]) / len(scale[i:i + window]) for i in range(0, len(scale), window)]
        rows[label] = {"run": state.to_dict(), "scale_first": scale[:1], "scale_last": scale[-1:] if scale else [],
                       "scale_windows": windows, "window_steps": window,
                       "scale_min": min(scale) if scale else None, "scale_max": max(scale) if scale else None,
                       "scale_at": {str(int(s)): v for s, v in zip(steps, scale, strict=True) if int(s) % 250 == 0},
                       "validation": val, **measure(ctx, state, trajectories=False)}
    figure = plot_curves(ctx.results / "scale_collapse.png", [
        {"title": "mean raw inverse depth (running mean of 25 steps)", "ylabel": "mean raw inverse depth",
         "log": True, "lines": scale_lines},
        {"title": f"validation world {ctx.budget.val_world}: abs rel (Eigen, median scaling)", "ylabel": "abs rel",
         "lines": val_lines},
    ], "Scale collapse (paper Fig. 3): baseline without eq. 7 against posecnn with it")
    doc = {"experiment": "scale_collapse", "budget": ctx.budget.describe(), "quick": ctx.quick,
           "figure": figure.name, "rows": rows}
    write_json(ctx.results / "scale_collapse.json", doc)
    return doc
