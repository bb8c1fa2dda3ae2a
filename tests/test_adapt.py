"""vo-adapt: fine-tuning on the user's own frames lowers their photometric loss, writes a model that
passes the export parity check and that vo-run loads, resumes after a kill, refuses a work folder
that adapts something else; and the shipped model's torch weights are recovered from its ONNX file."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from export.onnx import (
    LoadedDepthNet,
    check_export,
    export_depth_onnx,
    load_depth_net,
    load_depth_net_from_onnx,
)
from tests.conftest import REPO
from training.cli_adapt import main
from training.nets import DepthNet
from vo.data.synth import ensure_sequence
from vo.depth import DEFAULT_MODEL_PATH
from vo.depth.onnx_model import OnnxDepthSource
from vo.errors import ConfigError, ModelError

#: Training size of the tests: a tiny network at a tiny size, so a step takes a fraction of a second.
SIZE_HW = (32, 104)


@pytest.fixture(scope="module")
def frames(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of 10 colour frames (the user's footage) rendered by vo-synth at the training size."""
    root = ensure_sequence(tmp_path_factory.mktemp("synth"), "03", frames=10, width=SIZE_HW[1], height=SIZE_HW[0],
                           seed=3, progress=False)
    return root / "sequences" / "03" / "image_2"


@pytest.fixture(scope="module")
def calib(frames: Path) -> list[str]:
    """``fx fy cx cy`` of the frames, from the P2 line of the sequence's calib.txt."""
    for line in (frames.parent / "calib.txt").read_text().splitlines():
        if line.startswith("P2:"):
            P = np.array(line.split()[1:], dtype=float).reshape(3, 4)
            return [repr(float(v)) for v in (P[0, 0], P[1, 1], P[0, 2], P[1, 2])]
    raise AssertionError("no P2 in calib.txt")


@pytest.fixture(scope="module")
def tiny_model(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An untrained width-0.125 Depth-CNN exported by vo-export's code (a stand-in for the shipped model)."""
    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("model") / "tiny.onnx"
    loaded = LoadedDepthNet(net=DepthNet(width=0.125).eval(), width=0.125, input_size=SIZE_HW, config={},
                            git_revision="test", step=0)
    export_depth_onnx(loaded, path)
    return path


def _adapt(args: list[str]) -> tuple[int, str]:
    """Run ``vo-adapt`` in its own process: exit status and what it printed. Trained in the test
    process, a later test's scipy cKDTree segfaulted (test_synth, in the whole suite only)."""
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run([sys.executable, "-m", "training.cli_adapt", *args], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=600)
    return proc.returncode, proc.stdout + proc.stderr


def _args(frames: Path, calib: list[str], model: Path, out: Path, *extra: str) -> list[str]:
    return [str(frames), "--calib", *calib, "--model", str(model), "--out", str(out), "--batch-size", "2",
            "--checkpoint-every", "2", "--lr", "1e-3", "--threads", "1", "--no-progress", *extra]


def test_the_shipped_weights_are_recovered_from_its_onnx_file() -> None:
    loaded = load_depth_net_from_onnx(DEFAULT_MODEL_PATH)  # checks torch against onnxruntime itself
    assert (loaded.width, loaded.input_size, loaded.step) == (0.25, (64, 208), 7000)
    assert sum(p.numel() for p in loaded.net.parameters()) == 1_977_612  # the model card's count
    assert all(c.ok for c in check_export(DEFAULT_MODEL_PATH, loaded.net))  # the export's own parity check


def test_parity_tolerance_follows_torchs_own_float32_error() -> None:
    """The shipped model's first random batch differs by 1.2e-3 between onnxruntime and torch at
    208x64 because torch's float32 is itself 1.9e-3 from float64 there: the check allows twice
    that, never less than 1e-4."""
    from export.onnx import PARITY_TOLERANCE, ParityCheck

    assert not ParityCheck("x", (1, 3, 8, 8), 5e-4).ok and PARITY_TOLERANCE == 1e-4
    assert ParityCheck("x", (1, 3, 8, 8), 5e-4, float32_error=3e-4).ok
    assert not ParityCheck("x", (1, 3, 8, 8), 7e-4, float32_error=3e-4).ok
    assert ParityCheck("x", (1, 3, 8, 8), 5e-5, float32_error=1e-6).tolerance == PARITY_TOLERANCE


def test_only_depth_nets_written_by_vo_export_can_be_adapted(tmp_path: Path) -> None:
    from tests.onnx_tiny import export_tiny_depth_model

    other = export_tiny_depth_model(tmp_path / "other.onnx", input_size=(104, 32))
    with pytest.raises(ModelError, match="other.onnx"):
        load_depth_net_from_onnx(other)
    with pytest.raises(ModelError, match="not found"):
        load_depth_net_from_onnx(tmp_path / "missing.onnx")


def test_adapting_lowers_the_loss_and_writes_a_checked_model(tmp_path: Path, frames: Path, calib: list[str],
                                                            tiny_model: Path) -> None:
    out = tmp_path / "adapted.onnx"
    status, printed = _adapt(_args(frames, calib, tiny_model, out, "--steps", "8"))
    assert status == 0, printed
    assert "trained to step 8 of 8" in printed and "real images" in printed
    state = json.loads((tmp_path / "adapted.adapt" / "adapt.json").read_text())
    after = state["invocations"][-1]["loss_after"]
    print(f"photometric loss on the frames: {state['loss_before']:.4f} -> {after:.4f}")
    assert after < 0.97 * state["loss_before"]  # measured 1.369 -> 1.140 (-17 %) in 8 steps
    trained = load_depth_net(state["invocations"][-1]["checkpoint"])
    assert trained.input_size == SIZE_HW and trained.config["model"]["pose"] == "ddvo"
    checks = check_export(out, trained.net, real_images=None)  # passes the export's parity check
    assert all(c.ok for c in checks)
    source = OnnxDepthSource(out)  # what vo-run --depth adapted.onnx loads
    assert source.input_size == (SIZE_HW[1], SIZE_HW[0])
    with pytest.raises(ConfigError, match="adapts something else.*lr"):
        main(_args(frames, calib, tiny_model, out, "--steps", "8", "--lr", "2e-3"))


def test_a_killed_adaptation_resumes_where_its_checkpoint_is(tmp_path: Path, frames: Path, calib: list[str],
                                                            tiny_model: Path) -> None:
    out = tmp_path / "adapted.onnx"
    work = tmp_path / "adapted.adapt"
    checkpoints = work / "run" / "checkpoints"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-m", "training.cli_adapt",
                             *_args(frames, calib, tiny_model, out, "--steps", "1000")],
                            cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 240
        while not list(checkpoints.glob("step_*.pt")) and time.monotonic() < deadline and proc.poll() is None:
            time.sleep(0.2)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    saved = sorted(int(p.stem.split("_")[1]) for p in checkpoints.glob("step_*.pt"))
    assert saved, "the killed run wrote no checkpoint"
    killed_at = saved[-1]
    assert not out.exists()  # killed before the export
    target = killed_at + 4
    status, printed = _adapt(_args(frames, calib, tiny_model, out, "--steps", str(target)))
    assert status == 0, printed
    state = json.loads((work / "adapt.json").read_text())
    assert [(i["start_step"], i["end_step"]) for i in state["invocations"]] == [(killed_at, target)]
    with open(work / "run" / "train_log.csv", newline="") as f:
        steps = [int(row["step"]) for row in csv.DictReader(f)]
    assert steps == list(range(1, target + 1))  # one run's log: rows the kill left after the checkpoint dropped
    # a time limit stops after the step that crosses it; the same command then goes on
    status, printed = _adapt(_args(frames, calib, tiny_model, out, "--steps", str(target + 6), "--minutes", "1e-6"))
    assert status == 0, printed
    status, printed = _adapt(_args(frames, calib, tiny_model, out, "--steps", str(target + 6)))
    assert status == 0, printed
    state = json.loads((work / "adapt.json").read_text())
    assert [(i["start_step"], i["end_step"], i["time_limited"]) for i in state["invocations"][1:]] == [
        (target, target + 1, True), (target + 1, target + 6, False)]
