"""What every experiment measures a model with: depth against a reference (beside a constant
depth), the supplement's 5-frame snippet pose protocol, and whole ``vo-run`` trajectories.

Evaluation data is never training data: vo-synth worlds 01-09 (training uses 50-99 only) rendered
at the pipeline's 416x128, and the real KITTI odometry clip 06 (camera 0) against SGBM stereo.
"""

from __future__ import annotations

import contextlib
import io
import itertools
import json
import shutil
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vo.data.frame import Frame
from vo.depth.base import DepthMap, DepthSource

EVAL_WORLDS = ("01", "02", "03")  # held-out vo-synth worlds (never training: those are 50-99)
EVAL_FRAMES = 200
REAL_SEQ, REAL_CAMERA = "06", 0
DEPTH_EVERY = 5  # every 5th frame of each evaluation sequence for the depth metrics
METRICS = ("abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3")


@dataclass(frozen=True)
class Sequence:
    """An evaluation sequence: KITTI-layout root, id, camera and what its depth is compared with."""

    name: str
    root: Path
    seq: str
    camera: int
    reference: str  # gt (rendered depth, Eigen protocol) or stereo (SGBM, dense protocol)
    frames: int = 0  # 0: all


def eval_world_root(cache: Path, frames: int = EVAL_FRAMES) -> Path:
    return cache / f"worlds_{frames}"


def evaluation_sequences(cache: Path, kitti_root: Path | None, worlds: tuple[str, ...] = EVAL_WORLDS,
                         frames: int = EVAL_FRAMES, real_seqs: tuple[str, ...] = (REAL_SEQ,)) -> list[Sequence]:
    """The held-out worlds (rendered into ``cache`` on first use) and, where it exists, the real clip."""
    from vo.data.synth import ensure_sequence

    root = eval_world_root(cache, frames)
    out = []
    for world in worlds:
        ensure_sequence(root, world, frames=frames, progress=False)
        out.append(Sequence(f"vo-synth {world}", root, world, 2, "gt", frames))
    if kitti_root is not None:
        out += [Sequence(f"KITTI {seq} (real)", kitti_root, seq, REAL_CAMERA, "stereo") for seq in real_seqs]
    return out


def depth_metrics(model: Path, seq: Sequence, every: int = DEPTH_EVERY, *, grey: bool = False) -> dict:
    """Single-image depth of ``model`` (checkpoint or ONNX) on ``seq``, per-image median scaling,
    with a constant depth's figures under the same protocol (``vo-eval-depth``'s evaluation).
    ``grey`` feeds the model each image converted to grey (three equal channels, as ``vo-run``
    feeds KITTI's grey cameras)."""
    from training.depth_eval import evaluate_with_baseline, odometry_samples
    from training.depth_predict import load_predictor

    samples = odometry_samples(seq.root, seq.seq, camera=seq.camera, reference=seq.reference, every=every)
    protocol = "dense" if seq.reference == "stereo" else "eigen"
    predict = load_predictor(model, "cpu")
    if grey:
        import cv2

        from vo.data.images import to_rgb

        colour = predict

        def predict(image):  # noqa: ANN001, ANN202 - the predictor's own signature
            return colour(to_rgb(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)))

    result = evaluate_with_baseline(samples, predict, protocol=protocol)
    return metrics_summary(result, seq.name, protocol, seq.reference, every=every, **({"grey": True} if grey else {}))


def metrics_summary(result, name: str, protocol: str, reference: str, **extra) -> dict:  # noqa: ANN001
    """The JSON form of an ``evaluate_with_baseline`` result: the model's and the constant's metrics."""
    return {"sequence": name, "protocol": protocol, "reference": reference, **extra, "images": result.count,
            "alignment": "per-image median scaling", "model": result.mean.to_dict(), "constant": result.constant.to_dict()}


def export_model(checkpoint: Path, out: Path) -> Path:
    """``vo-export CHECKPOINT --out OUT`` (with its parity check); reused when newer than the checkpoint."""
    from export.cli_export import main as export_main

    if out.is_file() and out.stat().st_mtime >= checkpoint.stat().st_mtime:
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    with _quiet():
        code = export_main([str(checkpoint), "--out", str(out), "--no-progress", "--runs", "1"])
    if code:
        raise RuntimeError(f"vo-export {checkpoint} exited {code}")
    return out


@contextlib.contextmanager
def _quiet() -> Iterator[io.StringIO]:
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        yield buf


def vo_run(depth: str, seq: Sequence, out: Path, overrides: tuple[str, ...] = ()) -> dict:
    """``vo-run``'s front end with the paper's DVO (``ba.enabled=false`` and
    ``tracking.dvo.depth_relative_error=0`` unless ``overrides`` say otherwise: the paper's pipeline
    has no bundle adjustment and takes the depth as exact) on ``seq`` with ``depth`` (model, gt, stereo or an .onnx
    path): ATE after Sim(3), the snippet ATE of the whole trajectory, DVO failures."""
    from bench import vo_run_in_process

    argv = ["--root", str(seq.root), "--seq", seq.seq, "--camera", str(seq.camera), "--depth", depth,
            "--no-progress", "--rerun", "off", *(["--max-frames", str(seq.frames)] if seq.frames else []),
            "ba.enabled=false", "tracking.dvo.depth_relative_error=0", *overrides]
    wall, info = vo_run_in_process(argv, out)
    ev = info.get("evaluation") or {}
    shutil.rmtree(out, ignore_errors=True)
    return {"sequence": seq.name, "depth": depth, "frames": int(info["num_frames"]),
            "failed": int(info["num_failed_frames"]), "ate_sim3_m": ev.get("ate_rmse_m[sim3]"),
            "snippet_ate_m": ev.get("snippet_ate_mean_m[5-frame,per-snippet-scale]"),
            "path_m": ev.get("gt_path_length_m"), "wall_s": wall, "overrides": list(overrides)}


# ---------------------------------------------------------------- the supplement's pose protocol


class _ListSource:
    """A FrameSource over frames already read (one snippet)."""

    def __init__(self, frames: list[Frame], native_size: tuple[int, int]) -> None:
        self.frames = frames
        self.native_size = native_size
        self.gt = None

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[Frame]:
        return iter(self.frames)

    def stream(self) -> Iterator[Frame]:
        return iter(self.frames)


@dataclass
class _CachedDepth:
    """A depth source that predicts each frame once (a frame is in up to five snippets)."""

    inner: DepthSource
    cache: dict[tuple[int, tuple[int, ...]], DepthMap] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.name = self.inner.name
        self.needs_gt_depth = self.inner.needs_gt_depth
        self.needs_stereo = self.inner.needs_stereo

    def predict(self, frame: Frame) -> DepthMap:
        key = (frame.index, frame.image.shape)
        if key not in self.cache:
            self.cache[key] = self.inner.predict(frame)
        return self.cache[key]


def snippet_protocol(depth: str, seq: Sequence, length: int = 5, stride: int = 1) -> dict:
    """The supplement's section 2: DVO (vo-run's tracker, default config, no graph, no BA, the
    depth taken as exact as in the paper: ``tracking.dvo.depth_relative_error=0``) on the
    depth of each ``length``-frame snippet, each snippet tracked on its own from its first frame;
    the snippet ATE (per-snippet scale, :mod:`vo.eval.snippet`) averaged over all snippets."""
    from vo.config import load_config
    from vo.data.kitti import KittiOdometrySequence
    from vo.depth import depth_requirements, make_depth_source
    from vo.eval.snippet import snippet_error
    from vo.pipeline import run_pipeline
    from vo.run_config import RunConfig

    needs_gt, needs_stereo = depth_requirements(depth)
    source = KittiOdometrySequence(seq.root, seq.seq, camera=seq.camera, with_right=needs_stereo, with_depth=needs_gt)
    n = len(source) if not seq.frames else min(seq.frames, len(source))
    frames = list(itertools.islice(iter(source), n))
    config = load_config(RunConfig, None, ['rerun.mode="off"', "graph.enabled=false", "ba.enabled=false",
                                           "tracking.dvo.depth_relative_error=0"])
    depth_source = _CachedDepth(make_depth_source(depth, stereo=config.depth.stereo))
    errors, failed_frames, lost = [], 0, 0
    for start in range(0, n - length + 1, stride):
        result = run_pipeline(_ListSource(frames[start:start + length], source.native_size), depth_source, config,
                              progress=False)
        if len(result.frames) < length or result.failure is not None or result.gt is None:
            lost += 1
            continue
        failed_frames += int(np.sum(~result.frames.column("dvo_ok")[1:]))  # the first frame is the origin
        errors.append(snippet_error(result.gt.T_world_cam[:, :3, 3], result.est.T_world_cam[:, :3, 3]))
    errors_arr = np.asarray(errors)
    return {"sequence": seq.name, "depth": depth, "snippets": len(errors), "length": length, "stride": stride,
            "alignment": "per-snippet (first frame, least-squares scale)",
            "mean_m": float(errors_arr.mean()) if errors else None, "std_m": float(errors_arr.std()) if errors else None,
            "lost_snippets": lost, "dvo_failed_frames": failed_frames}


def write_json(path: Path, doc: dict) -> Path:
    from vo.trajectory_io import atomic_write_text

    path.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path, json.dumps(doc, indent=2, default=float))
    return path
