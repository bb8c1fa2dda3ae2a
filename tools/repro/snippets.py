"""Experiment 4 (supplement section 2, its Table 1): DVO on each 5-frame snippet's depth.

Every 5-frame snippet (stride 1) is tracked on its own from its first frame by ``vo-run``'s
tracker (default DVO settings, no pose graph, no bundle adjustment), with ground-truth depth where
the sequence has it, SGBM stereo, the shipped model, and each Table 1 model that has been trained;
the snippet ATE (positions relative to the snippet's first frame, one least-squares scale per
snippet, ``sqrt(sum of squares) / 5``) is averaged over all snippets, as the supplement and
SfMLearner do. The supplement's numbers are KITTI odometry 09 and 10 with a Depth-CNN trained on
Cityscapes + KITTI; ours are the real clip 06 (51 frames) and held-out vo-synth worlds.
"""

from __future__ import annotations

from pathlib import Path

from repro.evaluate import evaluation_sequences, snippet_protocol, write_json
from repro.recipe import Context, run_state
from repro.table1 import specs

PAPER = {  # supplement Table 1: mean +- std of the 5-frame snippet ATE (m)
    "ORB-SLAM (full)": {"09": (0.014, 0.008), "10": (0.012, 0.011)},
    "ORB-SLAM (short)": {"09": (0.064, 0.141), "10": (0.064, 0.130)},
    "Zhou et al.": {"09": (0.063, 0.126), "10": (0.085, 0.115)},
    "Ours (Pose-CNN + DDVO)": {"09": (0.045, 0.108), "10": (0.033, 0.074)},
}


def _depths(ctx: Context) -> dict[str, str]:
    """Depth sources: label -> vo-run depth spec (the trained Table 1 models' exported files)."""
    out = {"ground truth": "gt", "stereo (SGBM)": "stereo", "shipped model": "model"}
    for name, spec in specs(ctx).items():
        state = run_state(spec, ctx.budget, ctx.trainer.runs)
        onnx = state.out / "model.onnx"
        if state.complete and onnx.is_file():
            out[f"table 1: {name}"] = str(onnx)
    return out


def run(ctx: Context) -> dict:
    """Track every snippet with every depth on every sequence; write ``snippets.json`` and a bar chart."""
    sizes = {"worlds": ("01",), "frames": 12} if ctx.quick else {}
    seqs = [s for s in evaluation_sequences(ctx.cache, ctx.kitti_root, real_seqs=ctx.real_seqs, **sizes)
            if s.seq in ("01", "02", *ctx.real_seqs)]
    rows = []
    for seq in seqs:
        for label, spec in _depths(ctx).items():
            if spec == "gt" and seq.reference != "gt":
                continue  # the real clip has no ground-truth depth
            rows.append({"label": label, **snippet_protocol(spec, seq)})
    figure = _figure(ctx.results / "snippets.png", rows)
    doc = {"experiment": "snippets", "quick": ctx.quick, "paper": {k: {s: list(v) for s, v in d.items()}
                                                                    for k, d in PAPER.items()},
           "figure": figure.name, "rows": rows}
    write_json(ctx.results / "snippets.json", doc)
    return doc


def _figure(path: Path, rows: list[dict]) -> Path:
    import matplotlib.pyplot as plt

    seqs = list(dict.fromkeys(r["sequence"] for r in rows))
    fig, axes = plt.subplots(1, len(seqs), figsize=(5.2 * len(seqs), 3.8), squeeze=False)
    for ax, seq in zip(axes[0], seqs, strict=True):
        sel = [r for r in rows if r["sequence"] == seq and r["mean_m"] is not None]
        ax.bar(range(len(sel)), [r["mean_m"] for r in sel], yerr=[r["std_m"] for r in sel], capsize=3)
        ax.set_xticks(range(len(sel)), [r["label"] for r in sel], rotation=35, ha="right", fontsize=8)
        ax.set_title(f"{seq}: 5-frame snippet ATE (mean +- std)", fontsize=10)
        ax.set_ylabel("m (per-snippet scale)")
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
