"""Pose graph (vo/graph.py): smoothing helps on a rendered sequence, robust kernel, API."""

from __future__ import annotations

import numpy as np
import pytest
from dvo_scene import K_416, PlaneWorld, ate_rmse, forward_trajectory

from vo.geometry import se3_exp, se3_inverse
from vo.graph import GraphConfig, PoseGraph, block_diagonal_information, condition_information
from vo.tracking import Tracker, TrackingConfig


def _track(frames, graph):
    tracker = Tracker(K_416, TrackingConfig(extra_keyframes=1), graph)
    online = [tracker.track(i, 0.1 * i, image, depth) for i, (image, depth) in enumerate(frames)]
    raw = tracker.poses
    final = tracker.finish()
    n = len(frames)
    return np.stack([raw[i] for i in range(n)]), np.stack([final[i] for i in range(n)]), online


def test_smoothing_is_no_worse_than_raw_tracking():
    world = PlaneWorld(seed=4)
    gt = forward_trajectory(20, seed=4)
    frames = [world.render(T, supersample=1) for T in gt]
    graph = PoseGraph(GraphConfig())
    raw, smoothed, _ = _track(frames, graph)
    ate_raw, _ = ate_rmse(raw, gt, with_scale=False)
    ate_smooth, _ = ate_rmse(smoothed, gt, with_scale=False)
    assert ate_raw < 0.01  # the raw front end works, so the comparison means something
    assert ate_smooth <= ate_raw
    # The online (iSAM2) estimates exist for every frame; after the batch solve estimate() is its result.
    assert sorted(graph.estimates()) == list(range(20)) and len(graph) == 20
    np.testing.assert_allclose(graph.estimate(7), smoothed[7])
    # Without a graph the tracker's final poses are its raw poses.
    raw_only, final_only, _ = _track(frames, None)
    np.testing.assert_allclose(final_only, raw_only)


def _chain(n: int, rng: np.random.Generator) -> list[np.ndarray]:
    poses = [np.eye(4)]
    for _ in range(n - 1):
        poses.append(poses[-1] @ se3_exp([0.0, 0.02, 0.0, 0.0, 0.0, 1.0] + rng.normal(0, 0.01, 6)))
    return poses


def _solve_with_outlier(kernel: str) -> float:
    """Chain with (i, i+1) and (i, i+2) measurements, noise 1 mm / 1 mrad, one 2 m outlier."""
    rng = np.random.default_rng(0)
    gt = _chain(12, rng)
    graph = PoseGraph(GraphConfig(robust_kernel=kernel, information_scale=1.0))
    info = np.eye(6) * 1e6
    for i, T in enumerate(gt):
        graph.add_pose(i, T @ se3_exp(rng.normal(0, 0.05, 6)) if i else T)
    for i in range(len(gt)):
        for j in (i + 1, i + 2):
            if j < len(gt):
                T_i_j = se3_inverse(gt[i]) @ gt[j] @ se3_exp(rng.normal(0, 1e-3, 6))
                if (i, j) == (5, 6):
                    T_i_j = T_i_j @ se3_exp([0.0, 0.0, 0.0, 2.0, 0.0, 0.0])
                graph.add_between(i, j, T_i_j, info)
    graph.update()
    est = graph.optimize()
    return max(float(np.linalg.norm(est[i][:3, 3] - gt[i][:3, 3])) for i in range(len(gt)))


def test_robust_kernel_down_weights_an_outlier():
    err_huber = _solve_with_outlier("huber")
    err_cauchy = _solve_with_outlier("cauchy")
    err_plain = _solve_with_outlier("none")
    assert err_plain > 0.2  # the outlier drags a plain least-squares graph
    assert err_huber < 0.1 * err_plain
    assert err_cauchy < 0.05


def test_online_estimate_of_one_node_is_the_isam2_estimate():
    """estimate(i) reads one node out of iSAM2 (no full read-back per frame) and agrees with the
    full estimate; a node added after the last update() is its initial guess."""
    rng = np.random.default_rng(1)
    gt = _chain(6, rng)
    graph = PoseGraph(GraphConfig(information_scale=1.0))
    for i, T in enumerate(gt):
        graph.add_pose(i, T @ se3_exp(rng.normal(0, 0.05, 6)) if i else T)
        if i:
            graph.add_between(i - 1, i, se3_inverse(gt[i - 1]) @ T, np.eye(6) * 1e6)
        graph.update()
    everything = graph.estimates()
    for i in range(6):
        np.testing.assert_allclose(graph.estimate(i), everything[i], atol=1e-12)
        assert np.linalg.norm(graph.estimate(i)[:3, 3] - gt[i][:3, 3]) < 0.01
    late = se3_exp([0.0, 0.0, 0.0, 9.0, 0.0, 0.0])
    graph.add_pose(6, late)
    np.testing.assert_allclose(graph.estimate(6), late)
    with pytest.raises(KeyError):
        graph.estimate(7)
    graph.add_pose(9, late)
    with pytest.raises(ValueError, match="not after"):
        graph.add_pose(8, np.eye(4))


def test_disabled_graph_passes_initial_guesses_through():
    graph = PoseGraph(GraphConfig(enabled=False))
    T = se3_exp([0.1, 0.0, 0.0, 1.0, 0.0, 0.0])
    graph.add_pose(0, np.eye(4))
    graph.add_pose(1, T)
    graph.add_between(0, 1, np.eye(4), np.eye(6))
    np.testing.assert_allclose(graph.optimize()[1], T)


def test_bad_measurements_are_refused():
    graph = PoseGraph()
    graph.add_pose(0, np.eye(4))
    with pytest.raises(ValueError, match="must be added"):
        graph.add_between(0, 1, np.eye(4), np.eye(6))
    graph.add_pose(1, np.eye(4))
    with pytest.raises(ValueError, match="no positive rotation or translation"):
        graph.add_between(0, 1, np.eye(4), np.zeros((6, 6)))
    with pytest.raises(ValueError, match="finite"):
        graph.add_between(0, 1, np.eye(4), np.full((6, 6), np.nan))
    with pytest.raises(ValueError, match="already"):
        graph.add_pose(1, np.eye(4))
    with pytest.raises(ValueError, match="robust_kernel"):
        GraphConfig(robust_kernel="tukey")


def test_condition_information_caps_the_unit_free_condition_number():
    rng = np.random.default_rng(3)
    A = rng.normal(size=(6, 6))
    good = A @ A.T + 6 * np.eye(6)
    np.testing.assert_allclose(condition_information(good), good, rtol=1e-9)  # well conditioned: unchanged
    # A measurement that saw no forward motion (translation z unobserved), in tiny depth units:
    # the rank-5 matrix becomes positive definite, with the cap holding in the scaled units.
    J = rng.normal(size=(500, 6))
    J[:, 5] = 0.0
    units = np.diag(np.repeat([1.0, 50.0], 3))
    degenerate = units @ J.T @ J @ units
    fixed = condition_information(degenerate, 1e-6)
    assert np.linalg.eigvalsh(degenerate)[0] < 1e-9 * np.linalg.eigvalsh(degenerate)[-1]
    d = np.sqrt(np.repeat([np.trace(degenerate[:3, :3]), np.trace(degenerate[3:, 3:])], 3) / 3)
    eig = np.linalg.eigvalsh(fixed / np.outer(d, d))
    assert eig[0] == pytest.approx(1e-6 * eig[-1], rel=1e-3)
    # Observed directions kept (to the cap's size: 1e-6 of the largest entry).
    np.testing.assert_allclose(fixed[:5, :5], degenerate[:5, :5], rtol=0, atol=1e-5 * np.abs(degenerate).max())
    # The same measurement in other units gets the same conditioning (unit-free).
    S = np.diag(np.repeat([1.0, 50.0], 3))
    np.testing.assert_allclose(condition_information(S @ degenerate @ S), S @ fixed @ S, rtol=1e-6)
    with pytest.raises(ValueError, match="no positive"):
        condition_information(np.diag([1.0, 1, 1, 0, 0, 0]))


def test_motion_edge_information_is_isotropic_per_block():
    info = np.diag([1.0, 2.0, 3.0, 40.0, 50.0, 60.0])
    info[0, 5] = info[5, 0] = 0.5
    np.testing.assert_allclose(block_diagonal_information(info), np.diag([2.0, 2, 2, 50, 50, 50]))


def _step(graph: PoseGraph, i: int, T: np.ndarray, info: np.ndarray, attitude: bool = False) -> None:
    graph.add_pose(i, T)
    if i:
        graph.add_between(i - 1, i, np.linalg.inv(_pose_at(i - 1)) @ _pose_at(i), info)
    if attitude:
        down = np.array([0.0, 1.0, 0.0])
        graph.add_attitude(i, _pose_at(i)[:3, :3].T @ down, down, 0.05)
    graph.update()


def _pose_at(i: int) -> np.ndarray:
    return se3_exp([0.0, 0.01 * i, 0.0, 0.0, 0.0, 1.0 * i])


def test_marginalised_nodes_keep_their_estimate():
    graph = PoseGraph(GraphConfig(window=3))
    for i in range(10):
        _step(graph, i, _pose_at(i), np.eye(6) * 1e4)
    # Node 0 has left the smoother (gtsam raises IndexError for it): its estimate when added.
    np.testing.assert_allclose(graph.estimate(0), _pose_at(0), atol=1e-6)
    np.testing.assert_allclose(graph.estimate(9), _pose_at(9), atol=1e-6)
    # A measurement on a node outside the window goes to the batch solve only.
    graph.add_between(0, 9, np.linalg.inv(_pose_at(0)) @ _pose_at(9), np.eye(6))
    assert graph.stats.skipped_factors == 1
    graph.optimize()
    assert graph.stats.fallbacks == 0 and not graph.stats.batch_failed


def test_kept_nodes_stay_in_the_window():
    graph = PoseGraph(GraphConfig(window=3))
    for i in range(10):
        graph.keep(0)
        _step(graph, i, _pose_at(i), np.eye(6) * 1e4)
    graph.add_between(0, 9, np.linalg.inv(_pose_at(0)) @ _pose_at(9), np.eye(6))
    assert graph.stats.skipped_factors == 0


@pytest.mark.parametrize("attitude", [False, True])
def test_a_failed_smoother_step_is_recovered_and_counted(monkeypatch: pytest.MonkeyPatch, attitude: bool):
    """Also with an attitude measurement on every node: it holds 2 of a pose's 6 directions, so
    the re-seeded window still needs its prior (without one the re-seed itself fails)."""
    graph = PoseGraph(GraphConfig(window=5))
    for i in range(8):
        _step(graph, i, _pose_at(i), np.eye(6) * 1e4, attitude)
    broken = graph._smoother

    class Failing:
        def __getattr__(self, name):
            return getattr(broken, name)

        def update(self, *args):
            raise RuntimeError("Indeterminant linear system detected while working near variable 8")

    graph._smoother = Failing()
    noisy = _pose_at(8) @ se3_exp([0.0, 0.0, 0.0, 0.0, 0.0, 0.3])
    _step(graph, 8, noisy, np.eye(6) * 1e4, attitude)  # the initial guess is 0.3 off; the measurement is right
    for i in range(9, 14):
        _step(graph, i, _pose_at(i), np.eye(6) * 1e4, attitude)
    assert graph.stats.fallbacks == 1 and graph.stats.fallback_steps == [8]
    assert "Indeterminant" in graph.stats.errors[0]
    assert len(graph.stats.errors) == 1  # the re-seed worked (no "priors only" note)
    # The re-seeded smoother used the window's factors: node 8 is where its measurement puts it.
    np.testing.assert_allclose(graph.estimate(13)[:3, 3], _pose_at(13)[:3, 3], atol=1e-4)
    final = graph.optimize()
    np.testing.assert_allclose(final[8][:3, 3], _pose_at(8)[:3, 3], atol=1e-4)
    assert graph.stats.to_dict()["fallbacks"] == 1


def test_a_failed_batch_solve_keeps_the_online_estimates(monkeypatch: pytest.MonkeyPatch):
    import gtsam

    graph = PoseGraph(GraphConfig())
    for i in range(5):
        _step(graph, i, _pose_at(i), np.eye(6) * 1e4)

    class Failing:
        def __init__(self, *args):
            pass

        def optimize(self):
            raise RuntimeError("Indeterminant linear system")

    monkeypatch.setattr(gtsam, "LevenbergMarquardtOptimizer", Failing)
    final = graph.optimize()
    assert graph.stats.batch_failed and sorted(final) == list(range(5))
    np.testing.assert_allclose(final[4], _pose_at(4), atol=1e-6)


def _biased_chain(attitude_sigma: float | None) -> tuple[np.ndarray, np.ndarray]:
    """A straight 40-step drive whose relative measurements all pitch up by 0.5 deg and yaw left
    by 0.3 deg (a biased front end), with or without an attitude measurement per pose that says
    the road's normal (camera y, down) is the world's down. Returns (gt, final poses)."""
    n = 40
    gt = [np.eye(4)]
    for _ in range(n - 1):
        gt.append(gt[-1] @ se3_exp([0.0, 0.0, 0.0, 0.0, 0.0, 1.0]))
    graph = PoseGraph(GraphConfig(information_scale=1.0))
    bias = se3_exp([np.radians(0.5), np.radians(0.3), 0.0, 0.0, 0.0, 0.0])
    info = np.diag([1e4, 1e4, 1e4, 1e2, 1e2, 1e2])  # 0.57 deg and 0.1 m per step
    down = np.array([0.0, 1.0, 0.0])
    T = np.eye(4)
    for i in range(n):
        if i:
            T = T @ (se3_inverse(gt[i - 1]) @ gt[i]) @ bias
        graph.add_pose(i, T)
        if i:
            graph.add_between(i - 1, i, se3_inverse(gt[i - 1]) @ gt[i] @ bias, info)
        if attitude_sigma is not None:
            graph.add_attitude(i, gt[i][:3, :3].T @ down, down, attitude_sigma)
        graph.update()
    final = graph.optimize()
    return np.stack(gt), np.stack([final[i] for i in range(n)])


def _tilt_and_heading_deg(T: np.ndarray) -> tuple[float, float]:
    """Angle of the camera's y axis from the world's, and of its z axis about the world's y."""
    y, z = T[:3, 1], T[:3, 2]
    return float(np.degrees(np.arccos(np.clip(y[1], -1, 1)))), float(np.degrees(np.arctan2(z[0], z[2])))


def test_attitude_measurements_hold_pitch_and_roll_but_not_heading():
    gt, free = _biased_chain(None)
    _, held = _biased_chain(np.radians(2.0))
    tilt_free, heading_free = _tilt_and_heading_deg(free[-1])
    tilt_held = [_tilt_and_heading_deg(T)[0] for T in held]
    heading_held = _tilt_and_heading_deg(held[-1])[1]
    assert tilt_free > 15.0  # 39 steps of 0.5 deg: the bias accumulates without them
    # Each pose's own measurement holds it: within the measurement's 2 deg at the open end, where
    # only one neighbour pulls, and to a fifth of a degree away from it (free: 4-18 deg there).
    assert max(tilt_held) < 2.0 and max(tilt_held[:-8]) < 0.2
    # Heading is not observed by a vertical direction: it drifts about the same with and without.
    assert abs(heading_free) > 8.0 and heading_held == pytest.approx(heading_free, abs=1.0)
    # The path stays level with them: the height error at the end is far smaller.
    assert abs(held[-1][1, 3] - gt[-1][1, 3]) < 0.1 * abs(free[-1][1, 3] - gt[-1][1, 3])


def test_bad_attitude_measurements_are_refused():
    graph = PoseGraph(GraphConfig())
    graph.add_pose(0, np.eye(4))
    down = np.array([0.0, 1.0, 0.0])
    with pytest.raises(ValueError, match="pose 3 must be added"):
        graph.add_attitude(3, down, down, 0.1)
    with pytest.raises(ValueError, match="sigma must be positive"):
        graph.add_attitude(0, down, down, 0.0)
    with pytest.raises(ValueError, match="camera direction"):
        graph.add_attitude(0, np.zeros(3), down, 0.1)
    with pytest.raises(ValueError, match="world direction"):
        graph.add_attitude(0, down, np.array([np.nan, 1.0, 0.0]), 0.1)
    assert graph.stats.attitude_factors == 0
