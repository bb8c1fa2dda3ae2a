"""Experiment 2 (supplement Fig. 1): differentiable DVO against the same DVO with its pose detached.

Both runs overfit one short synthetic clip (a training world, one camera, no flips, no mix) from
scratch with the ``ddvo`` configuration; the only difference is ``model.ddvo.differentiable``: on,
the loss's gradient reaches the depth also through DDVO's pseudo-inverse; off, the pose is a
constant of the loss (the supplement's EM-style "DVO"). Curves: the training loss per step, and
the depth error on the clip's own frames against its rendered depth at every checkpoint; the last
checkpoints' inverse depth of one frame beside the rendered one.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from repro.evaluate import Sequence, depth_metrics, write_json
from repro.figures import plot_curves
from repro.recipe import Context, RunSpec, read_csv, smoothed

CLIP_WORLD = "90"  # a training id (50-99): the clip is what is trained on
CLIP_FRAMES = 24
CLIP_STEPS = 600


def _clip(ctx: Context) -> tuple[int, int]:
    return (8, 40) if ctx.quick else (CLIP_FRAMES, CLIP_STEPS)


def _specs(ctx: Context) -> dict[str, RunSpec]:
    frames, steps = _clip(ctx)
    clip = ("data.sequences=['" + CLIP_WORLD + "']", "data.cameras=[2]", f"data.synth_frames={frames}",
            "data.flip=false", "data.val_sequence=''", "mix.source=''", "schedule.validate_every=0")
    every = max(1, steps // 12)
    return {
        "DDVO": RunSpec("overfit_ddvo", "ddvo.yaml", (*clip, f"schedule.checkpoint_every={every}"), steps=steps),
        "DVO (pose detached)": RunSpec("overfit_dvo", "ddvo.yaml",
                                       (*clip, f"schedule.checkpoint_every={every}", "model.ddvo.differentiable=false"),
                                       steps=steps),
    }


def _clip_sequence(ctx: Context) -> Sequence:
    """The clip as the trainer rendered it (training size, the synthetic cache)."""
    from vo.data.synth import ensure_sequence

    frames, _ = _clip(ctx)
    b = ctx.budget
    # The trainer renders a training world with seed int(world) (training.data.clips); the default
    # seed would render (and leave in the shared cache) a different world under the same id.
    root = ensure_sequence(b.synthetic_root(), CLIP_WORLD, frames=frames, width=b.width, height=b.height,
                           seed=int(CLIP_WORLD), progress=False)
    return Sequence(f"vo-synth {CLIP_WORLD} (the training clip)", root, CLIP_WORLD, 2, "gt", frames)


def run(ctx: Context) -> dict:
    """Train both runs (resumable), measure every checkpoint on the clip, plot, write ``ddvo_vs_dvo.json``."""
    rows, loss_lines, depth_lines, finals = {}, [], [], {}
    clip = None
    for label, spec in _specs(ctx).items():
        state = ctx.trainer.ensure(spec)
        clip = clip or _clip_sequence(ctx)
        log = read_csv(state.out / "train_log.csv")
        loss_lines.append((label, [r["step"] for r in log], smoothed([r["total"] for r in log], 10)))
        curve = []
        for step, path in state.checkpoints:
            m = depth_metrics(path, clip, every=1)
            curve.append({"step": step, "abs_rel": m["model"]["abs_rel"], "a1": m["model"]["a1"],
                          "constant_abs_rel": m["constant"]["abs_rel"]})
        depth_lines.append((label, [c["step"] for c in curve], [c["abs_rel"] for c in curve]))
        finals[label] = state.last_checkpoint
        rows[label] = {"run": state.to_dict(), "loss_first": log[0]["total"] if log else None,
                       "loss_last_mean10": float(np.mean([r["total"] for r in log[-10:]])) if log else None,
                       "loss_curve": {"step": loss_lines[-1][1], "loss_mean10": [float(x) for x in loss_lines[-1][2]]},
                       "depth_curve": curve, "final": curve[-1] if curve else None}
    constant = rows[next(iter(rows))]["final"]["constant_abs_rel"] if rows else None
    if constant is not None:
        depth_lines.append(("constant depth", [c["step"] for c in rows[next(iter(rows))]["depth_curve"]],
                            [constant] * len(rows[next(iter(rows))]["depth_curve"])))
    figure = plot_curves(ctx.results / "ddvo_vs_dvo.png", [
        {"title": "training loss (running mean of 10 steps)", "ylabel": "loss", "lines": loss_lines},
        {"title": "abs rel on the clip's frames (rendered depth, median scaling)", "ylabel": "abs rel",
         "lines": depth_lines},
    ], "Differentiable DVO against non-differentiable DVO, overfitting one clip (supplement Fig. 1)")
    depths = _depth_figure(ctx.results / "ddvo_vs_dvo_depth.png", clip, finals) if clip is not None else None
    doc = {"experiment": "ddvo_vs_dvo", "budget": ctx.budget.describe(), "quick": ctx.quick,
           "clip": {"world": CLIP_WORLD, "frames": _clip(ctx)[0], "camera": 2, "steps": _clip(ctx)[1]},
           "figures": [figure.name] + ([depths.name] if depths else []), "rows": rows}
    write_json(ctx.results / "ddvo_vs_dvo.json", doc)
    return doc


def _depth_figure(path: Path, clip: Sequence, checkpoints: dict[str, Path]) -> Path:
    """The middle frame: its image, rendered inverse depth, and each run's predicted inverse depth."""
    import matplotlib.pyplot as plt

    from training.depth_eval import odometry_samples
    from training.depth_predict import load_predictor

    samples = list(odometry_samples(clip.root, clip.seq, camera=clip.camera, reference="gt"))
    image, depth = samples[len(samples) // 2]
    inv_gt = np.where(depth > 0, 1.0 / np.maximum(depth, 1e-6), np.nan)
    panels = [("image", image, None), ("rendered inverse depth", inv_gt, "magma")]
    for label, ckpt in checkpoints.items():
        panels.append((label, load_predictor(ckpt, "cpu")(image), "magma"))
    fig, axes = plt.subplots(len(panels), 1, figsize=(6, 1.9 * len(panels)))
    for ax, (title, data, cmap) in zip(axes, panels, strict=True):
        ax.imshow(data, cmap=cmap)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
