"""vo-run never crashes and never loses a run: stops, textureless stretches, failures, bad frames.

Each case is one a user hit on a real drive (issue 11): a stop longer than the pose graph's
window, a stretch with nothing to track, an exception in a stage, a truncated PNG, and depth in
relative units over more frames than the window.
"""

from __future__ import annotations

import json
import shutil
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vo.cli.entry_points import _launch
from vo.data.frame import Frame, UnreadableFrame
from vo.data.kitti import KittiOdometrySequence
from vo.data.synth.writer import make_params, sequence_trajectory, write_sequence
from vo.depth import make_depth_source
from vo.depth.base import DepthMap
from vo.eval import evaluate_trajectory
from vo.pipeline import run_pipeline
from vo.run_config import RunConfig
from vo.trajectory_io import read_kitti, write_kitti

#: Frames of the moving parts around the stop, and the stop's length: longer than the graph's
#: default window (100 updates), the case that crashed ``vo-run`` on a traffic light.
MOVING_BEFORE, STOP_FRAMES, MOVING_AFTER = 30, 120, 30
#: A default synthetic drive longer than the graph's window (for the relative-unit case).
LONG_FRAMES = 130
BLANK = range(40, 80)  # the textureless stretch: 40 frames of an empty sky


def _vo_run(*args: str) -> int:
    return _launch("vo.cli.run", [*args, "--no-progress"])


def _sim3_ate(result) -> float:
    return evaluate_trajectory(result.gt, result.est, alignments=("sim3",)).to_dict()["ate_rmse_m[sim3]"]


@pytest.fixture(scope="module")
def stop_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A synthetic street driven with a stop: 30 frames, 120 frames standing still, 30 frames."""
    root = tmp_path_factory.mktemp("stop")
    drive = sequence_trajectory(make_params("21", frames=MOVING_BEFORE + MOVING_AFTER))
    poses = np.concatenate([drive[:MOVING_BEFORE], np.repeat(drive[MOVING_BEFORE - 1 : MOVING_BEFORE], STOP_FRAMES, 0),
                            drive[MOVING_BEFORE:]])
    poses_file = root / "stop_poses.txt"
    write_kitti(poses_file, poses)
    write_sequence(root, make_params("21", frames=len(poses), poses=poses_file), progress=False)
    return root


@pytest.fixture(scope="module")
def long_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("long")
    write_sequence(root, make_params("22", frames=LONG_FRAMES), progress=False)
    return root


@pytest.mark.slow
@pytest.mark.parametrize("depth", ["gt", "stereo"])
def test_a_stop_longer_than_the_graph_window_completes(stop_root: Path, tmp_path: Path, depth: str) -> None:
    out = tmp_path / depth
    # A small keyframe store makes the tracker ask the graph for keyframes the stop has pushed out
    # of the window (what crashed: gtsam raised IndexError for a marginalised key).
    assert _vo_run("--root", str(stop_root), "--seq", "21", "--depth", depth, "--out", str(out),
                   "tracking.map_keyframes=8") == 0
    n = MOVING_BEFORE + STOP_FRAMES + MOVING_AFTER
    est, gt = read_kitti(out / "21.txt"), read_kitti(out / "21_gt.txt")
    assert len(est) == len(gt) == n and np.isfinite(est.T_world_cam).all()
    info = json.loads((out / "run.json").read_text())
    ate = info["evaluation"]["ate_rmse_m[sim3]"]
    print(f"stop, {depth}: ATE[sim3] {ate:.4f} m over {gt.path_length():.1f} m, graph {info['graph']}")
    assert info["failure"] is None and info["num_frames"] == n
    # While standing still the estimate stands still too (no drift over 12 s).
    stopped = est.positions_xyz[MOVING_BEFORE : MOVING_BEFORE + STOP_FRAMES]
    assert np.ptp(stopped, axis=0).max() < 0.01 * gt.path_length()
    assert ate < 0.01 * gt.path_length()  # measured: gt 0.007 m, stereo 0.028 m over 50 m


class _BlankStretch:
    """A sequence whose frames in ``BLANK`` show an empty sky: a uniform image without depth."""

    def __init__(self, source: KittiOdometrySequence) -> None:
        self.source = source
        self.native_size, self.gt = source.native_size, source.gt

    def __len__(self) -> int:
        return len(self.source)

    def __iter__(self) -> Iterator[Frame]:
        return (f for f in self.stream() if isinstance(f, Frame))

    def stream(self) -> Iterator[Frame | UnreadableFrame]:
        for frame in self.source.stream():
            if frame.index in BLANK:
                frame = replace(frame, image=np.full_like(frame.image, 170), depth=np.zeros_like(frame.depth))
            yield frame


@pytest.mark.slow
def test_a_textureless_stretch_is_flagged_and_tracking_recovers(long_root: Path) -> None:
    source = KittiOdometrySequence(long_root, "22", camera=2, with_depth=True)
    result = run_pipeline(_BlankStretch(source), make_depth_source("gt"), RunConfig(), progress=False)
    assert result.failure is None and len(result.frames) == LONG_FRAMES
    ok = result.frames.column("dvo_ok")
    after = slice(BLANK.stop + 5, LONG_FRAMES)
    print(f"blank stretch: {int((~ok[BLANK.start:BLANK.stop]).sum())} of {len(BLANK)} flagged, "
          f"{int(ok[after].sum())} of {LONG_FRAMES - BLANK.stop - 5} tracked after it")
    assert not ok[BLANK.start + 1 : BLANK.stop].any()  # nothing to track: every frame flagged
    assert ok[: BLANK.start].all() and ok[after].mean() > 0.95  # tracked before, and again after
    # After the stretch the motion is right again: relative pose over the last 40 frames.
    i, j = LONG_FRAMES - 41, LONG_FRAMES - 1
    rel_est = np.linalg.inv(result.raw.T_world_cam[i]) @ result.raw.T_world_cam[j]
    rel_gt = np.linalg.inv(result.gt.T_world_cam[i]) @ result.gt.T_world_cam[j]
    dist = np.linalg.norm(rel_gt[:3, 3])
    assert np.linalg.norm(rel_est[:3, 3] - rel_gt[:3, 3]) < 0.02 * dist


@pytest.mark.slow
@pytest.mark.parametrize(("stage", "prefetch"), [("depth", "true"), ("depth", "false"), ("tracking", "true")])
def test_an_exception_mid_run_writes_what_was_tracked(long_root: Path, tmp_path: Path, stage: str, prefetch: str,
                                                      capsys: pytest.CaptureFixture[str],
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    import vo.depth.gt
    import vo.tracking

    target = vo.depth.gt.GtDepthSource if stage == "depth" else vo.tracking.Tracker
    method = "predict" if stage == "depth" else "track"
    original = getattr(target, method)

    def failing(self, frame_or_index, *args, **kwargs):
        index = frame_or_index if isinstance(frame_or_index, int) else frame_or_index.index
        if index == 30:
            raise RuntimeError("injected failure")
        return original(self, frame_or_index, *args, **kwargs)

    monkeypatch.setattr(target, method, failing)
    out = tmp_path / "out"
    code = _vo_run("--root", str(long_root), "--seq", "22", "--depth", "gt", "--out", str(out),
                   f"depth.prefetch={prefetch}")  # with it, frame 30's depth fails in the worker thread
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert err[-1].startswith("error: ") and f"the {stage} stage failed at frame 30" in err[-1]
    assert "injected failure" in err[-1]
    info = json.loads((out / "run.json").read_text())
    assert info["failure"]["stage"] == stage and info["failure"]["frame"] == 30
    assert "RuntimeError: injected failure" in info["failure"]["error"] and "Traceback" in info["failure"]["traceback"]
    assert info["num_frames"] == 30 and len(read_kitti(out / "22.txt")) == 30
    assert info["evaluation"]["ate_rmse_m[sim3]"] < 0.01 * read_kitti(out / "22_gt.txt").path_length()


def _copy_with_truncated(root: Path, dest: Path, frames: range) -> Path:
    shutil.copytree(root, dest)
    for i in frames:
        png = dest / "sequences" / "22" / "image_2" / f"{i:06d}.png"
        png.write_bytes(png.read_bytes()[: png.stat().st_size // 2])
    return dest


@pytest.mark.slow
def test_a_truncated_png_is_skipped_and_flagged(long_root: Path, tmp_path: Path) -> None:
    root = _copy_with_truncated(long_root, tmp_path / "data", range(50, 51))
    out = tmp_path / "out"
    assert _vo_run("--root", str(root), "--seq", "22", "--depth", "gt", "--out", str(out)) == 0
    info = json.loads((out / "run.json").read_text())
    assert info["dropped_frames"] == [50] and info["failure"] is None
    assert info["frames"][50]["dropped"] and not info["frames"][50]["dvo_ok"]
    assert sum(f["dropped"] for f in info["frames"]) == 1
    est, gt = read_kitti(out / "22.txt"), read_kitti(out / "22_gt.txt")
    assert len(est) == LONG_FRAMES  # the dropped frame keeps its row (motion-model pose)
    assert info["evaluation"]["ate_rmse_m[sim3]"] < 0.01 * gt.path_length()
    assert np.linalg.norm(est.positions_xyz[50] - gt.positions_xyz[50]) < 0.02 * gt.path_length()


@pytest.mark.slow
def test_many_unreadable_frames_in_a_row_stop_the_run_with_what_was_tracked(long_root: Path, tmp_path: Path,
                                                                            capsys) -> None:
    root = _copy_with_truncated(long_root, tmp_path / "data", range(60, 75))
    out = tmp_path / "out"
    assert _vo_run("--root", str(root), "--seq", "22", "--depth", "gt", "--out", str(out),
                   "max_dropped_frames=5") == 1
    assert "unreadable frames in a row" in capsys.readouterr().err.strip().splitlines()[-1]
    info = json.loads((out / "run.json").read_text())
    assert info["failure"]["stage"] == "read" and info["failure"]["frame"] == 65
    assert info["dropped_frames"] == [60, 61, 62, 63, 64] and info["num_frames"] == 65
    assert len(read_kitti(out / "22.txt")) == 65


class _ScaledDepth:
    """Ground truth divided by a constant: depth in relative units, as a network gives (still
    exact: DVO weighs it as ground truth, so that only the unit differs)."""

    name = "gt/50"
    needs_gt_depth = True
    needs_stereo = False

    def __init__(self, factor: float) -> None:
        self.factor = factor
        self.gt = make_depth_source("gt")

    def predict(self, frame: Frame) -> DepthMap:
        d = self.gt.predict(frame)
        return DepthMap(depth=d.depth / self.factor, valid=d.valid, metric=False, exact=d.exact)


@pytest.mark.slow
@pytest.mark.parametrize("ba", ["off", "on"])
def test_relative_unit_depth_past_the_window_keeps_the_trajectory(long_root: Path, ba: str) -> None:
    source = KittiOdometrySequence(long_root, "22", camera=2, with_depth=True)
    config = RunConfig()
    # The adjustment trusts a relative-unit source (a network) less than metric depth by design
    # (ba.prior_weight against ba.prior_weight_metric); with both weights equal it must not care
    # about the unit either (measured 0.0205 m against 0.0189; with its default weights 0.0375).
    config = replace(config, ba=replace(config.ba, enabled=ba == "on", prior_weight=config.ba.prior_weight_metric))
    metric = run_pipeline(source, make_depth_source("gt"), config, progress=False)
    relative = run_pipeline(source, _ScaledDepth(50.0), config, progress=False)
    assert metric.failure is None and relative.failure is None
    assert len(relative.frames) == LONG_FRAMES and relative.graph_stats["fallbacks"] == 0
    ate_m, ate_r = _sim3_ate(metric), _sim3_ate(relative)
    print(f"relative units: ATE[sim3] {ate_r:.4f} m against {ate_m:.4f} m with metric depth")
    assert ate_r < 1.5 * ate_m + 1e-3
    # The same shape at 1/50 of the scale.
    scale = np.linalg.norm(relative.est.positions_xyz[-1]) / np.linalg.norm(metric.est.positions_xyz[-1])
    assert scale == pytest.approx(1 / 50, rel=0.02)


def test_vo_run_checks_its_arguments_before_loading_a_model(tmp_path: Path, capsys, monkeypatch) -> None:
    import vo.pipeline

    def no_model(*args, **kwargs):
        raise AssertionError("the depth model was loaded before the arguments were checked")

    monkeypatch.setattr(vo.pipeline, "make_depth_source", no_model)
    assert _vo_run("--root", str(tmp_path), "--out", str(tmp_path / "out")) == 1
    assert capsys.readouterr().err.strip().endswith("--seq is required (e.g. --seq 09)")
    assert _vo_run("--root", str(tmp_path), "--seq", "07", "--out", str(tmp_path / "out")) == 1
    assert "sequence folder not found" in capsys.readouterr().err
    assert _vo_run("--video", str(tmp_path), "--out", str(tmp_path / "out")) == 1
    assert "--video needs --calib" in capsys.readouterr().err
