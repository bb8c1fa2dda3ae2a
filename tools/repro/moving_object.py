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
    training = {}
    for moving in (True, False):
        label = "trained with the car" if moving else "trained without it"
        spec = RunSpec(f"moving_{'car' if moving else 'static'}", "posecnn.yaml", (
            "data.source=kitti_odometry", f"data.root={clip_roots[moving]}", f"data.sequences=['{TRAIN_WORLD}']",
            "data.cameras=[2]", "data.flip=false", "data.val_sequence=''", "mix.source=''",
            "schedule.validate_every=0", f"schedule.checkpoint_every={steps}"), steps=steps)
        state = ctx.trainer.ensure(spec)
        training[label] = {"run": state.to_dict(),
                           **region_errors(state.last_checkpoint, clip_roots[True], TRAIN_WORLD, masks)}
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
    write_json(ctx.results / "moving_object.json", doc)
    return doc
