"""The training loop: one step = one batch of triplets per process, Adam on the Depth-CNN (and Pose-CNN).

Per step (paper section 4, eq. 15): ``compute_losses`` (Depth-CNN, normalisation, pose strategy,
bidirectional appearance + smoothness), plus the scale anchor (``optim.scale_anchor_weight``, not
in the paper), guards (NaN/Inf names the term; depth collapse; sigmoid saturation), backward, Adam. Logged per step to ``OUT/train_log.csv`` and TensorBoard (``OUT/tb``): every loss term and
the mean raw inverse depth (the scale curve of the paper's Fig. 3). With ``augment.enabled`` the
networks see photometrically augmented frames and the loss the original ones
(:mod:`training.augment`); with ``mix.source`` a second data source is repeated into every epoch
(:class:`training.data.MixedTripletDataset`).

Reproducible and resumable: the data order of epoch ``e`` is a pure function of ``(seed, e)``
(:func:`training.data.epoch_order`) and the position inside it follows from the step, so a
checkpoint (model, optimiser, RNG states, step, collapse counter; written atomically) restores
exactly the state of an uninterrupted run, even after ``kill -9``. With ``deterministic`` the
resumed run is bit-identical on CPU.

Distributed: under ``torchrun`` every rank takes its slice of the same global batch order, the
networks are wrapped in ``DistributedDataParallel``, rank 0 writes logs and checkpoints, and at
the end all ranks compare a digest of their weights.
"""

from __future__ import annotations

import contextlib
import csv
import hashlib
import io
import json
import logging
import os
import random
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel
from tqdm import tqdm

from training.augment import augment_batch, augmentation_rng
from training.checkpoint import (
    capture_rng_state,
    checkpoint_name,
    load_checkpoint,
    prune_checkpoints,
    restore_rng_state,
    save_checkpoint,
    step_checkpoints,
)
from training.config import TrainConfig
from training.data import MixedTripletDataset, TripletDataset, epoch_order, shard
from training.data.build import (
    cache_dir_for,
    check_data_config,
    mix_data_config,
    prepare_from_config,
    validation_root,
)
from training.distributed import (
    DistContext,
    all_gather_strings,
    all_reduce_sum,
    barrier,
    init_distributed,
    shutdown,
)
from training.guards import (
    CollapseDetector,
    NonFiniteLossError,
    SaturationDetector,
    TrainingError,
    non_finite_gradients,
    non_finite_terms,
    nonfinite_message,
)
from training.model import LossConfig, PoseStrategy, build_strategy, compute_losses
from training.nets import DepthNet, PoseNet
from training.nets.depth import INV_DEPTH_MIN, INV_DEPTH_SCALE
from training.validation import load_validation_set, validate
from vo.config import config_to_dict, git_revision, save_run_config
from vo.errors import ConfigError, DataError, ModelError
from vo.stop_flag import StopFlag
from vo.trajectory_io import atomic_write_text

log = logging.getLogger(__name__)

BASE_COLUMNS = ("step", "epoch", "total", "photometric", "smoothness", "mean_inv_depth")


@dataclass(frozen=True)
class TrainSummary:
    """What a finished run reports (also written to ``OUT/summary.json`` by rank 0)."""

    out_dir: Path
    steps: int
    checkpoint: Path | None
    last: dict[str, float] = field(default_factory=dict)
    validation: dict[str, float] = field(default_factory=dict)
    weight_digests: list[str] = field(default_factory=list)
    time_limited: bool = False  # stopped by ``time_limit_s`` before the configured steps (resume to go on)
    stopped_by: str | None = None  # SIGINT or SIGTERM stopped it (with a checkpoint; resume to go on)


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch (all devices)."""
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def configure_determinism(enabled: bool, device: torch.device) -> None:
    """``torch.use_deterministic_algorithms``; on CUDA some backward kernels (replication padding,
    grid_sample) have no deterministic version, so there torch warns instead of failing."""
    if not enabled:
        return
    os.environ.setdefault("CUBLAS_WORKSPACE_CONFIG", ":4096:8")
    torch.use_deterministic_algorithms(True, warn_only=device.type == "cuda")
    torch.backends.cudnn.deterministic = True
    torch.backends.cudnn.benchmark = False


def check_config(cfg: TrainConfig) -> None:
    """Refuse combinations that cannot train, before any data is prepared (data keys: ``check_data_config``)."""
    check_data_config(cfg.data)
    mix_data_config(cfg.data, cfg.mix)
    if cfg.model.pose == "hybrid" and not cfg.model.init_checkpoint:
        raise ConfigError("model.pose=hybrid starts from a trained Pose-CNN: set model.init_checkpoint to a posecnn checkpoint")
    if cfg.model.init_checkpoint and not Path(cfg.model.init_checkpoint).is_file():
        raise ConfigError(f"model.init_checkpoint: {cfg.model.init_checkpoint}: checkpoint not found")


def build_models(cfg: TrainConfig) -> tuple[DepthNet, PoseStrategy]:
    """Seeded networks and the pose strategy of ``cfg`` (weights from ``model.init_checkpoint`` if set)."""
    m = cfg.model
    check_config(cfg)
    seed_everything(cfg.schedule.seed)
    depth_net = DepthNet(width=m.width)
    pose_net = PoseNet(width=m.pose_width) if m.pose in ("posecnn", "hybrid") else None
    if m.init_checkpoint:
        ckpt = _initial_weights(m.init_checkpoint)
        _load_weights(depth_net, ckpt["depth_net"], m.init_checkpoint, "depth_net")
        if pose_net is not None:
            if ckpt.get("pose_net") is None:
                raise ModelError(f"{m.init_checkpoint}: has no Pose-CNN weights, but model.pose={m.pose} needs them")
            _load_weights(pose_net, ckpt["pose_net"], m.init_checkpoint, "pose_net")
    try:
        strategy = build_strategy(m.pose, pose_net=pose_net, ddvo=m.ddvo)
    except ValueError as exc:
        raise ConfigError(f"model.pose: {exc}") from None
    if m.freeze_pose_net and pose_net is not None:
        pose_net.requires_grad_(False)
    return depth_net, strategy


def _initial_weights(path: str) -> dict:
    """``model.init_checkpoint``'s weights: a ``vo-train`` checkpoint, or the Depth-CNN inside an
    ONNX file of ``vo-export`` (e.g. the shipped ``vo/models/depth.onnx``, rebuilt from its
    initialisers and checked against onnxruntime; it holds no Pose-CNN)."""
    if Path(path).suffix.lower() != ".onnx":
        return load_checkpoint(path)
    from export.onnx import load_depth_net_from_onnx

    return {"depth_net": load_depth_net_from_onnx(path).net.state_dict(), "pose_net": None}


def _load_weights(net: nn.Module, state: dict, path: str | os.PathLike, what: str) -> None:
    try:
        net.load_state_dict(state)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[0]
        raise ModelError(f"{path}: {what} weights do not fit the configured network (width?): {first}") from None


def weights_digest(depth_net: nn.Module, strategy: PoseStrategy) -> str:
    """SHA-256 of every parameter and buffer of the Depth-CNN and the Pose-CNN (bit-exact comparison)."""
    h = hashlib.sha256()
    modules = [depth_net] + ([strategy.pose_net] if strategy.pose_net is not None else [])
    for module in modules:
        for name, tensor in module.state_dict().items():
            h.update(name.encode())
            h.update(tensor.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


@torch.no_grad()
def evaluate_loss(depth_net: DepthNet, strategy: PoseStrategy, dataset: TripletDataset | MixedTripletDataset,
                  loss: LossConfig, device: torch.device, batch_size: int = 4) -> dict[str, float]:
    """Mean ``total``, ``photometric`` and ``smoothness`` over every triplet of ``dataset`` (no flip)."""
    was_training = depth_net.training
    depth_net.eval()
    strategy.eval()
    sums = {"total": 0.0, "photometric": 0.0, "smoothness": 0.0}
    try:
        for start in range(0, len(dataset), batch_size):
            indices = list(range(start, min(start + batch_size, len(dataset))))
            out = compute_losses(dataset.batch(indices, [False] * len(indices)).to(device), depth_net, strategy, loss)
            for key in sums:
                sums[key] += float(getattr(out, key)) * len(indices)
    finally:
        depth_net.train(was_training)
        strategy.train(was_training)
    return {k: v / len(dataset) for k, v in sums.items()}


class RunLogger:
    """Per-step CSV (``train_log.csv``) and TensorBoard scalars; on resume, rows after the resumed
    step (written by the killed run) are dropped so the log reads like one uninterrupted run."""

    def __init__(self, out_dir: Path, resume_step: int) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.path = out_dir / "train_log.csv"
        self.val_path = out_dir / "val_log.csv"
        self.columns: list[str] | None = None
        for path in (self.path, self.val_path):
            if path.is_file():
                self._truncate(path, resume_step)
        if self.path.is_file():
            with open(self.path, newline="") as f:
                self.columns = next(csv.reader(f), None)
        self.writer = SummaryWriter(str(out_dir / "tb"), purge_step=resume_step + 1 if resume_step else None)

    @staticmethod
    def _truncate(path: Path, step: int) -> None:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
        if not rows:
            return
        kept = [rows[0]] + [r for r in rows[1:] if r and int(r[0]) <= step]
        buf = io.StringIO()
        csv.writer(buf).writerows(kept)
        atomic_write_text(path, buf.getvalue())

    def step(self, values: dict[str, float]) -> None:
        if self.columns is None:
            self.columns = list(BASE_COLUMNS) + sorted(k for k in values if k not in BASE_COLUMNS)
            with open(self.path, "w", newline="") as f:
                csv.writer(f).writerow(self.columns)
        with open(self.path, "a", newline="") as f:
            csv.writer(f).writerow([f"{values.get(c, float('nan')):.9g}" if c != "step" else int(values[c])
                                    for c in self.columns])
        for key, value in values.items():
            if key not in ("step", "epoch"):
                self.writer.add_scalar(f"train/{key}", value, int(values["step"]))

    def validation(self, step: int, values: dict[str, float]) -> None:
        columns = sorted(values)
        new = not self.val_path.is_file()
        if not new:
            # a resumed run keeps the file's columns (an older run may have logged fewer metrics)
            with open(self.val_path, newline="") as f:
                header = next(csv.reader(f), None)
            columns = header[1:] if header else columns
        with open(self.val_path, "a", newline="") as f:
            writer = csv.writer(f)
            if new:
                writer.writerow(["step", *columns])
            writer.writerow([step, *(f"{values.get(k, float('nan')):.9g}" for k in columns)])
        for key, value in values.items():
            self.writer.add_scalar(f"val/{key}", value, step)

    def close(self) -> None:
        self.writer.close()


def _prepared_set(data, ctx: DistContext, progress: bool) -> TripletDataset:
    if ctx.is_main:
        cache = prepare_from_config(data, progress=progress)
    barrier(ctx)
    if not ctx.is_main:
        cache = cache_dir_for(data)
    dataset = TripletDataset(cache)
    if dataset.size_hw != (data.height, data.width):
        raise DataError(f"{cache}: triplets are {dataset.size_hw[1]}x{dataset.size_hw[0]}, the config asks for "
                        f"{data.width}x{data.height}")
    return dataset


def _prepare_data(cfg: TrainConfig, ctx: DistContext, progress: bool) -> TripletDataset | MixedTripletDataset:
    """The training triplets: ``data``'s, with ``mix``'s repeated into them when a mix is configured."""
    dataset = _prepared_set(cfg.data, ctx, progress)
    mixed_data = mix_data_config(cfg.data, cfg.mix)
    if mixed_data is None:
        return dataset
    mixed = MixedTripletDataset(dataset, _prepared_set(mixed_data, ctx, progress), cfg.mix.share)
    if ctx.is_main:
        log.info("mix: %d %s triplets x %d beside %d %s triplets: %.1f %% of the samples (mix.share %.2f)",
                 len(mixed.secondary), cfg.mix.source, mixed.repeats, len(dataset), cfg.data.source,
                 100 * mixed.share, cfg.mix.share)
    return mixed


def _checkpoint_payload(cfg: TrainConfig, depth_net: DepthNet, strategy: PoseStrategy, optimizer: torch.optim.Optimizer,
                        step: int, steps_per_epoch: int, global_batch: int, num_triplets: int,
                        collapse: CollapseDetector, saturation: SaturationDetector) -> dict:
    epoch, in_epoch = divmod(step, steps_per_epoch)
    return {
        "depth_net": depth_net.state_dict(),
        "pose_net": None if strategy.pose_net is None else strategy.pose_net.state_dict(),
        "optimizer": optimizer.state_dict(),
        "step": step,
        "epoch": epoch,
        "position": in_epoch * global_batch,
        "num_triplets": num_triplets,
        "global_batch": global_batch,
        "collapse_count": collapse.count,
        "saturation_count": saturation.count,
        "rng": capture_rng_state(),
        "config": config_to_dict(cfg),
        "git_revision": git_revision(),
        "width": cfg.model.width,
        "pose": cfg.model.pose,
        "input_size": [cfg.data.height, cfg.data.width],
    }


def train(cfg: TrainConfig, out_dir: str | os.PathLike, *, resume: bool = False, progress: bool = True,
          time_limit_s: float | None = None) -> TrainSummary:
    """Train as ``cfg`` says, writing logs and checkpoints into ``out_dir``.

    Args:
        resume: continue from the newest ``OUT/checkpoints/step_*.pt``; without it, a folder that
            already holds checkpoints is refused (nothing is overwritten).
        progress: show a tqdm bar (rank 0).
        time_limit_s: stop after the first step that ends this many seconds after the loop started,
            with a checkpoint of that step (a later ``resume`` goes on to ``schedule.steps``);
            single-process runs only. None: no limit. A first Ctrl-C or SIGTERM (single-process
            runs) does the same: the step finishes, a checkpoint is written, ``stopped_by`` says
            which signal; a second one stops at once (the last periodic checkpoint stays).

    Raises:
        NonFiniteLossError, DepthCollapseError, DepthSaturationError: the guards (the last checkpoint
            stays intact).
    """
    out_dir = Path(out_dir)
    ctx = init_distributed(cfg.schedule.device)
    try:
        if time_limit_s is not None and ctx.distributed:
            raise ConfigError("a time limit stops ranks at different steps; use schedule.steps in distributed runs")
        return _train(cfg, out_dir, ctx, resume=resume, progress=progress, time_limit_s=time_limit_s)
    finally:
        shutdown(ctx)


def _train(cfg: TrainConfig, out_dir: Path, ctx: DistContext, *, resume: bool, progress: bool,
           time_limit_s: float | None = None) -> TrainSummary:
    s = cfg.schedule
    check_config(cfg)
    configure_determinism(s.deterministic, ctx.device)
    if s.threads > 0:
        torch.set_num_threads(s.threads)
    if ctx.device.type == "cpu":
        torch.set_flush_denormal(s.flush_denormal)
    ckpt_dir = out_dir / "checkpoints"
    existing = step_checkpoints(ckpt_dir)
    if existing and not resume:
        raise ConfigError(f"{out_dir}: already holds checkpoints; pass --resume to continue, or choose another --out")
    dataset = _prepare_data(cfg, ctx, progress)
    global_batch = s.batch_size * ctx.world_size
    steps_per_epoch = len(dataset) // global_batch
    if steps_per_epoch == 0:
        raise DataError(f"{len(dataset)} triplets are fewer than one global batch ({s.batch_size} x {ctx.world_size} ranks)")
    total_steps = s.steps if s.steps > 0 else s.epochs * steps_per_epoch

    depth_net, strategy = build_models(cfg)
    depth_net.to(ctx.device)
    strategy.to(ctx.device)
    params = [p for p in depth_net.parameters() if p.requires_grad] + strategy.trainable_parameters()
    optimizer = torch.optim.Adam(params, lr=cfg.optim.lr, betas=tuple(cfg.optim.betas), weight_decay=cfg.optim.weight_decay)
    g = cfg.guards
    collapse = CollapseDetector(g.collapse_inv_depth, g.collapse_patience)
    saturation = SaturationDetector(INV_DEPTH_SCALE + INV_DEPTH_MIN, g.saturation_tolerance, g.saturation_min_std,
                                    g.saturation_patience)
    step = 0
    if resume and existing:
        path = existing[-1][1]
        ckpt = load_checkpoint(path, map_location=ctx.device)
        if ckpt["num_triplets"] != len(dataset) or ckpt["global_batch"] != global_batch:
            raise DataError(f"{path}: saved with {ckpt['num_triplets']} triplets and global batch {ckpt['global_batch']}, "
                            f"now {len(dataset)} and {global_batch}: the data order cannot be resumed")
        depth_net.load_state_dict(ckpt["depth_net"])
        if strategy.pose_net is not None:
            strategy.pose_net.load_state_dict(ckpt["pose_net"])
        optimizer.load_state_dict(ckpt["optimizer"])
        step, collapse.count = int(ckpt["step"]), int(ckpt["collapse_count"])
        saturation.count = int(ckpt.get("saturation_count", 0))
        restore_rng_state(ckpt["rng"])
        if ctx.is_main:
            log.info("resumed from %s (step %d, epoch %d, position %d)", path, step, ckpt["epoch"], ckpt["position"])

    depth_model: nn.Module = depth_net
    strategy_model: nn.Module = strategy
    if ctx.distributed:
        ids = [ctx.device.index] if ctx.device.type == "cuda" else None
        depth_model = DistributedDataParallel(depth_net, device_ids=ids)
        if strategy.trainable_parameters():
            strategy_model = DistributedDataParallel(strategy, device_ids=ids)
    named_params = [(f"depth_net.{n}", p) for n, p in depth_net.named_parameters()] + \
                   [(f"pose.{n}", p) for n, p in strategy.named_parameters() if p.requires_grad]

    logger = vset = None
    if ctx.is_main:
        out_dir.mkdir(parents=True, exist_ok=True)
        save_run_config(out_dir, cfg)
        logger = RunLogger(out_dir, step)
        if cfg.data.val_sequence:
            vset = load_validation_set(validation_root(cfg.data), cfg.data.val_sequence, frames=cfg.data.val_frames,
                                       width=cfg.data.width, height=cfg.data.height)
    depth_net.train()
    strategy.train()
    last: dict[str, float] = {}
    validation: dict[str, float] = {}
    bar = tqdm(total=total_steps, initial=step, desc=f"train {cfg.model.pose}", unit="step",
               disable=not (progress and ctx.is_main))
    started = time.perf_counter()
    out_of_time = False
    flag = StopFlag("step")
    signals = contextlib.ExitStack()
    if not ctx.distributed:  # ranks would stop at different steps
        signals.enter_context(flag.installed())
    try:
        while step < total_steps and not out_of_time:
            epoch, in_epoch = divmod(step, steps_per_epoch)
            order, flips = epoch_order(len(dataset), s.seed, epoch, flip=cfg.data.flip)
            part = shard(in_epoch * global_batch, s.batch_size, ctx.rank)
            batch = augment_batch(dataset.batch(order[part], flips[part]), cfg.augment,
                                  augmentation_rng(s.seed, step, ctx.rank)).to(ctx.device)
            out = compute_losses(batch, depth_model, strategy_model, cfg.loss)
            objective = out.total
            terms = {**out.terms, "photometric": out.photometric, "smoothness": out.smoothness, "total": out.total}
            if cfg.optim.scale_anchor_weight > 0:
                objective = objective + cfg.optim.scale_anchor_weight * out.scale_anchor
                terms["scale_anchor"] = out.scale_anchor
            bad = non_finite_terms(terms)
            shared = all_reduce_sum(ctx, torch.tensor([float(bool(bad)), float(out.mean_inv_depth),
                                                       float(out.inv_depth_std)], dtype=torch.float64, device=ctx.device))
            if shared[0] > 0:
                raise NonFiniteLossError(nonfinite_message(step + 1, terms, bad) if bad else
                                         f"step {step + 1}: a loss term of another rank became non-finite")
            for group in optimizer.param_groups:
                group["lr"] = cfg.optim.lr_at(step, total_steps)
            optimizer.zero_grad(set_to_none=True)
            objective.backward()
            bad_grads = non_finite_gradients(named_params)
            if bad_grads:
                raise NonFiniteLossError(f"step {step + 1}: non-finite gradient in {bad_grads[0]} ({len(bad_grads)} "
                                         f"tensors) although every loss term was finite (total = {float(out.total):g})")
            optimizer.step()
            step += 1
            mean_inv_depth = float(shared[1]) / ctx.world_size
            inv_depth_std = float(shared[2]) / ctx.world_size
            last = {"step": step, "epoch": epoch, **{k: float(v.detach()) for k, v in terms.items()},
                    "mean_inv_depth": mean_inv_depth, "inv_depth_std": inv_depth_std, "lr": optimizer.param_groups[0]["lr"],
                    "seconds": time.perf_counter() - started}
            if logger is not None and (step % s.log_every == 0 or step == total_steps):
                logger.step(last)
            bar.update(1)
            bar.set_postfix(loss=f"{last['total']:.4f}", inv_depth=f"{mean_inv_depth:.3f}")
            collapse.update(step, mean_inv_depth)
            saturation.update(step, mean_inv_depth, inv_depth_std)
            out_of_time = step < total_steps and (flag.stop or (
                time_limit_s is not None and time.perf_counter() - started >= time_limit_s))
            if ctx.is_main and (step % s.checkpoint_every == 0 or step == total_steps or out_of_time):
                payload = _checkpoint_payload(cfg, depth_net, strategy, optimizer, step, steps_per_epoch,
                                              global_batch, len(dataset), collapse, saturation)
                save_checkpoint(ckpt_dir / checkpoint_name(step), payload)
                prune_checkpoints(ckpt_dir, s.keep_checkpoints)
            if vset is not None and ((s.validate_every and step % s.validate_every == 0) or step == total_steps):
                validation = validate(depth_net, strategy, vset, cfg.loss, ctx.device)
                logger.validation(step, validation)
                log.info("step %d validation: %s", step, ", ".join(f"{k} {v:.4f}" for k, v in validation.items()))
    finally:
        signals.close()
        bar.close()
        if logger is not None:
            logger.close()

    digests = all_gather_strings(ctx, weights_digest(depth_net, strategy))
    if len(set(digests)) > 1:
        raise TrainingError(f"the {ctx.world_size} ranks ended with different weights (digests {digests})")
    final = step_checkpoints(ckpt_dir)[-1][1] if ctx.is_main and step_checkpoints(ckpt_dir) else None
    stopped_by = flag.signal if flag.stop and out_of_time else None
    summary = TrainSummary(out_dir, step, final, last, validation, digests,
                           time_limited=out_of_time and stopped_by is None, stopped_by=stopped_by)
    if ctx.is_main:
        doc = {"steps": step, "world_size": ctx.world_size, "checkpoint": str(final) if final else None,
               "last": last, "validation": validation, "weight_digests": digests,
               "time_limited": summary.time_limited, "stopped_by": stopped_by}
        atomic_write_text(out_dir / "summary.json", json.dumps(doc, indent=2))
    return summary
