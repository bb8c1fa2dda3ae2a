"""The training loop: every configuration learns on a synthetic clip, exact resume after kill -9,
the guards, and two-process DDP with gloo."""

from __future__ import annotations

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from training.config import load_train_config
from training.data import TripletDataset
from training.guards import (
    CollapseDetector,
    DepthCollapseError,
    DepthSaturationError,
    NonFiniteLossError,
    SaturationDetector,
)
from training.trainer import build_models, evaluate_loss, train

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "training" / "configs"
STEPS = 200
#: Learning rates for a short test run. The configs (and the paper, section 5) use 1e-4; the
#: Pose-CNN runs (and the hybrid fine-tuning) use 1e-3 here only so that they learn within STEPS;
#: DDVO from scratch keeps the paper's 1e-4 (at 1e-3 its tiny network overshoots on this clip).
TEST_LR = {"baseline": 1e-3, "posecnn": 1e-3, "hybrid": 1e-3, "ddvo": 1e-4}


def _overrides(root: Path, **extra: object) -> list[str]:
    """A tiny setting: one synthetic world at 208x64, width 1/8 networks, one CPU thread."""
    values = {
        "data.source": "synthetic", "data.root": root / "synth", "data.sequences": "[50]", "data.cameras": "[2]",
        "data.synth_frames": 20, "data.height": 64, "data.width": 208, "data.cache_dir": root / "cache",
        "model.width": 0.125, "model.pose_width": 0.25, "schedule.batch_size": 2, "schedule.threads": 1,
        "schedule.steps": STEPS, "schedule.checkpoint_every": 1000, "schedule.device": "cpu",
    }
    values.update(extra)
    return [f"{k}={v}" for k, v in values.items()]


@pytest.fixture(scope="module")
def workdir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("train")


@pytest.fixture(scope="module")
def trained(workdir: Path) -> dict:
    """Runs of the four configurations, trained on first use and shared by the tests."""
    runs: dict = {}

    def run(name: str, **extra: object):
        if name not in runs:
            if name == "hybrid":
                extra["model.init_checkpoint"] = run("posecnn")[1].checkpoint
            extra.setdefault("optim.lr", TEST_LR[name])
            cfg = load_train_config(CONFIGS / f"{name}.yaml", _overrides(workdir, **extra))
            runs[name] = (cfg, train(cfg, workdir / name, progress=False))
        return runs[name]

    return run


def _loss_of(cfg, checkpoint: Path | None, cache: Path) -> float:
    depth_net, strategy = build_models(cfg)
    if checkpoint is not None:
        ckpt = torch.load(checkpoint, weights_only=True)
        depth_net.load_state_dict(ckpt["depth_net"])
        if strategy.pose_net is not None:
            strategy.pose_net.load_state_dict(ckpt["pose_net"])
    return evaluate_loss(depth_net, strategy, TripletDataset(cache), cfg.loss, torch.device("cpu"))["photometric"]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["baseline", "posecnn", "ddvo", "hybrid"])
def test_training_lowers_the_photometric_loss(trained, workdir: Path, name: str) -> None:
    cfg, summary = trained(name)
    assert summary.steps == STEPS
    before = _loss_of(cfg, None, workdir / "cache")  # seeded initial weights (hybrid: the posecnn checkpoint)
    after = _loss_of(cfg, summary.checkpoint, workdir / "cache")
    print(f"{name}: photometric loss {before:.4f} -> {after:.4f}")
    assert after < 0.9 * before
    ckpt = torch.load(summary.checkpoint, weights_only=True)
    assert ckpt["step"] == STEPS and ckpt["config"]["model"]["pose"] == cfg.model.pose
    assert ckpt["input_size"] == [64, 208] and ckpt["width"] == 0.125
    assert (ckpt["pose_net"] is None) == (name == "ddvo")
    log = (workdir / name / "train_log.csv").read_text().splitlines()
    assert log[0].split(",")[:6] == ["step", "epoch", "total", "photometric", "smoothness", "mean_inv_depth"]
    assert len(log) == STEPS + 1
    assert (workdir / name / "config.yaml").is_file() and any((workdir / name / "tb").iterdir())


def test_hybrid_keeps_the_pose_cnn_frozen(trained) -> None:
    _, posecnn = trained("posecnn")
    _, hybrid = trained("hybrid")
    start = torch.load(posecnn.checkpoint, weights_only=True)
    end = torch.load(hybrid.checkpoint, weights_only=True)
    assert all(torch.equal(start["pose_net"][k], v) for k, v in end["pose_net"].items())
    assert not all(torch.equal(start["depth_net"][k], v) for k, v in end["depth_net"].items())


def test_hybrid_starts_no_worse_than_its_posecnn(trained, workdir: Path) -> None:
    """DDVO refining the Pose-CNN's poses must not raise the loss of the model it starts from (it was
    1.93 against 1.12 when the coarse scales' inverse depth was in another unit than the finest)."""
    _, posecnn = trained("posecnn")
    init = {"model.init_checkpoint": posecnn.checkpoint}
    posecnn_loss = _loss_of(load_train_config(CONFIGS / "posecnn.yaml", _overrides(workdir, **init)), None, workdir / "cache")
    hybrid_loss = _loss_of(load_train_config(CONFIGS / "hybrid.yaml", _overrides(workdir, **init)), None, workdir / "cache")
    print(f"photometric loss at the posecnn checkpoint: posecnn {posecnn_loss:.4f}, hybrid {hybrid_loss:.4f}")
    assert hybrid_loss <= posecnn_loss


def test_existing_run_is_not_overwritten(trained, workdir: Path) -> None:
    cfg, _ = trained("posecnn")
    with pytest.raises(Exception, match="already holds checkpoints; pass --resume"):
        train(cfg, workdir / "posecnn", progress=False)


def _cli(out: Path, root: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "training.cli_train", "--config", str(CONFIGS / "posecnn.yaml"), "--out", str(out),
            "--no-progress", *_overrides(root), *extra]


def _run_env() -> dict[str, str]:
    return {**os.environ, "OMP_NUM_THREADS": "1"}


@pytest.mark.slow
def test_resume_after_kill_is_bit_exact(trained, workdir: Path) -> None:
    trained("posecnn")  # the cache exists, so the subprocesses start training at once
    steps = ["schedule.steps=10", "schedule.checkpoint_every=3"]
    straight, killed = workdir / "straight", workdir / "killed"
    subprocess.run(_cli(straight, workdir, "--deterministic", *steps), check=True, env=_run_env(), timeout=300)

    proc = subprocess.Popen(_cli(killed, workdir, "--deterministic", "schedule.steps=100000", "schedule.checkpoint_every=3"),
                            env=_run_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 240
    while not (killed / "checkpoints" / "step_00000003.pt").exists():
        assert proc.poll() is None and time.monotonic() < deadline, "the training subprocess ended before its first checkpoint"
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    saved = sorted((killed / "checkpoints").glob("step_*.pt"))
    assert int(saved[-1].stem.split("_")[1]) < 10, "killed too late to prove a resume"

    subprocess.run(_cli(killed, workdir, "--deterministic", "--resume", *steps), check=True, env=_run_env(), timeout=300)
    a = torch.load(straight / "checkpoints" / "step_00000010.pt", weights_only=True)
    b = torch.load(killed / "checkpoints" / "step_00000010.pt", weights_only=True)
    for net in ("depth_net", "pose_net"):
        assert a[net].keys() == b[net].keys()
        assert all(torch.equal(a[net][k], b[net][k]) for k in a[net]), f"{net} differs after resume"
    for key, state in a["optimizer"]["state"].items():
        assert all(torch.equal(state[n], b["optimizer"]["state"][key][n]) for n in ("exp_avg", "exp_avg_sq"))
    rows_a = (straight / "train_log.csv").read_text().splitlines()
    rows_b = (killed / "train_log.csv").read_text().splitlines()
    assert [r.split(",")[:6] for r in rows_a] == [r.split(",")[:6] for r in rows_b]


@pytest.mark.slow
def test_sigterm_stops_with_a_checkpoint_of_the_current_step(trained, workdir: Path) -> None:
    """A batch system's stop: the step finishes, its checkpoint is written (not only the last
    periodic one), exit 3 says to resume, and --resume goes on from there."""
    trained("posecnn")  # the cache exists
    out = workdir / "stopped"
    proc = subprocess.Popen(_cli(out, workdir, "schedule.steps=100000", "schedule.checkpoint_every=100000"),
                            env=_run_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    log = out / "train_log.csv"
    while not (log.is_file() and len(log.read_text().splitlines()) > 3):
        assert proc.poll() is None and time.monotonic() < deadline, "training ended before it logged a step"
        time.sleep(0.05)
    proc.send_signal(signal.SIGTERM)
    stdout, stderr = proc.communicate(timeout=120)
    assert proc.returncode == 3, stderr[-2000:]
    saved = sorted((out / "checkpoints").glob("step_*.pt"))
    assert len(saved) == 1 and 0 < int(saved[0].stem.split("_")[1]) < 100000
    assert "stopped by SIGTERM" in stdout and "--resume" in stdout
    assert json.loads((out / "summary.json").read_text())["stopped_by"] == "SIGTERM"
    step = int(saved[0].stem.split("_")[1])
    done = subprocess.run(_cli(out, workdir, "--resume", f"schedule.steps={step + 2}", "schedule.checkpoint_every=100000"),
                          env=_run_env(), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (out / "checkpoints" / f"step_{step + 2:08d}.pt").is_file()


def _nan_in(term: str):
    from training import trainer

    real = trainer.compute_losses

    def wrapped(*args, **kwargs):
        out = real(*args, **kwargs)
        terms = dict(out.terms)
        terms[term] = terms[term] * float("nan")
        return dataclasses.replace(out, terms=terms, total=out.total + terms[term])

    return wrapped


def test_lr_schedule_is_a_function_of_the_step(trained, workdir: Path) -> None:
    from training.config import OptimConfig

    optim = OptimConfig(lr=3e-4, lr_decay_at=0.75)
    assert optim.lr_at(0, 100) == optim.lr_at(74, 100) == 3e-4 and optim.lr_at(75, 100) == pytest.approx(3e-5)
    assert OptimConfig(lr=1e-4).lr_at(99, 100) == 1e-4  # default: constant, as in the paper
    with pytest.raises(ValueError, match="lr_decay_at"):
        OptimConfig(lr_decay_at=1.0)
    cfg = load_train_config(CONFIGS / "posecnn.yaml", _overrides(workdir, **{
        "schedule.steps": 4, "optim.lr": 1e-3, "optim.lr_decay_at": 0.5, "optim.lr_decay_factor": 0.2}))
    train(cfg, workdir / "lr_schedule", progress=False)
    rows = (workdir / "lr_schedule" / "train_log.csv").read_text().splitlines()
    column = rows[0].split(",").index("lr")
    assert [float(r.split(",")[column]) for r in rows[1:]] == pytest.approx([1e-3, 1e-3, 2e-4, 2e-4])


def test_nan_guard_names_the_term(trained, workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    trained("posecnn")
    from training import trainer

    monkeypatch.setattr(trainer, "compute_losses", _nan_in("smoothness/s3"))
    cfg = load_train_config(CONFIGS / "posecnn.yaml", _overrides(workdir, **{"schedule.steps": 3}))
    with pytest.raises(NonFiniteLossError, match=r"step 1: non-finite loss term 'smoothness/s3'"):
        train(cfg, workdir / "nan", progress=False)
    assert not list((workdir / "nan" / "checkpoints").glob("*.pt")) if (workdir / "nan" / "checkpoints").exists() else True


def test_depth_collapse_is_detected(trained, workdir: Path) -> None:
    trained("posecnn")
    extra = {"schedule.steps": 10, "guards.collapse_inv_depth": 20.0, "guards.collapse_patience": 3}  # 20 > 10.01, the output ceiling
    cfg = load_train_config(CONFIGS / "baseline.yaml", _overrides(workdir, **extra))
    with pytest.raises(DepthCollapseError, match=r"step 3: depth collapse: the mean inverse depth has been below 20"):
        train(cfg, workdir / "collapse", progress=False)
    detector = CollapseDetector(0.02, 2)
    detector.update(1, 0.01)
    detector.update(2, 0.5)  # a healthy step resets the count
    detector.update(3, 0.01)
    with pytest.raises(DepthCollapseError):
        detector.update(4, 0.01)


def test_depth_saturation_is_detected(trained, workdir: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Head biases of +30 put the sigmoid at 1 everywhere (the failure of docs/training.md); the run stops."""
    trained("posecnn")
    from training import trainer

    def saturated_models(cfg):
        depth_net, strategy = build_models(cfg)
        with torch.no_grad():
            for head in depth_net.heads:
                head[1].bias.fill_(30.0)
        return depth_net, strategy

    monkeypatch.setattr(trainer, "build_models", saturated_models)
    cfg = load_train_config(CONFIGS / "posecnn.yaml", _overrides(workdir, **{"schedule.steps": 10,
                                                                             "guards.saturation_patience": 3}))
    with pytest.raises(DepthSaturationError, match=r"step 3: depth saturation: the mean raw inverse depth has been "
                                                   r"within 1% of the upper bound 10.01.*scale_anchor_weight"):
        train(cfg, workdir / "saturation", progress=False)


def test_saturation_detector_counts_consecutive_steps() -> None:
    detector = SaturationDetector(10.01, 0.01, 1e-4, 2)
    detector.update(1, 9.95, 0.5)  # within 1% of the bound
    detector.update(2, 9.80, 0.5)  # a healthy step resets the count
    detector.update(3, 5.0, 1e-6)  # a constant map (here mid-range) counts too
    with pytest.raises(DepthSaturationError, match=r"step 4: .*spatial std of the raw inverse depth has been below"):
        detector.update(4, 0.01, 0.0)
    assert SaturationDetector(10.01, 0.01, 1e-4, 0).update(1, 10.01, 0.0) is None  # patience 0: off


@pytest.mark.slow
def test_ddp_two_cpu_ranks_end_with_identical_weights(trained, workdir: Path) -> None:
    trained("posecnn")
    out = workdir / "ddp"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nnodes=1", "--nproc_per_node=2",
           "-m", "training.cli_train", "--config", str(CONFIGS / "posecnn.yaml"), "--out", str(out), "--no-progress",
           *_overrides(workdir, **{"schedule.steps": 4, "schedule.batch_size": 1})]
    subprocess.run(cmd, check=True, env=_run_env(), timeout=300, capture_output=True)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 4
    assert len(summary["weight_digests"]) == 2 and summary["weight_digests"][0] == summary["weight_digests"][1]
    cfg = load_train_config(CONFIGS / "posecnn.yaml", _overrides(workdir))
    depth_net, _ = build_models(cfg)
    trained_state = torch.load(out / "checkpoints" / "step_00000004.pt", weights_only=True)["depth_net"]
    assert not all(torch.equal(v, trained_state[k]) for k, v in depth_net.state_dict().items())


def test_init_checkpoint_may_be_an_exported_onnx_model(tmp_path: Path) -> None:
    """``model.init_checkpoint=MODEL.onnx`` starts the Depth-CNN from the weights inside a
    vo-export file (as vo-adapt does); a configuration that needs a Pose-CNN from it is refused,
    since the file holds none."""
    from export.onnx import LoadedDepthNet, export_depth_onnx
    from training.nets import DepthNet
    from vo.errors import ModelError

    torch.manual_seed(3)
    net = DepthNet(width=0.125).eval()
    path = tmp_path / "start.onnx"
    export_depth_onnx(LoadedDepthNet(net=net, width=0.125, input_size=(64, 208), config={}, git_revision="test",
                                     step=0), path)
    cfg = load_train_config(CONFIGS / "ddvo.yaml", _overrides(tmp_path, **{"model.init_checkpoint": path}))
    depth_net, _ = build_models(cfg)
    for key, value in net.state_dict().items():
        assert torch.equal(depth_net.state_dict()[key], value), key
    hybrid = load_train_config(CONFIGS / "hybrid.yaml", _overrides(tmp_path, **{"model.init_checkpoint": path}))
    with pytest.raises(ModelError, match="no Pose-CNN"):
        build_models(hybrid)
