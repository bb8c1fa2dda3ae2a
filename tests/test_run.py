"""vo-run end to end: synthetic (gt depth, smoothing on/off), real KITTI 06 (stereo), videos, bad input."""

from __future__ import annotations

import json
import os
import signal
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from vo.cli.entry_points import _launch
from vo.config import load_config
from vo.data.images import write_png
from vo.data.kitti import KittiOdometrySequence
from vo.data.video import VideoSequence, read_pinhole_calibration
from vo.errors import DataError
from vo.run_config import RunConfig
from vo.trajectory_io import read_kitti, read_tum

sys.path.insert(0, str(Path(__file__).parent))
from onnx_tiny import export_tiny_depth_model  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SYNTH_FRAMES = 100
#: Bound on Sim(3)-aligned ATE of 51 real KITTI 06 frames with SGBM depth at 416x128, as a
#: fraction of the 59.9 m path (measured 0.095 m = 0.16% when written; 1% catches a broken pipeline).
KITTI_STEREO_ATE_FRACTION = 0.01


def _vo_run(*args: str) -> int:
    return _launch("vo.cli.run", [*args, "--no-progress"])


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from vo.data.synth import ensure_sequence

    return ensure_sequence(tmp_path_factory.mktemp("synth"), "00", frames=SYNTH_FRAMES, progress=False)


def _ate(out: Path, alignment: str = "sim3") -> float:
    return json.loads((out / "eval.json").read_text())[f"ate_rmse_m[{alignment}]"]


@pytest.mark.slow
@pytest.mark.parametrize("graph", ["true", "false"])
def test_synthetic_gt_depth_ate_under_one_percent_of_the_path(synth_root: Path, tmp_path: Path, graph: str,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "out"
    assert _vo_run("--dataset", "synthetic", "--root", str(synth_root), "--seq", "00", "--synthetic-frames",
                   str(SYNTH_FRAMES), "--out", str(out), f"graph.enabled={graph}") == 0
    printed = capsys.readouterr().out
    assert "frames/s" in printed and "ate" in printed.lower()
    gt, est, raw = read_kitti(out / "00_gt.txt"), read_kitti(out / "00.txt"), read_kitti(out / "00_raw.txt")
    assert len(gt) == len(est) == len(raw) == SYNTH_FRAMES
    np.testing.assert_allclose(est.T_world_cam[0], np.eye(4), atol=1e-9)
    tum = read_tum(out / "00_tum.txt")
    np.testing.assert_allclose(tum.positions_xyz, est.positions_xyz, atol=1e-9)
    ate = _ate(out)
    print(f"synthetic 00, {SYNTH_FRAMES} frames, graph={graph}: ATE[sim3] {ate:.4f} m, path {gt.path_length():.2f} m")
    assert ate < 0.01 * gt.path_length()
    info = json.loads((out / "run.json").read_text())
    assert info["dataset"] == "synthetic" and info["depth"] == "gt" and info["sequence"] == "00"
    assert info["config"]["graph"]["enabled"] is (graph == "true")
    assert info["num_frames"] == SYNTH_FRAMES and len(info["frames"]) == SYNTH_FRAMES
    assert set(info["timings_s"]) >= {"read", "depth", "tracking", "graph", "output", "total"}
    assert info["frames"][0]["keyframe"] and info["frames"][0]["scale"] is not None
    assert info["interrupted"] is False and info["evaluation"] == json.loads((out / "eval.json").read_text())
    assert info["git_revision"] and "packages" in info["environment"]
    assert (out / "map.ply").stat().st_size > 1000
    if graph == "false":
        np.testing.assert_allclose(est.T_world_cam, raw.T_world_cam, atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("seq", ["00", "03"])
def test_smoothing_is_no_worse_than_raw_tracking_on_synthetic_sequences(
        seq: str, synth_root: Path, tmp_path_factory: pytest.TempPathFactory) -> None:
    """Issue 3: "on synthetic sequences, ATE with smoothing is no worse than without".

    The tracker's raw poses do not depend on the graph, so one run gives both trajectories.
    Measured at 100 frames (ATE[sim3] smoothed / raw): 00 0.023 / 0.035 m, 03 0.041 / 0.067 m;
    sequences 01, 02, 04, 05, 07 and 08 improve by 13-47% too.
    """
    from vo.data.synth import ensure_sequence
    from vo.depth import make_depth_source
    from vo.eval import evaluate_trajectory
    from vo.pipeline import run_pipeline

    root = synth_root if seq == "00" else ensure_sequence(tmp_path_factory.mktemp(f"synth{seq}"), seq,
                                                           frames=SYNTH_FRAMES, progress=False)
    source = KittiOdometrySequence(root, seq, camera=2, with_depth=True)
    result = run_pipeline(source, make_depth_source("gt"), RunConfig(), progress=False)
    assert result.gt is not None and len(result.frames) == SYNTH_FRAMES

    def ate(est) -> float:
        return evaluate_trajectory(result.gt, est, alignments=("sim3",)).to_dict()["ate_rmse_m[sim3]"]

    smoothed, raw = ate(result.est), ate(result.raw)
    print(f"synthetic {seq}: ATE[sim3] smoothed {smoothed:.4f} m, raw {raw:.4f} m")
    assert raw < 0.01 * result.gt.path_length()  # the front end works, so the comparison means something
    assert not np.allclose(result.est.T_world_cam, result.raw.T_world_cam)  # the graph did something
    assert smoothed <= raw


@pytest.mark.slow
def test_real_kitti_06_with_stereo_depth(kitti_root: Path, tmp_path: Path) -> None:
    out = tmp_path / "06"
    assert _vo_run("--root", str(kitti_root), "--seq", "06", "--camera", "0", "--depth", "stereo",
                   "--out", str(out)) == 0
    gt = read_kitti(out / "06_gt.txt")
    assert len(gt) == len(read_kitti(out / "06.txt")) == 51
    ate = _ate(out)
    print(f"KITTI 06, 51 frames, stereo: ATE[sim3] {ate:.3f} m over {gt.path_length():.1f} m")
    assert ate < KITTI_STEREO_ATE_FRACTION * gt.path_length()
    info = json.loads((out / "run.json").read_text())
    assert info["working_size"] == [416, 128] and info["camera"] == 0 and info["depth"] == "stereo"
    assert all(f["dvo_ok"] for f in info["frames"])


@pytest.mark.parametrize(("sig", "code", "prefetch"), [(signal.SIGINT, 130, "false"), (signal.SIGTERM, 143, "false"),
                                                      (signal.SIGINT, 130, "true")])
def test_ctrl_c_or_sigterm_writes_what_was_tracked(synth_root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                   sig: signal.Signals, code: int, prefetch: str) -> None:
    import vo.pipeline

    opened = vo.pipeline.open_frame_source

    class Interrupting:
        def __init__(self, source) -> None:
            self.source = source
            self.native_size, self.gt = source.native_size, source.gt

        def __len__(self) -> int:
            return len(self.source)

        def __iter__(self):
            return iter(self.stream())

        def stream(self):
            for frame in self.source.stream():
                if frame.index == 12:
                    os.kill(os.getpid(), sig)
                yield frame

    monkeypatch.setattr(vo.pipeline, "open_frame_source", lambda *a: (Interrupting(opened(*a)[0]), "00"))
    out = tmp_path / "out"
    assert _vo_run("--dataset", "synthetic", "--root", str(synth_root), "--seq", "00", "--synthetic-frames",
                   str(SYNTH_FRAMES), "--out", str(out), f"depth.prefetch={prefetch}") == code  # 128 + the signal
    info = json.loads((out / "run.json").read_text())
    # The signal comes while frame 12 is read; with prefetch that is in the worker thread while
    # frame 11 is tracked, so the loop stops before or after frame 12, whichever it reaches first.
    tracked = {13} if prefetch == "false" else {12, 13}
    assert info["interrupted"] is True and info["num_frames"] in tracked and info["stopped_by"] == sig.name
    assert len(read_kitti(out / "00.txt")) == info["num_frames"] and (out / "eval.json").is_file()


def _assert_failed_cleanly(code: int, capsys: pytest.CaptureFixture[str], out: Path, expected: str) -> None:
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 1
    assert err[-1].startswith("error: ") and expected in err[-1]
    assert not out.exists()
    assert not [p for p in out.parent.iterdir() if p.name.startswith(f".{out.name}.")]


def test_missing_model_file_fails_cleanly(kitti_root: Path, tmp_path: Path, capsys, monkeypatch) -> None:
    import vo.depth

    out = tmp_path / "out"
    code = _vo_run("--root", str(kitti_root), "--seq", "06", "--camera", "0", "--depth", str(tmp_path / "no.onnx"),
                   "--out", str(out))
    _assert_failed_cleanly(code, capsys, out, "no.onnx: depth model file not found")
    monkeypatch.setattr(vo.depth, "DEFAULT_MODEL_PATH", tmp_path / "models" / "depth.onnx")
    code = _vo_run("--root", str(kitti_root), "--seq", "06", "--camera", "0", "--out", str(out))
    _assert_failed_cleanly(code, capsys, out, "default depth model is not installed; use --depth stereo")


def test_gt_depth_without_depth_folder_fails_cleanly(kitti_root: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    code = _vo_run("--root", str(kitti_root), "--seq", "06", "--camera", "0", "--depth", "gt", "--out", str(out))
    _assert_failed_cleanly(code, capsys, out, "depth_0: ground-truth depth folder not found")


def test_unreadable_video_fails_cleanly(tmp_path: Path, capsys) -> None:
    video, calib = tmp_path / "clip.mp4", tmp_path / "calib.txt"
    video.write_bytes(b"this is not a video" * 50)
    calib.write_text("300 300 160 120\n")
    out = tmp_path / "out"
    pytest.importorskip("torch")
    model = export_tiny_depth_model(tmp_path / "m.onnx", input_size=(64, 32))
    code = _vo_run("--video", str(video), "--calib", str(calib), "--depth", str(model), "--out", str(out))
    _assert_failed_cleanly(code, capsys, out, "OpenCV cannot open this video")


def test_failure_during_the_run_keeps_an_existing_out_folder(synth_root: Path, tmp_path: Path, capsys,
                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    import vo.pipeline

    out = tmp_path / "out"
    out.mkdir()
    (out / "00.txt").write_text("an older result\n")

    def broken(*args, **kwargs):
        raise DataError("frame 5: unreadable image")

    monkeypatch.setattr(vo.pipeline, "run_pipeline", broken)
    code = _vo_run("--dataset", "synthetic", "--root", str(synth_root), "--seq", "00", "--synthetic-frames",
                   str(SYNTH_FRAMES), "--out", str(out))
    assert code == 1 and "frame 5: unreadable image" in capsys.readouterr().err
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.")]
    assert [p.name for p in out.iterdir()] == ["00.txt"] and (out / "00.txt").read_text() == "an older result\n"


def test_video_sources_and_calibration(tmp_path: Path) -> None:
    calib = tmp_path / "calib.txt"
    calib.write_text("# fx fy cx cy\n300 310 32 24\n")
    K = read_pinhole_calibration(calib)
    np.testing.assert_array_equal(K, [[300, 0, 32], [0, 310, 24], [0, 0, 1]])
    rng = np.random.default_rng(0)
    frames = [rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) for _ in range(4)]
    writer = cv2.VideoWriter(str(tmp_path / "clip.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 20, (64, 48))
    for f in frames:
        writer.write(cv2.cvtColor(f, cv2.COLOR_RGB2BGR))
    writer.release()
    video = VideoSequence(tmp_path / "clip.avi", calib, size=(32, 24))
    got = list(video)
    assert len(video) == 4 and len(got) == 4 and video.native_size == (64, 48)
    assert [f.timestamp for f in got] == pytest.approx([0, 0.05, 0.1, 0.15])
    assert got[0].image.shape == (24, 32, 3)
    np.testing.assert_allclose(got[0].K[0, 0], 150.0)
    folder = tmp_path / "images"
    for i, f in enumerate(frames):
        write_png(folder / f"{i:06d}.png", f)
    images = list(VideoSequence(folder, calib))
    assert len(images) == 4 and np.array_equal(images[2].image, frames[2])
    for text, message in [("300 300 32", "four numbers"), ("a b c d", "four numbers"), ("300 300 32 24\n1 2 3 4", "one line"),
                          ("-3 300 32 24", "positive"), ("300 300 900 24", "outside")]:
        calib.write_text(text)
        with pytest.raises(DataError, match=message):
            VideoSequence(folder, calib)
    with pytest.raises(DataError, match="not found"):
        VideoSequence(tmp_path / "missing.mp4", calib)
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match="no images"):
        VideoSequence(tmp_path / "empty", calib)


def test_vo_run_on_an_image_folder_with_an_onnx_model(synth_root: Path, tmp_path: Path) -> None:
    pytest.importorskip("torch")
    model = export_tiny_depth_model(tmp_path / "tiny.onnx")
    seq = KittiOdometrySequence(synth_root, "00")
    calib = tmp_path / "calib.txt"
    K = seq.K
    calib.write_text(f"{K[0, 0]} {K[1, 1]} {K[0, 2]} {K[1, 2]}\n")
    out = tmp_path / "out"
    assert _vo_run("--video", str(synth_root / "sequences" / "00" / "image_2"), "--calib", str(calib),
                   "--depth", str(model), "--max-frames", "8", "--threads", "1", "--out", str(out)) == 0
    info = json.loads((out / "run.json").read_text())
    assert info["dataset"] == "video" and info["depth"] == str(model) and info["depth_metric"] is False
    assert info["num_frames"] == 8 and info["evaluation"] is None and info["config"]["threads"] == 1
    assert sorted(p.name for p in out.iterdir()) == ["image_2.txt", "image_2_raw.txt", "image_2_tum.txt", "map.ply",
                                                     "run.json"]


@pytest.mark.parametrize("mirror", [False, True])
def test_mirror_confidence_reaches_the_keyframes_dvo(synth_root: Path, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch, mirror: bool) -> None:
    """``depth.mirror_confidence=true`` with an ONNX model: every keyframe's DVO reference gets the
    network's disagreement map at the working size; without it, none."""
    pytest.importorskip("torch")
    import vo.tracking

    model = export_tiny_depth_model(tmp_path / "tiny.onnx")
    seen: list[np.ndarray | None] = []
    real = vo.tracking.DvoReference

    def spy(*args, depth_error=None, **kwargs):
        seen.append(depth_error)
        return real(*args, depth_error=depth_error, **kwargs)

    monkeypatch.setattr(vo.tracking, "DvoReference", spy)
    out = tmp_path / "out"
    assert _vo_run("--root", str(synth_root), "--seq", "00", "--depth", str(model), "--max-frames", "6",
                   "--threads", "1", "--out", str(out), f"depth.mirror_confidence={str(mirror).lower()}") == 0
    info = json.loads((out / "run.json").read_text())
    assert seen and info["config"]["depth"]["mirror_confidence"] is mirror
    if mirror:
        assert all(e is not None and e.shape == (info["working_size"][1], info["working_size"][0]) and e.max() > 0
                   for e in seen)
    else:
        assert all(e is None for e in seen)


def test_default_yaml_documents_every_key_and_equals_the_defaults() -> None:
    import dataclasses

    import yaml

    path = REPO / "vo" / "configs" / "default.yaml"
    assert load_config(RunConfig, path) == RunConfig()
    doc = yaml.safe_load(path.read_text())
    text = path.read_text()

    def check(cls: type, node: dict, prefix: str) -> None:
        names = [f.name for f in dataclasses.fields(cls)]
        assert sorted(node) == sorted(names), prefix
        for f in dataclasses.fields(cls):
            value = getattr(cls(), f.name)
            if dataclasses.is_dataclass(value):
                check(type(value), node[f.name], f"{prefix}{f.name}.")

    check(RunConfig, doc, "")
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    assert all("#" in ln for ln in lines if not ln.rstrip().endswith(":")), "every key has a comment"


def test_working_size_follows_the_source_aspect() -> None:
    config = RunConfig()
    assert config.working_size((1241, 376)) == (416, 128)
    assert config.working_size((1226, 370)) == (416, 128)
    assert config.working_size((640, 480)) == (416, 320)
    assert load_config(RunConfig, None, ["keep_aspect=false", "height=100"]).working_size((640, 480)) == (416, 100)


def test_keyframe_map_is_voxel_downsampled_and_capped(rng: np.random.Generator) -> None:
    from vo.keyframe_map import KeyframeMap

    grid = np.stack(np.meshgrid(np.arange(10), np.arange(10), np.arange(10), indexing="ij"), -1).reshape(-1, 3)
    jitter = rng.uniform(-0.2, 0.2, (5, *grid.shape))
    points = (grid[None] + jitter).reshape(-1, 3) + 0.5
    colors = np.full((len(points), 3), 200, np.uint8)
    kmap = KeyframeMap(voxel_size=1.0, max_points=10_000)
    kmap.add(points, colors)
    kmap.add(np.array([[np.nan, 0, 0]]), np.zeros((1, 3), np.uint8))
    xyz, rgb = kmap.points()
    assert len(xyz) == 1000 and np.all(rgb == 200)  # one point per unit voxel
    np.testing.assert_allclose(np.sort(xyz[:, 0])[::100], np.arange(10) + 0.5, atol=0.2)
    capped = KeyframeMap(voxel_size=1.0, max_points=200)
    capped.add(points, colors)
    assert 0 < len(capped.points()[0]) <= 200 and capped.voxel_size in (2.0, 4.0)  # 5^3..6^3 cells at 2


def test_keyframe_map_survives_a_point_far_out() -> None:
    """A long drive crashed in open3d ("voxel_size is too small") when one keyframe's depth held a
    point 1e11 units out: more voxels per axis than int32 indexes. The map coarsens instead."""
    from vo.keyframe_map import KeyframeMap

    points = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 1.0], [0.0, 0.0, 1e11]])
    kmap = KeyframeMap(voxel_size=0.01, max_points=1000)
    kmap.add(points, np.full((3, 3), 100, np.uint8))
    xyz, _ = kmap.points()
    assert len(xyz) >= 2 and np.isclose(xyz[:, 2].max(), 1e11)
    assert 1e11 / kmap.voxel_size < 2**31 and kmap.voxel_size < 1e11 / 2**29  # only as coarse as needed


@pytest.mark.slow
def test_camera_height_gives_metric_scale_end_to_end(synth_root: Path, tmp_path: Path,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    """``--camera-height`` on depth in wrong units: the trajectory comes out in metres.

    The depth source is the ground truth times 0.37 (as a network's relative depth would be);
    1.65 m is the synthetic camera's height (``synth.json``). Without the camera height the
    trajectory would be 0.37 times too small; with it the Sim(3) scale is 1 within 3 %, and
    every keyframe's reported scale (run.json) is about 1 / 0.37.
    """
    import vo.pipeline
    from vo.depth.base import DepthMap

    unit = 0.37
    camera_height = json.loads((synth_root / "sequences" / "00" / "synth.json").read_text())["camera_height_m"]
    real = vo.pipeline.make_depth_source

    class WrongUnits:
        """The gt source, in units of 1/0.37 m, flagged not metric."""

        def __init__(self, inner) -> None:
            self.inner, self.name = inner, inner.name
            self.needs_gt_depth, self.needs_stereo = inner.needs_gt_depth, inner.needs_stereo

        def predict(self, frame):
            d = self.inner.predict(frame)
            return DepthMap.from_depth(d.depth * np.float32(unit), metric=False, valid=d.valid)

    monkeypatch.setattr(vo.pipeline, "make_depth_source", lambda *a, **k: WrongUnits(real(*a, **k)))
    out = tmp_path / "out"
    assert _vo_run("--dataset", "synthetic", "--root", str(synth_root), "--seq", "00", "--synthetic-frames",
                   str(SYNTH_FRAMES), "--max-frames", "60", "--depth", "gt", "--camera-height", str(camera_height),
                   "--out", str(out)) == 0
    evaluation = json.loads((out / "eval.json").read_text())
    info = json.loads((out / "run.json").read_text())
    assert info["config"]["tracking"]["camera_height"] == pytest.approx(camera_height)
    assert info["depth_metric"] is False
    sim3_scale = evaluation["align_scale[sim3]"]
    print(f"camera height {camera_height} m on depth x{unit}: Sim(3) scale {sim3_scale:.4f}, "
          f"ATE[se3] {evaluation['ate_rmse_m[se3]']:.3f} m")
    assert sim3_scale == pytest.approx(1.0, abs=0.03)
    assert evaluation["ate_rmse_m[se3]"] < 0.02 * read_kitti(out / "00_gt.txt").path_length()
    scales = [f["scale"] for f in info["frames"] if f["keyframe"]]
    assert len(scales) >= 5 and all(s is not None for s in scales)
    assert np.median(scales) == pytest.approx(1.0 / unit, rel=0.03)
