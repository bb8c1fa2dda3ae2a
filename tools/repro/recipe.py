"""The one training budget every configuration gets, and its runs: resumable, session-sized.

Every run of the reproduction trains the same networks on the same data for the same number of
steps; only what the experiment compares changes (normalisation, the pose module, the scale
anchor). A run is a ``vo-train`` output folder under ``runs/repro/``; it is trained in this
process by :func:`training.trainer.train`, resumed from its newest checkpoint when it exists, and
stopped after ``time_limit_s`` with a checkpoint, so an experiment can span sessions: run its
command again and it goes on where it stopped. A run the trainer's guards stop (the depth collapse
of the paper's Fig. 3, a saturated sigmoid, a non-finite loss) is a result, not an error: its
message and step are kept in ``stopped.json`` and the run is not retried.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

from vo.trajectory_io import atomic_write_text

REPO = Path(__file__).resolve().parents[2]
RUNS = REPO / "runs" / "repro"
RESULTS = REPO / "docs" / "reproduction"
SHARED = REPO.parent / "shared" / "data"
CONFIGS = REPO / "training" / "configs"


@dataclass(frozen=True)
class Budget:
    """The equal budget and data of every configuration (stated on the page).

    The paper trains the full-width networks at 416x128 for 10 epochs of KITTI raw (about 40,000
    triplets, batch 1, on a GPU); this machine has 2 CPU cores, so the networks are the shipped
    model's (Depth-CNN width 0.25, Pose-CNN width 0.5), the images 208x64, the data ten synthetic
    worlds and the real KITTI raw drive, and the budget a fixed number of steps.
    """

    steps: int = 1500  # steps of every configuration trained from scratch (batch 4: 6000 samples)
    hybrid_steps: int = 300  # the hybrid's fine-tuning steps after its posecnn run (the paper's 10 + 2 epochs ratio)
    batch_size: int = 4
    width: int = 208
    height: int = 64
    depth_width: float = 0.25
    pose_width: float = 0.5
    lr: float = 3e-4  # constant (the paper's 1e-4 is slow for this budget; the shipped recipe uses 3e-4)
    worlds: tuple[str, ...] = tuple(str(i) for i in range(50, 60))  # vo-synth training worlds (50-99 only)
    world_frames: int = 200
    val_world: str = "64"
    val_frames: int = 40
    real_share: float = 0.3  # share of the samples from the real KITTI raw drive (0: synthetic only)
    checkpoint_every: int = 250  # also the validation interval (the curves' resolution)
    seed: int = 0
    threads: int = 2
    synth_root: str = ""  # where training worlds are rendered ("": vo-synth's default cache, shared with vo-train)

    def synthetic_root(self) -> Path:
        from vo.data.synth import default_cache_dir

        return Path(self.synth_root) if self.synth_root else default_cache_dir()

    def overrides(self, real_root: Path | None) -> list[str]:
        """``key=value`` overrides that give any of ``training/configs/*.yaml`` this budget."""
        out = [
            "data.source=synthetic", f"data.root={self.synth_root}", f"data.sequences=[{','.join(self.worlds)}]",
            f"data.synth_frames={self.world_frames}", f"data.height={self.height}", f"data.width={self.width}",
            "data.cameras=[2,3]", "data.flip=true", f"data.val_sequence={self.val_world}",
            f"data.val_frames={self.val_frames}",
            f"model.width={self.depth_width}", f"model.pose_width={self.pose_width}",
            f"optim.lr={self.lr}", "optim.lr_decay_at=0.0",
            f"schedule.batch_size={self.batch_size}", f"schedule.checkpoint_every={self.checkpoint_every}",
            f"schedule.validate_every={self.checkpoint_every}", "schedule.keep_checkpoints=1000",
            f"schedule.seed={self.seed}", f"schedule.threads={self.threads}", "schedule.epochs=1000",
        ]
        if self.real_share > 0:
            if real_root is None:
                raise FileNotFoundError("the budget mixes in the real KITTI raw drive but no kitti_raw root was given")
            out += ["mix.source=kitti_raw", f"mix.root={real_root}", "mix.cameras=[2]", f"mix.share={self.real_share}",
                    f"mix.eigen_test_split={SHARED / 'splits' / 'eigen_test_files.txt'}"]
        else:
            out.append("mix.source=")  # a config's own mix (the real recipe's drive) is not part of this budget
        return out

    def describe(self) -> str:
        data = f"vo-synth worlds {self.worlds[0]}-{self.worlds[-1]} ({self.world_frames} frames, cameras 2 and 3)"
        if self.real_share > 0:
            data += f" + the real KITTI raw drive 0095 at {self.real_share:.0%} of the samples"
        return (f"{self.steps} steps of batch {self.batch_size} ({self.steps * self.batch_size} samples) at "
                f"{self.width}x{self.height}, Depth-CNN width {self.depth_width}, Pose-CNN width {self.pose_width}, "
                f"Adam lr {self.lr:g} constant, seed {self.seed}; data: {data}; horizontal flips, no colour "
                f"augmentation; validation on world {self.val_world} ({self.val_frames} frames) every "
                f"{self.checkpoint_every} steps")


@dataclass(frozen=True)
class RunSpec:
    """One training run: a config file, the overrides that make it what it is, its length."""

    name: str  # folder under runs/repro/
    config: str  # file in training/configs/
    overrides: tuple[str, ...] = ()
    steps: int = 0  # 0: the budget's steps
    init_from: str = ""  # a finished run's name: start from its last checkpoint (the hybrid)


@dataclass
class RunState:
    """Where a run stands: finished, stopped by a guard, or still to train (and how far it got)."""

    name: str
    out: Path
    steps: int
    done_steps: int
    finished: bool
    stopped: dict | None = None
    train_s: float = 0.0
    checkpoints: list[tuple[int, Path]] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return self.finished or self.stopped is not None

    @property
    def last_checkpoint(self) -> Path | None:
        return self.checkpoints[-1][1] if self.checkpoints else None

    def to_dict(self) -> dict:
        d = asdict(self)
        d["out"] = str(self.out)
        d["checkpoints"] = [[s, str(p)] for s, p in self.checkpoints]
        return d


class TimeUp(Exception):
    """The invocation's time limit ran out; the run has a checkpoint and goes on when run again."""


def run_state(spec: RunSpec, budget: Budget, runs: Path = RUNS) -> RunState:
    """Read a run's folder without training."""
    from training.checkpoint import step_checkpoints

    out = runs / spec.name
    steps = spec.steps or budget.steps
    ckpts = step_checkpoints(out / "checkpoints") if (out / "checkpoints").is_dir() else []
    done = ckpts[-1][0] if ckpts else 0
    stopped_file = out / "stopped.json"
    stopped = json.loads(stopped_file.read_text()) if stopped_file.is_file() else None
    timing = out / "repro_time.json"
    train_s = float(json.loads(timing.read_text())["train_s"]) if timing.is_file() else 0.0
    return RunState(spec.name, out, steps, done, done >= steps, stopped, train_s, list(ckpts))


class Trainer:
    """Trains runs of one budget within one deadline (``time_limit_s`` from construction)."""

    def __init__(self, budget: Budget, *, real_root: Path | None, time_limit_s: float | None, runs: Path = RUNS,
                 progress: bool = True) -> None:
        self.budget = budget
        self.real_root = real_root
        self.deadline = None if time_limit_s is None else time.monotonic() + time_limit_s
        self.runs = runs
        self.progress = progress

    def ensure(self, spec: RunSpec) -> RunState:
        """Train ``spec`` to its end (or until the deadline: :class:`TimeUp`); a complete run is left as it is."""
        from training.config import load_train_config
        from training.guards import TrainingError
        from training.trainer import train

        state = run_state(spec, self.budget, self.runs)
        if state.complete:
            return state
        left = None if self.deadline is None else self.deadline - time.monotonic()
        if left is not None and left <= 0:
            raise TimeUp(f"{spec.name}: time limit reached before it started")
        overrides = self.budget.overrides(self.real_root) + [f"schedule.steps={state.steps}", *spec.overrides]
        if spec.init_from:
            parent = run_state(RunSpec(spec.init_from, ""), self.budget, self.runs)
            if parent.last_checkpoint is None or not parent.complete:
                raise RuntimeError(f"{spec.name} starts from {spec.init_from}, which has not finished")
            overrides.append(f"model.init_checkpoint={parent.last_checkpoint}")
        cfg = load_train_config(CONFIGS / spec.config, overrides)
        state.out.mkdir(parents=True, exist_ok=True)
        started = time.perf_counter()
        try:
            summary = train(cfg, state.out, resume=bool(state.checkpoints), progress=self.progress, time_limit_s=left)
        except TrainingError as exc:
            step = _last_logged_step(state.out)
            atomic_write_text(state.out / "stopped.json", json.dumps(
                {"step": step, "error": type(exc).__name__, "message": str(exc)}, indent=2))
            summary = None
        finally:
            atomic_write_text(state.out / "repro_time.json", json.dumps(
                {"train_s": state.train_s + time.perf_counter() - started}))
        state = run_state(spec, self.budget, self.runs)
        if summary is not None and summary.time_limited:
            raise TimeUp(f"{spec.name}: stopped at step {state.done_steps} of {state.steps} by the time limit")
        return state


def _last_logged_step(out: Path) -> int:
    path = out / "train_log.csv"
    if not path.is_file():
        return 0
    rows = read_csv(path)
    return int(rows[-1]["step"]) if rows else 0


def read_csv(path: Path) -> list[dict[str, float]]:
    """A training log (``train_log.csv`` or ``val_log.csv``) as rows of floats (NaN where empty)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))

    def num(value: str) -> float:
        try:
            return float(value)
        except (TypeError, ValueError):
            return math.nan

    return [{k: num(v) for k, v in row.items()} for row in rows]


def smoothed(values: list[float], window: int) -> list[float]:
    """Running mean over ``window`` values (for noisy per-step curves)."""
    out, total = [], 0.0
    for i, value in enumerate(values):
        total += value
        if i >= window:
            total -= values[i - window]
        out.append(total / min(i + 1, window))
    return out


def quick_budget(budget: Budget, synth_root: Path) -> Budget:
    """A budget small enough for the test suite: every code path, figures that mean little (its tiny
    worlds go to ``synth_root``, so they never replace the full-size ones of the default cache)."""
    return replace(budget, synth_root=str(synth_root), steps=6, hybrid_steps=2, worlds=("50",), world_frames=12, val_frames=8,
                   checkpoint_every=3, real_share=0.0)


@dataclass
class Context:
    """What every experiment gets: the trainer (budget, deadline), caches, data roots, output folder."""

    trainer: Trainer
    cache: Path  # evaluation worlds are rendered here once
    kitti_root: Path | None  # the real odometry clip 06 (None: not available, its rows are left out)
    results: Path = RESULTS
    quick: bool = False  # the test suite's tiny setting (figures mean little; the page says so)
    real_seqs: tuple[str, ...] = ("06",)  # KITTI odometry sequences in kitti_root to evaluate on (camera 0, stereo)

    @property
    def budget(self) -> Budget:
        return self.trainer.budget


def cached(state: RunState, key: str, compute) -> dict:
    """``compute()`` once per run and key, kept in the run's folder beside the checkpoint it was measured
    on (a run trained further is measured again)."""
    path = state.out / f"eval_{key}.json"
    step = state.done_steps
    if path.is_file():
        doc = json.loads(path.read_text())
        if doc.get("step") == step:
            return doc["value"]
    value = compute()
    atomic_write_text(path, json.dumps({"step": step, "value": value}, indent=2, default=float))
    return value
