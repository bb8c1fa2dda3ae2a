"""Training configuration: frozen dataclasses with a comment per key (YAML files in ``configs/``).

Load with ``vo.config.load_config(TrainConfig, "training/configs/ddvo.yaml", ["optim.lr=2e-4"])``:
defaults here, the YAML over them, ``key=value`` overrides over that; unknown keys are refused.
The four files in ``training/configs/`` are the configurations of the paper's section 5.1.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from training.augment import AugmentConfig
from training.ddvo import DdvoTorchConfig
from training.model import LossConfig
from vo.config import load_config
from vo.errors import ConfigError

DATA_SOURCES = ("synthetic", "kitti_raw", "kitti_odometry", "cityscapes", "prepared")
POSE_STRATEGIES = ("posecnn", "ddvo", "hybrid")


@dataclass(frozen=True)
class DataConfig:
    """Where the triplets come from and how they are prepared (``vo-prepare``)."""

    source: str = "synthetic"  # synthetic | kitti_raw | kitti_odometry | cityscapes | prepared (use cache_dir as is)
    root: str = ""  # dataset root; synthetic: where worlds are rendered (empty = vo.data.synth.default_cache_dir())
    sequences: tuple[str, ...] = ("50", "51", "52", "53")  # synthetic ids (50..99) or odometry ids (empty = 00..08)
    cameras: tuple[int, ...] = (2, 3)  # KITTI colour cameras; each is its own monocular clip
    eigen_test_split: str = ""  # kitti_raw: the Eigen test list whose drives are excluded (required for kitti_raw)
    cityscapes_split: str = "train"  # cityscapes: leftImg8bit_sequence/<split>
    synth_frames: int = 200  # synthetic: frames rendered per world
    synth_look: str = "classic"  # synthetic: classic (one look) | varied (textures, light, sky, camera drawn per world; vo-synth --look)
    height: int = 128  # training image height (paper: 128)
    width: int = 416  # training image width (paper: 416)
    min_flow_px: float = 1.0  # static-frame removal: drop frames with mean Farneback flow under this (pixels)
    cache_dir: str = ""  # prepared triplets; empty = <out>/../prepared/<source>-<settings hash>
    flip: bool = True  # random horizontal flip of whole triplets (cx adjusted)
    val_sequence: str = ""  # held-out synthetic id (50..99, not in sequences) for validation; empty = none (see validation_root)
    val_frames: int = 40  # frames of the validation world (N - 4 five-frame snippets)


@dataclass(frozen=True)
class MixConfig:
    """A second source of clips mixed into every epoch, e.g. real video beside synthetic worlds.

    It is prepared like ``data`` (same size, static-frame removal and flip) into its own cache, and
    its triplets are repeated so that about ``share`` of the samples of an epoch come from it.
    """

    source: str = ""  # "" = no mix | kitti_raw | kitti_odometry | synthetic | cityscapes | prepared
    root: str = ""  # its dataset root (as data.root)
    sequences: tuple[str, ...] = ()  # kitti_odometry / synthetic ids (as data.sequences; empty = the source's default)
    cameras: tuple[int, ...] = (2,)  # its cameras, each a monocular clip
    eigen_test_split: str = ""  # kitti_raw: the Eigen test list whose drives are excluded (required for kitti_raw)
    cache_dir: str = ""  # prepared: its cache; otherwise empty = $VO_CACHE_DIR/prepared/<source>-<settings hash>
    share: float = 0.0  # target fraction of the samples drawn from this source (its triplets repeated to reach it)

    def __post_init__(self) -> None:
        if self.source and not 0.0 < self.share < 1.0:
            raise ValueError(f"mix.share must be in (0, 1) when mix.source is set, got {self.share}")


@dataclass(frozen=True)
class ModelConfig:
    """Networks and the pose strategy."""

    width: float = 1.0  # Depth-CNN channel multiplier (paper: 1)
    pose_width: float = 1.0  # Pose-CNN channel multiplier
    pose: str = "posecnn"  # posecnn (Pose-CNN) | ddvo (DDVO from identity) | hybrid (Pose-CNN initialises DDVO)
    ddvo: DdvoTorchConfig = field(default_factory=DdvoTorchConfig)  # DDVO levels and iterations (ddvo, hybrid)
    init_checkpoint: str = ""  # start from these weights: a vo-train checkpoint (hybrid: a posecnn one) or a vo-export .onnx (its Depth-CNN); empty = from scratch
    freeze_pose_net: bool = False  # keep the Pose-CNN fixed (hybrid: true, paper section 5.1)


@dataclass(frozen=True)
class OptimConfig:
    """Adam (paper section 5: lr 1e-4, betas 0.9 / 0.999) and the regularisers added to the paper's loss."""

    lr: float = 1e-4  # learning rate
    betas: tuple[float, ...] = (0.9, 0.999)  # Adam beta1, beta2
    weight_decay: float = 0.0  # L2 penalty (paper: none)
    scale_anchor_weight: float = 0.01  # weight of log(mean raw inverse depth / 5.01)^2 per map and scale, keeps the sigmoid unsaturated (not in the paper; 0 = off)
    lr_decay_at: float = 0.0  # fraction of the run's steps after which lr is multiplied by lr_decay_factor (a step schedule as in monodepth2; 0 = constant lr, as in the paper)
    lr_decay_factor: float = 0.1  # the multiplier applied from lr_decay_at on

    def __post_init__(self) -> None:
        if self.scale_anchor_weight < 0:
            raise ValueError(f"optim.scale_anchor_weight must be >= 0, got {self.scale_anchor_weight}")
        if not 0.0 <= self.lr_decay_at < 1.0 or not 0.0 < self.lr_decay_factor <= 1.0:
            raise ValueError(f"optim.lr_decay_at must be in [0, 1) and optim.lr_decay_factor in (0, 1], "
                             f"got {self.lr_decay_at} and {self.lr_decay_factor}")

    def lr_at(self, step: int, total_steps: int) -> float:
        """Learning rate of step ``step`` (0-based) of ``total_steps``: a function of the step only, so
        a resumed run follows the same schedule."""
        if self.lr_decay_at > 0 and step >= self.lr_decay_at * total_steps:
            return self.lr * self.lr_decay_factor
        return self.lr


@dataclass(frozen=True)
class ScheduleConfig:
    """How long, how often, how reproducibly."""

    batch_size: int = 1  # triplets per process and step (paper: 1; batches above 1 work)
    epochs: int = 10  # passes over the data (paper: results at the 10th epoch)
    steps: int = 0  # if > 0, stop after this many steps instead of epochs
    log_every: int = 1  # steps between CSV / TensorBoard rows
    checkpoint_every: int = 1000  # steps between checkpoints (and one at the end)
    keep_checkpoints: int = 3  # newest step checkpoints kept on disk
    validate_every: int = 0  # steps between validations (0 = only at the end; needs data.val_sequence)
    seed: int = 0  # seeds python, numpy, torch and the data order
    deterministic: bool = False  # torch.use_deterministic_algorithms (bit-exact reruns and resumes on CPU)
    device: str = "auto"  # auto (cuda if available) | cpu | cuda
    threads: int = 0  # torch CPU threads (0 = torch's default); 1 avoids OpenMP spinning on a shared CPU
    flush_denormal: bool = True  # on CPU, flush subnormal floats to zero (torch.set_flush_denormal): a trained network's tiny activations and gradients otherwise take the slow subnormal path (measured 1.55x slower per step); values below 1.2e-38 become 0


@dataclass(frozen=True)
class GuardConfig:
    """Stops a run that has gone wrong, with a message that says how."""

    collapse_inv_depth: float = 0.02  # depth collapse: mean raw inverse depth below this ...
    collapse_patience: int = 200  # ... for this many consecutive steps stops the run (paper Fig. 3)
    saturation_tolerance: float = 0.01  # sigmoid saturation: mean raw inverse depth within this of 10.01 (relative) ...
    saturation_min_std: float = 1e-4  # ... or per-image spatial std of the raw inverse depth below this ...
    saturation_patience: int = 20  # ... for this many consecutive steps stops the run (0 = off)


@dataclass(frozen=True)
class TrainConfig:
    """Everything one training run needs; saved beside its outputs and inside every checkpoint."""

    data: DataConfig = field(default_factory=DataConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    loss: LossConfig = field(default_factory=LossConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    schedule: ScheduleConfig = field(default_factory=ScheduleConfig)
    guards: GuardConfig = field(default_factory=GuardConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    mix: MixConfig = field(default_factory=MixConfig)


def load_train_config(path: str | os.PathLike | None = None, overrides: list[str] | None = None,
                      *, base: dict | None = None) -> TrainConfig:
    """``TrainConfig`` from a YAML file (or a plain dict ``base``, e.g. a checkpoint's config) and overrides.

    Invalid values that the sections check themselves (e.g. ``loss.normalization``) become
    :class:`ConfigError` too.
    """
    try:
        if base is None:
            return load_config(TrainConfig, path, overrides)
        with tempfile.TemporaryDirectory() as tmp:
            file = Path(tmp) / "config.yaml"
            file.write_text(yaml.safe_dump(base))
            try:
                return load_config(TrainConfig, file, overrides)
            except ConfigError as exc:  # the temporary file means nothing to the user
                raise ConfigError(str(exc).removeprefix(f"{file}: ")) from None
    except (ValueError, TypeError) as exc:
        where = f"{path}: " if path else ""
        raise ConfigError(f"{where}{exc}") from None
