"""Experiment 3 (paper Table 1, small): baseline, posecnn, ddvo and hybrid at one budget.

Each configuration trains from scratch for the budget's steps, except the hybrid, which starts
from the posecnn run and fine-tunes for ``budget.hybrid_steps`` (the paper's 10 + 2 epochs, in
the same ratio). ``posecnn+`` continues the posecnn run for the same extra steps with its own
Pose-CNN: the control that says whether the hybrid's gain is DDVO's or just more steps. Every
model is measured on the held-out vo-synth worlds and the real clip 06 (depth against rendered
depth and SGBM stereo, each beside a constant depth), with the supplement's 5-frame snippet
protocol, and with whole ``vo-run`` trajectories (ATE after Sim(3)).
"""

from __future__ import annotations

from pathlib import Path

from repro.evaluate import (
    depth_metrics,
    evaluation_sequences,
    export_model,
    snippet_protocol,
    vo_run,
    write_json,
)
from repro.figures import plot_bars
from repro.recipe import Context, RunSpec, RunState, cached

#: Paper Table 1 (KITTI Eigen split, trained on KITTI raw "K (M)", 416x128, full-width networks).
PAPER = {
    "baseline": {"abs_rel": 0.213, "sq_rel": 3.770, "rmse": 6.925, "rmse_log": 0.294, "a1": 0.758, "a2": 0.909, "a3": 0.958},
    "posecnn": {"abs_rel": 0.155, "sq_rel": 1.193, "rmse": 5.613, "rmse_log": 0.229, "a1": 0.797, "a2": 0.935, "a3": 0.975},
    "ddvo": {"abs_rel": 0.159, "sq_rel": 1.347, "rmse": 5.789, "rmse_log": 0.234, "a1": 0.796, "a2": 0.933, "a3": 0.973},
    "hybrid": {"abs_rel": 0.151, "sq_rel": 1.257, "rmse": 5.583, "rmse_log": 0.228, "a1": 0.810, "a2": 0.936, "a3": 0.974},
}
CONFIGS = ("baseline", "posecnn", "ddvo", "hybrid", "posecnn+")


def specs(ctx: Context) -> dict[str, RunSpec]:
    """The runs of the table (the scale-collapse experiment shares ``baseline`` and ``posecnn``)."""
    extra = ctx.budget.hybrid_steps
    return {
        "baseline": RunSpec("baseline", "baseline.yaml"),
        "posecnn": RunSpec("posecnn", "posecnn.yaml"),
        "ddvo": RunSpec("ddvo", "ddvo.yaml"),
        "hybrid": RunSpec("hybrid", "hybrid.yaml", steps=extra, init_from="posecnn"),
        "posecnn+": RunSpec("posecnn_plus", "posecnn.yaml", steps=extra, init_from="posecnn"),
    }


def measure(ctx: Context, state: RunState, *, trajectories: bool = True) -> dict:
    """Depth on every evaluation sequence; with ``trajectories`` also the snippet protocol and vo-run."""
    seqs = evaluation_sequences(ctx.cache, ctx.kitti_root, real_seqs=ctx.real_seqs, **_eval_sizes(ctx))
    ckpt = state.last_checkpoint
    out = {"depth": [cached(state, f"depth_{s.seq}", lambda s=s: depth_metrics(ckpt, s)) for s in seqs]}
    if trajectories:
        onnx = export_model(ckpt, state.out / "model.onnx")
        track = [s for s in seqs if s.seq in ("01", "02", *ctx.real_seqs)]
        out["snippets"] = [cached(state, f"snippets_{s.seq}", lambda s=s: snippet_protocol(str(onnx), s))
                           for s in track]
        out["vo_run"] = [cached(state, f"vo_run_{s.seq}", lambda s=s: vo_run(str(onnx), s, state.out / f"vo_run_{s.seq}"))
                         for s in track]
    return out


def _eval_sizes(ctx: Context) -> dict:
    return {"worlds": ("01",), "frames": 12} if ctx.quick else {}


def run(ctx: Context) -> dict:
    """Train what is missing, measure every configuration, write ``table1.json``."""
    rows = {}
    for name, spec in specs(ctx).items():
        state = ctx.trainer.ensure(spec)
        rows[name] = {"run": state.to_dict(), **measure(ctx, state)}
    doc = {"experiment": "table1", "budget": ctx.budget.describe(), "quick": ctx.quick,
           "hybrid_split": f"posecnn {ctx.budget.steps} steps, then {ctx.budget.hybrid_steps} hybrid steps "
                           f"(posecnn+: the same {ctx.budget.hybrid_steps} steps with the Pose-CNN)",
           "paper": PAPER, "rows": rows}
    doc["figure"] = figure(ctx.results / "table1.png", doc).name
    write_json(ctx.results / "table1.json", doc)
    return doc


def figure(path: Path, doc: dict) -> Path:
    """Abs rel per evaluation sequence and configuration (a constant depth dashed), and the
    snippet ATE and full ATE of each configuration's trajectories."""
    rows = doc["rows"]
    seqs = list(dict.fromkeys(d["sequence"] for row in rows.values() for d in row["depth"]))

    def per_seq(row: dict, key: str, values: str = "model") -> list[float | None]:
        by = {d["sequence"]: d[values]["abs_rel"] for d in row["depth"]}
        return [by.get(s) for s in seqs]

    first = next(iter(rows.values()))
    panels = [{"title": "single-image depth: abs rel (median scaling)", "ylabel": "abs rel", "groups": seqs,
               "series": [(name, per_seq(row, "abs_rel")) for name, row in rows.items()],
               "lines": [("constant depth", per_seq(first, "abs_rel", "constant"))]}]
    tracked = [r["sequence"] for r in first.get("vo_run", [])]
    if tracked:
        panels.append({"title": "5-frame snippet ATE (per-snippet scale)", "ylabel": "m", "groups": tracked,
                       "series": [(name, [s["mean_m"] for s in row.get("snippets", [])]) for name, row in rows.items()]})
        panels.append({"title": "vo-run ATE after Sim(3)", "ylabel": "m", "groups": tracked,
                       "series": [(name, [r["ate_sim3_m"] for r in row.get("vo_run", [])]) for name, row in rows.items()]})
    return plot_bars(path, panels, "The four configurations at one budget (paper Table 1, small)")

