"""Fine-tune a depth model on the user's own frames (``vo-adapt``), resumably, then export it checked.

The paper's self-supervised training, as ``vo-train`` runs it, on one clip: a video file, a folder
of images or a KITTI odometry sequence, with its intrinsics. The starting weights are the
Depth-CNN inside an ONNX file written by ``vo-export`` (by default the shipped
``vo/models/depth.onnx``, rebuilt in torch from its initialisers and checked against
onnxruntime) or a ``vo-train`` checkpoint. The poses come from DDVO (the paper's "DDVO"
configuration: differentiable direct VO on the predicted depth, no Pose-CNN to learn; the ONNX
file holds no Pose-CNN, and a fresh one would first have to learn what DDVO gives from the
start).

Everything lives in a work folder (default: beside ``--out``, ``<out stem>.adapt/``):

    WORK/adapt.json       what is being adapted (inputs, model digest, config) and the loss before
    WORK/calib.txt        the ``fx fy cx cy`` given on the command line (when given as numbers)
    WORK/init.pt          the starting weights as a training checkpoint
    WORK/prepared/        the frames at the training size, static frames removed (``vo-prepare``'s cache)
    WORK/run/             the ``vo-train`` run: checkpoints, train_log.csv, TensorBoard

Every file is written atomically, so a kill at any point loses at most the steps since the last
checkpoint, and running the same command again resumes (``--steps`` may grow; anything else that
changes what is trained is refused: use another work folder or ``--restart``).
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
import torch

from training.checkpoint import save_checkpoint, step_checkpoints
from training.config import TrainConfig, load_train_config
from training.data import Clip, TripletDataset, prepare_cache
from vo.config import config_to_dict
from vo.data.frame import Frame, UnreadableFrame
from vo.data.images import to_rgb
from vo.errors import ConfigError, DataError, ModelError
from vo.geometry import resize_intrinsics
from vo.trajectory_io import atomic_write_text

if TYPE_CHECKING:
    from export.onnx import LoadedDepthNet
    from training.batch import TripletBatch

log = logging.getLogger(__name__)

STATE_NAME = "adapt.json"
STATE_VERSION = 1
#: Triplets (evenly spaced over the clip) on which the photometric loss is measured before and after.
EVAL_TRIPLETS = 64
#: Frames used for the real-image parity check of the export.
PARITY_FRAMES = 4


@dataclass(frozen=True)
class AdaptRequest:
    """What ``vo-adapt`` was asked to do (see ``training/cli_adapt.py`` for each option)."""

    out: Path
    video: Path | None = None
    calib: Path | tuple[float, float, float, float] | None = None
    root: Path | None = None
    seq: str | None = None
    camera: int = 2
    model: Path | None = None
    work: Path | None = None
    steps: int = 1000
    minutes: float = 10.0
    every: int = 1
    max_frames: int = 2000
    batch_size: int = 4
    lr: float = 1e-4
    checkpoint_every: int = 25
    threads: int = 0
    overrides: tuple[str, ...] = ()
    restart: bool = False
    progress: bool = True

    @property
    def work_dir(self) -> Path:
        """``--work``, or ``<out folder>/<out stem>.adapt``."""
        return self.work if self.work is not None else self.out.with_name(f"{self.out.stem}.adapt")


@dataclass(frozen=True)
class AdaptResult:
    """What a ``vo-adapt`` invocation did."""

    out: Path
    work: Path
    frames: int
    triplets: int
    start_step: int
    steps: int
    target_steps: int
    time_limited: bool
    loss_before: float
    loss_after: float
    parity: list[str] = field(default_factory=list)
    stopped_by: str | None = None  # SIGINT or SIGTERM ended this invocation early (with a checkpoint)


def _file_digest(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def starting_weights(path: Path) -> LoadedDepthNet:
    """The Depth-CNN to fine-tune: from an ONNX file of ``vo-export`` or a ``vo-train`` checkpoint."""
    from export.onnx import load_depth_net, load_depth_net_from_onnx

    if path.suffix.lower() == ".onnx":
        return load_depth_net_from_onnx(path)
    return load_depth_net(path)


def _source_identity(request: AdaptRequest) -> dict[str, Any]:
    """The frames the request names, checked before anything is loaded or written: the resolved input
    and its intrinsics (numbers, not a path, so a rewritten calib file counts as another input)."""
    from vo.data.kitti import KittiOdometrySequence
    from vo.data.video import read_pinhole_calibration

    if request.video is not None:
        if not request.video.exists():
            raise DataError(f"{request.video}: video file or image folder not found")
        calib = request.calib
        if calib is None:
            calib = request.video / "calib.txt" if request.video.is_dir() else request.video.with_suffix(".txt")
            if not calib.is_file():
                raise ConfigError(f"{request.video}: needs --calib (a file with one line 'fx fy cx cy', or the four "
                                  f"numbers); there is no {calib} beside it")
            log.info("intrinsics from %s", calib)
        if isinstance(calib, tuple):
            fx, fy, cx, cy = (float(v) for v in calib)
            if not (fx > 0 and fy > 0 and np.isfinite([fx, fy, cx, cy]).all()):
                raise ConfigError(f"--calib {fx} {fy} {cx} {cy}: focal lengths must be positive finite numbers")
        else:
            K = read_pinhole_calibration(calib)
            fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
        return {"video": str(request.video.resolve()), "fx_fy_cx_cy": [fx, fy, cx, cy]}
    if request.root is None or request.seq is None:
        raise ConfigError("give a video file or image folder (with --calib), or a KITTI odometry sequence "
                          "with --root and --seq")
    sequence = KittiOdometrySequence(request.root, request.seq, camera=request.camera)
    return {"kitti_odometry": str(sequence.seq_dir.resolve()), "camera": request.camera,
            "K": np.asarray(sequence.K_full).round(9).tolist()}


def _open_source(request: AdaptRequest, source: dict[str, Any], work: Path) -> Any:
    """The frame reader (``stream()``, ``K_full``, ``native_size``); numbers given as ``--calib`` are
    written to ``WORK/calib.txt`` for it."""
    from vo.data.kitti import KittiOdometrySequence
    from vo.data.video import VideoSequence

    if "video" not in source:
        return KittiOdometrySequence(request.root, request.seq, camera=request.camera)
    calib = request.calib
    if calib is None or isinstance(calib, tuple):
        calib = work / "calib.txt"
        atomic_write_text(calib, " ".join(repr(v) for v in source["fx_fy_cx_cy"]) + "\n")
    return VideoSequence(request.video, calib)


def read_frames(request: AdaptRequest, reader: Any, size: tuple[int, int]) -> tuple[list[np.ndarray], np.ndarray]:
    """Every ``every``-th readable frame of ``reader`` (at most ``max_frames``), RGB uint8 at ``size``
    (width, height), and the intrinsics at that size. Frames are resized as they are read, so a long
    video never sits in memory at full size; unreadable frames are skipped with a warning."""
    K = resize_intrinsics(reader.K_full, reader.native_size, size)
    shrink = size[0] < reader.native_size[0]
    frames: list[np.ndarray] = []
    skipped = 0
    stream: Iterator[Frame | UnreadableFrame] = reader.stream()
    for i, frame in enumerate(stream):
        if len(frames) >= request.max_frames:
            break
        if i % request.every:
            continue
        if isinstance(frame, UnreadableFrame):
            skipped += 1
            log.warning("skipped: %s", frame.error)
            continue
        image = to_rgb(frame.image)
        if (image.shape[1], image.shape[0]) != size:
            image = cv2.resize(image, size, interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
        frames.append(np.ascontiguousarray(image))
    if len(frames) < 3:
        raise DataError(f"{getattr(reader, 'path', getattr(reader, 'seq_dir', 'input'))}: {len(frames)} usable frames "
                        f"(every {request.every}-th, {skipped} unreadable); a triplet needs at least 3")
    log.info("%d frames at %dx%d%s", len(frames), size[0], size[1], f", {skipped} unreadable skipped" if skipped else "")
    return frames, K


def adapt_config(request: AdaptRequest, loaded: LoadedDepthNet, size_hw: tuple[int, int], work: Path) -> TrainConfig:
    """The training config of the adaptation: the model's own loss settings, DDVO poses, the work folder's
    prepared frames, then the request's ``key=value`` overrides."""
    stored = loaded.config if isinstance(loaded.config, dict) else {}
    anchor = stored.get("optim", {}).get("scale_anchor_weight")
    base: dict[str, Any] = {
        "data": {"source": "prepared", "cache_dir": str(work / "prepared"), "height": size_hw[0], "width": size_hw[1],
                 "flip": True, "val_sequence": ""},
        "model": {"width": loaded.width, "pose": "ddvo", "init_checkpoint": str(work / "init.pt")},
        "loss": dict(stored.get("loss", {})),
        "optim": {"lr": request.lr, "lr_decay_at": 0.0, **({} if anchor is None else {"scale_anchor_weight": anchor})},
        "schedule": {"batch_size": request.batch_size, "steps": request.steps, "epochs": 1,
                     "checkpoint_every": request.checkpoint_every, "keep_checkpoints": 2, "log_every": 1,
                     "threads": request.threads, "validate_every": 0},
    }
    try:
        return load_train_config(None, list(request.overrides), base=base)
    except ConfigError as exc:
        raise ConfigError(f"vo-adapt: {exc}") from None


def _identity(request: AdaptRequest, cfg: TrainConfig, model_digest: str, source: dict[str, Any]) -> dict[str, Any]:
    """What must not change between the invocations that share a work folder (the steps, threads and
    checkpoint interval may)."""
    config = config_to_dict(cfg)
    for key in ("steps", "threads", "device", "log_every", "checkpoint_every", "keep_checkpoints"):
        config["schedule"].pop(key)  # how far and how fast, not what is trained
    return {"version": STATE_VERSION, "source": source, "every": request.every, "max_frames": request.max_frames,
            "model_sha256": model_digest, "config": json.loads(json.dumps(config))}


def _differences(saved: dict[str, Any], now: dict[str, Any], prefix: str = "") -> list[str]:
    keys = sorted(set(saved) | set(now))
    out = []
    for key in keys:
        a, b = saved.get(key), now.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            out.append(f"{prefix}{key}: {a!r} -> {b!r}")
    return out


class _Subset:
    """``len`` and ``batch`` of a fixed selection of a dataset's triplets (for the before/after loss)."""

    def __init__(self, dataset: TripletDataset, indices: Sequence[int]) -> None:
        self.dataset, self.indices = dataset, list(indices)

    def __len__(self) -> int:
        return len(self.indices)

    def batch(self, indices: Sequence[int], flips: Sequence[bool]) -> TripletBatch:
        return self.dataset.batch([self.indices[i] for i in indices], flips)


def evaluation_triplets(count: int, limit: int = EVAL_TRIPLETS) -> list[int]:
    """Up to ``limit`` triplet indices spread evenly over ``count``."""
    if count <= limit:
        return list(range(count))
    return sorted({int(round(i)) for i in np.linspace(0, count - 1, limit)})


def photometric_loss_on(cfg: TrainConfig, dataset: TripletDataset, indices: Sequence[int],
                        depth_state: dict[str, torch.Tensor]) -> float:
    """Mean photometric loss (paper eq. 15, DDVO poses) of ``depth_state`` on the triplets ``indices``."""
    from training.nets import DepthNet
    from training.trainer import build_models, evaluate_loss

    depth_net, strategy = build_models(cfg)
    if not isinstance(depth_net, DepthNet):
        raise ModelError("the adaptation needs a DepthNet")
    depth_net.load_state_dict(depth_state)
    return evaluate_loss(depth_net, strategy, _Subset(dataset, indices), cfg.loss, torch.device("cpu"))["photometric"]


def _reset(work: Path) -> None:
    """Delete a work folder written by vo-adapt (never a folder without its ``adapt.json``)."""
    if not work.exists():
        return
    if not (work / STATE_NAME).is_file():
        raise ConfigError(f"{work}: --restart deletes only a vo-adapt work folder, and this one has no {STATE_NAME}")
    shutil.rmtree(work)


def run_adapt(request: AdaptRequest) -> AdaptResult:
    """Fine-tune, resumably, and export with the parity check (see the module docstring)."""
    from export.onnx import export_depth_onnx, load_depth_net
    from training.data.prepare import load_prepared_frame
    from training.trainer import train
    from vo.depth import DEFAULT_MODEL_PATH

    if request.steps < 1 or request.every < 1 or request.max_frames < 3 or request.batch_size < 1:
        raise ConfigError("--steps, --every and --batch-size must be at least 1, --max-frames at least 3")
    if request.minutes < 0 or not math.isfinite(request.minutes):
        raise ConfigError(f"--minutes must be a non-negative number (0 = no limit), got {request.minutes}")
    if request.out.suffix.lower() != ".onnx":
        raise ConfigError(f"--out {request.out}: the adapted model is written as ONNX; give a path ending in .onnx")
    source = _source_identity(request)
    model_path = Path(request.model or DEFAULT_MODEL_PATH)
    loaded = starting_weights(model_path)
    work = request.work_dir.resolve()
    cfg = adapt_config(request, loaded, loaded.input_size, work)
    size_hw = (cfg.data.height, cfg.data.width)
    identity = _identity(request, cfg, _file_digest(model_path), source)

    if request.restart:
        _reset(work)
    state_path = work / STATE_NAME
    state: dict[str, Any] = {}
    if state_path.is_file():
        try:
            state = json.loads(state_path.read_text())
        except ValueError as exc:
            raise ConfigError(f"{state_path}: unreadable ({exc}); use --restart or another --work") from None
        changed = _differences(state.get("identity", {}), identity)
        if changed:
            raise ConfigError(f"{state_path}: this work folder adapts something else ({'; '.join(changed[:4])}); "
                              "use another --work, or --restart to discard it")
    elif work.exists() and any(work.iterdir()):
        raise ConfigError(f"{work}: exists and is not a vo-adapt work folder (no {STATE_NAME}); choose another --work")
    else:
        state = {"identity": identity, "invocations": []}
        work.mkdir(parents=True, exist_ok=True)
        atomic_write_text(state_path, json.dumps(state, indent=2))

    cache = work / "prepared"
    if not (cache / "index.json").is_file():
        frames, K = read_frames(request, _open_source(request, source, work), (size_hw[1], size_hw[0]))
        clip = Clip("adapt/input", len(frames), lambda i: frames[i], K)
        prepare_cache([clip], cache, size_hw=size_hw, min_flow_px=cfg.data.min_flow_px, progress=request.progress)
        del frames
    dataset = TripletDataset(cache)
    num_frames = sum(len(c.frame_paths) for c in dataset.clips)
    if len(dataset) < cfg.schedule.batch_size:
        raise DataError(f"{cache}: {len(dataset)} triplets of moving frames, fewer than one batch "
                        f"({cfg.schedule.batch_size}); give more frames or a smaller --batch-size")
    init_path = work / "init.pt"
    if not init_path.is_file():
        save_checkpoint(init_path, {"depth_net": loaded.net.state_dict(), "pose_net": None, "width": loaded.width,
                                    "input_size": list(size_hw), "config": loaded.config,
                                    "git_revision": loaded.git_revision, "step": loaded.step})
    if "loss_before" not in state:
        state["eval_triplets"] = evaluation_triplets(len(dataset))
        state["loss_before"] = photometric_loss_on(cfg, dataset, state["eval_triplets"], loaded.net.state_dict())
        atomic_write_text(state_path, json.dumps(state, indent=2))

    run_dir = work / "run"
    existing = step_checkpoints(run_dir / "checkpoints")
    start_step = existing[-1][0] if existing else 0
    if start_step:
        log.info("resuming from step %d (%s)", start_step, existing[-1][1])
    summary = train(cfg, run_dir, resume=True, progress=request.progress,
                    time_limit_s=request.minutes * 60.0 if request.minutes > 0 else None)
    final = summary.checkpoint or step_checkpoints(run_dir / "checkpoints")[-1][1]
    trained = load_depth_net(final)
    after = photometric_loss_on(cfg, dataset, state["eval_triplets"], trained.net.state_dict())
    real = np.stack([load_prepared_frame(p, size_hw) for p in dataset.clips[0].frame_paths[:PARITY_FRAMES]])
    checks = export_depth_onnx(trained, request.out, real_images=real)
    state["invocations"].append({"start_step": start_step, "end_step": summary.steps, "target_steps": cfg.schedule.steps,
                                 "time_limited": summary.time_limited, "stopped_by": summary.stopped_by,
                                 "loss_after": after,
                                 "out": str(request.out), "checkpoint": str(final)})
    atomic_write_text(state_path, json.dumps(state, indent=2))
    return AdaptResult(out=request.out, work=work, frames=num_frames, triplets=len(dataset), start_step=start_step,
                       steps=summary.steps, target_steps=cfg.schedule.steps, time_limited=summary.time_limited,
                       stopped_by=summary.stopped_by,
                       loss_before=float(state["loss_before"]), loss_after=after,
                       parity=[c.describe() for c in checks])
