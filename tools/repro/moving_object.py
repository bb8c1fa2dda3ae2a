"""Experiment 5 (paper section 5.2's named failure mode): a moving object breaks the photometric
assumption.

``vo-synth --moving-object`` adds a car driving ahead in the next lane; the static world is the
same with or without it (the street and the mover draw from separate random streams), so the
pixels where the two renderings' depths differ are the car. Two measurements:

- Training: the ``posecnn`` configuration overfits one short clip with the car, and the same clip
  without it (same steps); on the clip-with-car frames, each model's depth error inside the car
  and outside it (per-image median scaling over the whole image), and the median ratio of
  predicted to true depth on the car (above 1: the car is pushed away, the classic "hole" of a
  car moving with the camera).
- ``vo-run``: a held-out world with and without the car, ground-truth and shipped-model depth,
  with DVO's Huber weights (the default), without them (plain least squares), and with the
  bundle adjustment on: ATE after Sim(3).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from repro.evaluate import Sequence, vo_run, write_json
from repro.figures import plot_bars
from repro.recipe import Context, RunSpec

TRAIN_WORLD = "91"  # a training id (50-99)
EVAL_WORLD = "04"  # held-out (01-09)
CLIP_FRAMES, CLIP_STEPS = 24, 600
VO_CONFIGS = {"Huber weights (default)": (), "least squares": ("tracking.dvo.huber_delta=0",),
              "bundle adjustment on": ("ba.enabled=true",)}


def _sizes(ctx: Context) -> tuple[int, int, int]:
    """(clip frames, clip steps, evaluation world frames)."""
    return (8, 30, 12) if ctx.quick else (CLIP_FRAMES, CLIP_STEPS, 200)


def _render(root: Path, world: str, frames: int, width: int, height: int, moving: bool) -> Path:
    from vo.data.synth import ensure_sequence

    return ensure_sequence(root, world, frames=frames, width=width, height=height, moving_object=moving,
                           progress=False)


def _car_mask(static: Path, moving: Path, world: str, camera: int = 2) -> list[np.ndarray]:
    """Per frame: the pixels whose rendered depth the car changes (more than 1 cm)."""
    from vo.data.kitti import KittiOdometrySequence

    a = KittiOdometrySequence(static, world, camera=camera, with_depth=True)
    b = KittiOdometrySequence(moving, world, camera=camera, with_depth=True)
    return [(fb.depth > 0) & (np.abs(fb.depth - fa.depth) > 0.01) for fa, fb in zip(a, b, strict=True)]


def region_errors(ckpt: Path, moving: Path, world: str, masks: list[np.ndarray]) -> dict:
    """Abs rel inside and outside the car and the median depth ratio on it (per-image median scaling)."""
    import cv2

    from training.depth_predict import load_predictor
    from vo.data.images import to_rgb
    from vo.data.kitti import KittiOdometrySequence

    predict = load_predictor(ckpt, "cpu")
    inside, outside, ratios, frames = [], [], [], 0
    for frame, mask in zip(KittiOdometrySequence(moving, world, camera=2, with_depth=True), masks, strict=True):
        gt = frame.depth
        inv = predict(to_rgb(frame.image))
        pred = 1.0 / np.maximum(cv2.resize(inv, (gt.shape[1], gt.shape[0]), interpolation=cv2.INTER_LINEAR), 1e-6)
        valid = (gt > 1e-3) & (gt < 80.0)
        if mask.sum() < 20 or not valid.any():
            continue
        pred = pred * np.median(gt[valid]) / np.median(pred[valid])
        rel = np.abs(pred - gt) / np.maximum(gt, 1e-6)
        inside.append(float(rel[valid & mask].mean()))
        outside.append(float(rel[valid & ~mask].mean()))
        ratios.append(float(np.median(pred[valid & mask] / gt[valid & mask])))
        frames += 1
    return {"frames": frames, "abs_rel_car": float(np.mean(inside)) if inside else None,
            "abs_rel_rest": float(np.mean(outside)) if outside else None,
            "depth_ratio_car": float(np.median(ratios)) if ratios else None}


def run(ctx: Context) -> dict:
    """Render, train both clips (resumable), measure, run vo-run, write ``moving_object.json``."""
    frames, steps, world_frames = _sizes(ctx)
    b = ctx.budget
    clip_roots = {m: _render(ctx.cache / f"clip_{'moving' if m else 'static'}_{frames}", TRAIN_WORLD, frames,
                             b.width, b.height, m) for m in (False, True)}
    masks = _car_mask(clip_roots[False], clip_roots[True], TRAIN_WORLD)
    training, checkpoints = {}, {}
    for moving in (True, False):
        label = "trained with the car" if moving else "trained without it"
        spec = RunSpec(f"moving_{'car' if moving else 'static'}", "posecnn.yaml", (
            "data.source=kitti_odometry", f"data.root={clip_roots[moving]}", f"data.sequences=['{TRAIN_WORLD}']",
            "data.cameras=[2]", "data.flip=false", "data.val_sequence=''", "mix.source=''",
            "schedule.validate_every=0", f"schedule.checkpoint_every={steps}"), steps=steps)
        state = ctx.trainer.ensure(spec)
        training[label] = {"run": state.to_dict(),
                           **region_errors(state.last_checkpoint, clip_roots[True], TRAIN_WORLD, masks)}
        checkpoints[label] = state.last_checkpoint
    car_pixels = float(np.mean([m.mean() for m in masks]))
    worlds = {m: _render(ctx.cache / f"{'moving' if m else 'worlds'}_{world_frames}", EVAL_WORLD, world_frames,
                         416, 128, m) for m in (False, True)}
    runs = []
    for moving, root in worlds.items():
        seq = Sequence(f"vo-synth {EVAL_WORLD} {'with' if moving else 'without'} the car", root, EVAL_WORLD, 2, "gt",
                       world_frames)
        for depth in ("gt", "model"):
            for label, overrides in VO_CONFIGS.items():
                row = vo_run(depth, seq, ctx.cache / "vo_run_tmp", overrides)
                runs.append({"moving_object": moving, "config": label, **row})
    doc = {"experiment": "moving_object", "quick": ctx.quick, "budget": b.describe(),
           "clip": {"world": TRAIN_WORLD, "frames": frames, "steps": steps, "car_pixel_share": car_pixels},
           "training": training, "vo_run": runs}
    doc["figures"] = [_bars(ctx.results / "moving_object.png", doc).name,
                      _depth_figure(ctx.results / "moving_object_depth.png", clip_roots[True], masks, checkpoints).name]
    write_json(ctx.results / "moving_object.json", doc)
    return doc


def _bars(path: Path, doc: dict) -> Path:
    """Abs rel on the car and elsewhere for both models; vo-run's ATE with and without the car."""
    training = doc["training"]
    labels = list(training)
    panels = [{"title": "depth on the frames with the car (median scaling)", "ylabel": "abs rel",
               "groups": ["on the car", "elsewhere"],
               "series": [(label, [training[label]["abs_rel_car"], training[label]["abs_rel_rest"]]) for label in labels]}]
    runs = doc["vo_run"]
    groups = list(dict.fromkeys(f"{r['depth']}, {r['config'].split(' (')[0]}" for r in runs))
    series = []
    for moving in (False, True):
        by = {f"{r['depth']}, {r['config'].split(' (')[0]}": r["ate_sim3_m"] for r in runs if r["moving_object"] == moving}
        series.append(("with the car" if moving else "without the car", [by.get(g) for g in groups]))
    panels.append({"title": "vo-run ATE after Sim(3) on a held-out world", "ylabel": "m (log)", "groups": groups,
                   "series": series, "log": True})
    return plot_bars(path, panels, "A moving object (paper section 5.2)")


def _depth_figure(path: Path, clip: Path, masks: list[np.ndarray], checkpoints: dict[str, Path]) -> Path:
    """The clip's frame where the car is largest: image with the car outlined, rendered and predicted inverse depth."""
    import cv2
    import matplotlib.pyplot as plt

    from training.depth_predict import load_predictor
    from vo.data.images import to_rgb
    from vo.data.kitti import KittiOdometrySequence

    index = int(np.argmax([m.sum() for m in masks]))
    frame = list(KittiOdometrySequence(clip, TRAIN_WORLD, camera=2, with_depth=True))[index]
    image = to_rgb(frame.image).copy()
    contours, _ = cv2.findContours(masks[index].astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(image, contours, -1, (255, 0, 0), 1)
    panels = [("frame with the car (outlined)", image, None),
              ("rendered inverse depth", np.where(frame.depth > 0, 1.0 / np.maximum(frame.depth, 1e-6), np.nan), "magma")]
    panels += [(f"predicted inverse depth, {label}", load_predictor(ckpt, "cpu")(to_rgb(frame.image)), "magma")
               for label, ckpt in checkpoints.items()]
    fig, axes = plt.subplots(len(panels), 1, figsize=(6, 1.9 * len(panels)))
    for ax, (title, data, cmap) in zip(axes, panels, strict=True):
        ax.imshow(data, cmap=cmap)
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
