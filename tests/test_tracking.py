"""Tracking (vo/tracking.py, vo/scale.py) on short rendered sequences with known depth."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from dvo_scene import K_416, PlaneWorld, ate_rmse, forward_trajectory

from vo.dvo import DvoResult
from vo.errors import ConfigError
from vo.geometry import rotation_angle_deg, se3_exp, se3_inverse
from vo.mapping import MapperUpdate
from vo.scale import align_depth_scale, ground_plane_height
from vo.tracking import Tracker, TrackingConfig

FRAMES = 16


@pytest.fixture(scope="module")
def world() -> PlaneWorld:
    return PlaneWorld(seed=3)


@pytest.fixture(scope="module")
def sequence(world: PlaneWorld) -> tuple[np.ndarray, list[tuple[np.ndarray, np.ndarray]]]:
    gt = forward_trajectory(FRAMES, seed=3)
    return gt, [world.render(T, supersample=1) for T in gt]


def _run(frames, config=None, depth_scales=None, replace=None, mapper=None, metric=False):
    """Track rendered frames with their exact depth (as ``--depth gt``: DVO takes it as exact)."""
    tracker = Tracker(K_416, config or TrackingConfig(), mapper=mapper, exact_depth=True, metric_depth=metric)
    out = []
    for i, (image, depth) in enumerate(frames):
        if replace is not None and i in replace:
            image = replace[i]
        s = 1.0 if depth_scales is None else depth_scales[i]
        out.append(tracker.track(i, 0.1 * i, image, depth * s))
    poses = tracker.finish()
    return tracker, out, np.stack([poses[i] for i in range(len(frames))])


def _path_length(gt: np.ndarray) -> float:
    return float(np.sum(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1)))


def test_trajectory_matches_truth(sequence):
    gt, frames = sequence
    _, out, est = _run(frames)
    assert all(f.dvo_ok for f in out)
    assert 2 <= sum(f.is_keyframe for f in out) < FRAMES
    assert out[0].is_keyframe and np.array_equal(est[0], np.eye(4))
    ate, _ = ate_rmse(est, gt, with_scale=False)
    assert ate < 0.002 * _path_length(gt)
    # Metric depth in, metric poses out: keyframe scales stay 1.
    assert all(abs(f.scale - 1.0) < 0.01 for f in out if f.is_keyframe)
    assert all(f.scale is None for f in out if not f.is_keyframe)


def test_failed_frame_is_flagged_and_tracking_recovers(sequence):
    """Frame 7 is blank (a dropped frame): motion model for it, then back on track."""
    gt, frames = sequence
    blank = np.full_like(frames[7][0], 90.0)
    _, out, est = _run(frames, replace={7: blank})
    assert [i for i, f in enumerate(out) if not f.dvo_ok] == [7]
    assert not out[7].is_keyframe
    ate, _ = ate_rmse(est, gt, with_scale=False)
    assert ate < 0.005 * _path_length(gt)
    # The frames after the failure are tracked as well as before it.
    err_after = np.linalg.norm(est[8:, :3, 3] - gt[8:, :3, 3], axis=1).max()
    assert err_after < 0.005 * _path_length(gt)


def test_tracking_lost_restarts_from_motion_model(sequence):
    """Two blank frames in a row: the second becomes a keyframe at its predicted pose."""
    _, frames = sequence
    blank = np.full_like(frames[0][0], 90.0)
    _, out, est = _run(frames, config=TrackingConfig(lost_after=2), replace={5: blank, 6: blank})
    assert not out[5].dvo_ok and not out[6].dvo_ok and out[6].is_keyframe
    assert np.all(np.isfinite(est))


def test_random_depth_scale_per_frame_gives_one_trajectory_scale(sequence):
    """keyframe_scale="align": each frame's depth comes with its own random scale (as a network
    trained with per-image normalisation and no scale anchor could give)."""
    gt, frames = sequence
    rng = np.random.default_rng(7)
    scales = rng.uniform(0.25, 4.0, FRAMES)
    _, out, est = _run(frames, config=TrackingConfig(keyframe_scale="align"), depth_scales=scales)
    assert all(f.dvo_ok for f in out)
    ate_sim3, fitted = ate_rmse(est, gt, with_scale=True)
    assert ate_sim3 < 0.002 * _path_length(gt)
    # The trajectory is in the units of the first frame's depth: gt = est / scales[0].
    assert fitted == pytest.approx(1.0 / scales[0], rel=0.01)
    # Each keyframe's reported factor undoes its random scale, relative to the first.
    for i, f in enumerate(out):
        if f.is_keyframe:
            assert f.scale * scales[i] == pytest.approx(scales[0], rel=0.01)
    ate_se3, _ = ate_rmse(est, gt, with_scale=False)
    assert ate_se3 > 10 * ate_sim3  # without the scale the trajectory is far off: the check bites


def _stop(step: float, stop_at: int, frames: int) -> np.ndarray:
    """Driving straight at ``step`` metres per frame, standing still from frame ``stop_at`` on."""
    poses = [np.eye(4)]
    for i in range(1, frames):
        poses.append(poses[-1] @ se3_exp(np.array([0, 0, 0, 0, 0, step if i < stop_at else 0.0])))
    return np.stack(poses)


@pytest.mark.parametrize("retry", [True, False])
def test_a_sudden_stop_is_tracked_from_rest(world, retry):
    """At 1.5 m per frame the constant-velocity guess of the first frame after a stop is 1.5 m
    off, outside DVO's basin; retried from the previous frame's pose it is tracked, and so is
    every frame after. Without the retry each later frame repeats the old velocity and fails."""
    gt = _stop(1.5, 7, 12)
    frames = [world.render(T, supersample=1) for T in gt]
    _, out, est = _run(frames, config=TrackingConfig(retry_at_rest=retry))
    failed = [i for i, f in enumerate(out) if not f.dvo_ok]
    if not retry:
        assert failed == list(range(7, 12))
        return
    assert failed == []
    err = np.linalg.norm(est[:, :3, 3] - gt[:, :3, 3], axis=1)
    assert err.max() < 0.005 * _path_length(gt)
    assert np.linalg.norm(est[-1, :3, 3] - est[7, :3, 3]) < 0.01  # it stands still


class _ScriptedReference:
    """Stands in for DVO against a keyframe: the first solve of a frame converges where the
    script says (``first``: frame -> (pose error in degrees of yaw, photometric error)); any other
    solve of that frame lands on the true motion at ``good_error``. Every solve is counted."""

    def __init__(self, truth: dict[int, np.ndarray], first: dict[int, tuple[float, float]], good_error: float,
                 calls: list[int]) -> None:
        self.truth, self.first, self.good_error, self.calls = truth, first, good_error, calls

    def track(self, gray, T_init):
        index = int(gray[0, 0])
        retry = index in self.calls
        self.calls.append(index)
        yaw, error = self.first.get(index, (0.0, self.good_error)) if not retry else (0.0, self.good_error)
        T = self.truth[index] @ se3_exp(np.array([0.0, np.radians(yaw), 0.0, 0.0, 0.0, 0.0]))
        return DvoResult(T_cur_ref=T, information=np.eye(6), in_view_fraction=0.95, photometric_error=error,
                         success=True, iterations=5)


@pytest.mark.parametrize("ratio", [1.5, None])
def test_a_wrong_minimum_with_a_jumped_error_is_tracked_again(monkeypatch, ratio):
    """A success whose photometric error jumps (8 -> 20 levels: a wrong minimum in a sharp turn,
    5 degrees off, that still passes ``max_photometric_error``) is solved again from rest and the
    better solve kept (``retry_error_ratio``, DSO's re-track threshold); a normal frame (8 -> 11,
    within 1.5x) costs no extra solve. With ``retry_error_ratio=None`` only failures are retried."""
    gt = forward_trajectory(10, seed=3)
    calls: list[int] = []
    truth: dict[int, np.ndarray] = {}  # T_cur_ref of frame i against the keyframe, set as keyframes come
    first = {4: (0.0, 11.0), 6: (5.0, 20.0)}
    refs: list[_ScriptedReference] = []

    def reference(gray, depth, K, config, depth_error=None):
        kf = int(gray[0, 0])
        for i in range(len(gt)):
            truth[i] = se3_inverse(gt[i]) @ gt[kf]
        refs.append(_ScriptedReference(dict(truth), first, 8.0, calls))
        return refs[-1]

    monkeypatch.setattr("vo.tracking.DvoReference", reference)
    tracker = Tracker(K_416, TrackingConfig(retry_error_ratio=ratio, extra_keyframes=0, keyframe_translation=1e9,
                                            keyframe_rotation_deg=1e9))
    depth = np.full((128, 416), 10.0, np.float32)
    out = [tracker.track(i, 0.1 * i, np.full((128, 416), float(i), np.float32), depth) for i in range(len(gt))]
    est = tracker.finish()
    yaw_error = rotation_angle_deg((se3_inverse(gt[6]) @ est[6])[:3, :3])
    assert calls.count(4) == 1  # within the ratio: solved once
    if ratio is None:
        assert calls.count(6) == 1 and not out[6].from_rest and yaw_error == pytest.approx(5.0, abs=0.01)
        return
    assert calls.count(6) == 3  # from the previous pose and from the keyframe's
    assert out[6].from_rest and out[6].photometric_error == 8.0 and yaw_error < 1e-6
    assert [i for i, f in enumerate(out) if f.from_rest] == [6]


class _MovingMapper:
    """Stands in for the bundle adjustment: moves every new keyframe by one world-frame
    correction, as a window that shifts a keyframe after the front end has tracked it."""

    def __init__(self, correction: np.ndarray) -> None:
        self.correction = correction

    def add_keyframe(self, index, gray, depth, T_world_cam):
        return MapperUpdate(poses={index: self.correction @ T_world_cam}, depth=None, relative=None, stats={})


def test_a_keyframe_moved_by_the_mapper_keeps_the_tracked_velocity(sequence):
    """The next frame's guess continues the tracked motion from the moved keyframe; the mapper's
    correction is not read as a frame's motion (if it were, DVO would start every frame after a
    keyframe a correction off, and lose track)."""
    gt, frames = sequence
    correction = se3_exp(np.array([0.0, np.radians(3.0), 0.0, 1.2, 0.0, 0.6]))
    _, out, est = _run(frames, mapper=_MovingMapper(correction))
    keyframes = [i for i, f in enumerate(out) if f.is_keyframe]
    assert len(keyframes) >= 3
    assert all(f.dvo_ok for f in out)
    # Every step into a frame that is not a keyframe is the true motion (the ones into keyframes
    # carry the correction by construction).
    for i in range(1, FRAMES):
        if i in keyframes:
            continue
        step, true = se3_inverse(est[i - 1]) @ est[i], se3_inverse(gt[i - 1]) @ gt[i]
        err = se3_inverse(true) @ step
        assert np.linalg.norm(err[:3, 3]) < 0.02 * np.linalg.norm(true[:3, 3]), i
        assert rotation_angle_deg(err) < 0.1, i


def test_camera_height_gives_metric_scale(sequence):
    gt, frames = sequence
    unit = 3.7  # depth arrives in units of 1/3.7 m
    config = TrackingConfig(camera_height=1.65)
    _, out, est = _run(frames, config=config, depth_scales=np.full(FRAMES, 1.0 / unit))
    assert out[0].scale == pytest.approx(unit, rel=0.01)
    assert all(f.scale == pytest.approx(unit, rel=0.02) for f in out if f.is_keyframe)
    ate, _ = ate_rmse(est, gt, with_scale=False)
    assert ate < 0.005 * _path_length(gt)


def test_source_scale_does_not_drift_with_distance_dependent_depth_error(sequence):
    """Depth that compresses distance (z^0.8, the typical error of a learned depth map): chaining
    keyframe alignments compounds it into a drifting scale; the source's own scale does not."""
    gt, frames = sequence
    distorted = [(image, np.where(depth > 0, depth**0.8, 0.0)) for image, depth in frames]
    errors = {}
    for mode in ("source", "align"):
        _, out, est = _run(distorted, config=TrackingConfig(keyframe_scale=mode))
        scales = [f.scale for f in out if f.is_keyframe]
        errors[mode] = ate_rmse(est, gt, with_scale=True)[0]
        print(f"{mode}: keyframe scales {np.round(scales, 3)}, ATE after Sim(3) {errors[mode]:.4f} m")
        if mode == "source":
            assert scales == [1.0] * len(scales)
    assert errors["source"] < 0.5 * errors["align"]


@pytest.mark.parametrize(("ratio", "metric"), [(1.5, False), (None, False), (1.5, True)])
def test_a_frame_whose_depth_has_the_wrong_unit_does_not_become_a_keyframe(sequence, ratio, metric):
    """Frames 6-9 arrive with depth 2.5x too near, as a network gives a wall filling the view
    (``unit_outlier_ratio``). None of them becomes a keyframe: tracking stays on the keyframe
    before, and the next keyframe comes at frame 10, so the trajectory keeps its scale. Without
    the check they become keyframes and the frames after them come out 2.5x short; a metric
    source is never checked."""
    gt, frames = sequence
    scales = np.ones(FRAMES)
    scales[6:10] = 0.4
    _, out, est = _run(frames, config=TrackingConfig(unit_outlier_ratio=ratio), depth_scales=scales, metric=metric)
    ate = ate_rmse(est, gt, with_scale=False)[0]
    if ratio is None or metric:
        assert not any(f.unit_outlier for f in out)
        assert any(f.is_keyframe for f in out[6:10])
        assert ate > 0.02 * _path_length(gt)
        return
    assert not any(f.is_keyframe for f in out[6:10]) and out[10].is_keyframe
    assert [i for i, f in enumerate(out) if f.unit_outlier] == list(range(6, 10))
    assert all(f.dvo_ok for f in out)
    assert all(f.scale == 1.0 for f in out if f.is_keyframe)
    assert ate < 0.005 * _path_length(gt)


def test_a_long_wrong_unit_takes_the_geometrys_then_the_sources(sequence):
    """From frame 4 on every depth is 2.5x too near. With ``unit_outlier_frames`` 2: two frames
    stay off a keyframe, the due frames among the next two become keyframes at the factor that
    aligns them to the geometry, and after that the next due frame is a keyframe at the source's
    unit (a disagreement that long is the source's unit having moved); from there on the frames
    agree with it."""
    _, frames = sequence
    scales = np.where(np.arange(FRAMES) >= 4, 0.4, 1.0)
    _, out, _ = _run(frames, config=TrackingConfig(unit_outlier_frames=2), depth_scales=scales)
    outliers = [i for i, f in enumerate(out) if f.unit_outlier]
    assert len(outliers) == 4 and outliers[:2] == [4, 5] and not out[4].is_keyframe and not out[5].is_keyframe
    assert all(out[i].is_keyframe and out[i].scale == pytest.approx(2.5, rel=0.02) for i in outliers[2:])
    given = next(i for i, f in enumerate(out) if f.is_keyframe and i > outliers[-1])
    assert out[given].scale == 1.0 and not any(f.unit_outlier for f in out[given:])
    assert all(f.dvo_ok for f in out)


def test_the_first_keyframes_unit_is_not_held_against_the_next(sequence):
    """The first frame's depth is 2.5x too near: nothing vouches for its unit, so the next
    keyframe is not checked against it and comes at the source's unit (as without the check: the
    trajectory's unit changes once, and holds from there), instead of every later frame being
    judged wrong against the first."""
    _, frames = sequence
    scales = np.ones(FRAMES)
    scales[0] = 0.4
    _, out, _ = _run(frames, depth_scales=scales)
    assert not any(f.unit_outlier for f in out)
    assert all(f.scale == 1.0 for f in out if f.is_keyframe)
    assert all(f.dvo_ok for f in out)


class _SeeingReference(_ScriptedReference):
    """A scripted reference that also says how much of the keyframe each frame sees."""

    def __init__(self, *args, in_view: dict[int, float]) -> None:
        super().__init__(*args)
        self.in_view = in_view

    def track(self, gray, T_init):
        result = super().track(gray, T_init)
        return dataclasses.replace(result, in_view_fraction=self.in_view.get(int(gray[0, 0]), 0.95))


def test_a_frame_with_the_wrong_unit_that_sees_too_little_becomes_a_keyframe_at_the_geometrys(monkeypatch):
    """Driving at a wall 30 m ahead, frames 5-7 come with depth 2.5x too near. Frame 5 already
    sees too little of the keyframe to track on it (0.3, under half of ``keyframe_min_in_view``):
    it becomes a keyframe at the factor that aligns it to the keyframe's geometry (2.5), not at
    the source's unit. Frames 6 and 7, seeing enough of it, stay off; frame 8 is a keyframe at the
    source's unit again."""
    gt = _stop(0.5, 10, 10)
    truth: dict[int, np.ndarray] = {}

    def reference(gray, depth, K, config, depth_error=None):
        kf = int(gray[0, 0])
        for i in range(len(gt)):
            truth[i] = se3_inverse(gt[i]) @ gt[kf]
        return _SeeingReference(dict(truth), {}, 8.0, [], in_view={5: 0.3})

    monkeypatch.setattr("vo.tracking.DvoReference", reference)
    tracker = Tracker(K_416, TrackingConfig(extra_keyframes=0, keyframe_translation=1e-6, retry_at_rest=False))
    out = []
    for i in range(len(gt)):
        wall = 30.0 - gt[i][2, 3]
        depth = np.full((128, 416), wall * (0.4 if 5 <= i <= 7 else 1.0), np.float32)
        out.append(tracker.track(i, 0.1 * i, np.full((128, 416), float(i), np.float32), depth))
    assert [i for i, f in enumerate(out) if f.unit_outlier] == [5, 6, 7]
    assert out[5].is_keyframe and out[5].scale == pytest.approx(2.5, rel=0.01)
    assert not out[6].is_keyframe and not out[7].is_keyframe
    assert out[8].is_keyframe and out[8].scale == 1.0 and not out[8].unit_outlier
    assert all(f.scale == 1.0 for i, f in enumerate(out) if f.is_keyframe and i != 5)


def test_unit_outlier_ratio_must_be_above_one():
    with pytest.raises(ConfigError, match="unit_outlier_ratio must be above 1"):
        TrackingConfig(unit_outlier_ratio=0.8)
    with pytest.raises(ConfigError, match="unit_outlier_frames must be 0 or more"):
        TrackingConfig(unit_outlier_frames=-1)
    assert TrackingConfig(unit_outlier_ratio=None).unit_outlier_ratio is None


@pytest.mark.parametrize(("sigma", "metric"), [(5.0, False), (None, False), (5.0, True)])
def test_each_keyframe_measures_its_road_attitude_in_the_graph(sequence, sigma, metric):
    """With a graph and relative-unit depth, every keyframe whose depth shows the road adds one
    attitude measurement (``road_attitude_sigma_deg``), its direction in the world set by the
    first: the plane world's road normal, the world's y axis, to a tenth of a degree. None adds
    none, and neither does metric depth."""
    from vo.graph import PoseGraph

    _, frames = sequence
    graph = PoseGraph()
    tracker = Tracker(K_416, TrackingConfig(road_attitude_sigma_deg=sigma), graph, metric_depth=metric)
    out = [tracker.track(i, 0.1 * i, image, depth) for i, (image, depth) in enumerate(frames)]
    keyframes = sum(f.is_keyframe for f in out)
    assert keyframes >= 2
    if sigma is None or metric:
        assert graph.stats.attitude_factors == 0
        return
    assert graph.stats.attitude_factors == keyframes
    assert np.degrees(np.arccos(tracker._road_world @ np.array([0.0, 1.0, 0.0]))) < 0.1


def test_road_attitude_sigma_must_be_positive():
    with pytest.raises(ConfigError, match="road_attitude_sigma_deg"):
        TrackingConfig(road_attitude_sigma_deg=0.0)


def test_retry_error_ratio_must_be_above_one():
    with pytest.raises(ConfigError, match="retry_error_ratio must be above 1"):
        TrackingConfig(retry_error_ratio=1.0)
    assert TrackingConfig(retry_error_ratio=None).retry_error_ratio is None


def test_camera_height_must_be_positive():
    with pytest.raises(ConfigError, match="camera_height must be positive"):
        TrackingConfig(camera_height=-1.65)
    with pytest.raises(ConfigError, match="keyframe_scale must be one of"):
        TrackingConfig(keyframe_scale="median")


def test_keyframe_points_lie_on_the_world(sequence, world):
    gt, frames = sequence
    tracker, out, est = _run(frames, config=TrackingConfig(map_stride=8))
    points, colours = tracker.keyframe_points()
    n_kf = sum(f.is_keyframe for f in out)
    assert points.dtype == np.float32 and colours.dtype == np.uint8
    assert points.shape == colours.shape and len(points) > 200 * n_kf
    # Distance of every map point to the nearest plane of the world (in the first camera's frame).
    dist = np.min([np.abs(points @ n - c) for n, c in world.planes], axis=0)
    assert np.percentile(dist, 95) < 0.05
    last_points, _ = tracker.keyframe_points(last=1)
    assert 0 < len(last_points) < len(points)


def test_align_depth_scale_recovers_factor(world):
    T0, T1 = np.eye(4), forward_trajectory(2, seed=5)[1]
    _, d0 = world.render(T0, supersample=1)
    _, d1 = world.render(T1, supersample=1)
    s = align_depth_scale(d0, se3_inverse(T1) @ T0, d1 / 2.5, K_416)
    assert s == pytest.approx(2.5, rel=0.005)
    assert align_depth_scale(d0, se3_inverse(T1) @ T0, np.zeros_like(d1), K_416) is None


def test_ground_plane_height(world):
    _, depth = world.render(np.eye(4), supersample=1)
    plane = ground_plane_height(depth * 0.1, K_416)
    assert plane is not None
    assert plane.height == pytest.approx(0.165, rel=0.01)
    assert plane.normal[1] > 0.99
    # A view with no ground (the lower half masked out) gives None, not a wall.
    no_ground = depth.copy()
    no_ground[64:] = 0
    assert ground_plane_height(no_ground, K_416) is None
