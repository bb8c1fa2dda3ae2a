"""Pose graph (vo/graph.py): smoothing helps on a rendered sequence, robust kernel, API."""

from __future__ import annotations

import numpy as np
import pytest
from dvo_scene import K_416, PlaneWorld, ate_rmse, forward_trajectory

from vo.geometry import se3_exp, se3_inverse
from vo.graph import GraphConfig, PoseGraph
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
    with pytest.raises(ValueError, match="positive definite"):
        graph.add_between(0, 1, np.eye(4), np.zeros((6, 6)))
    with pytest.raises(ValueError, match="already"):
        graph.add_pose(1, np.eye(4))
    with pytest.raises(ValueError, match="robust_kernel"):
        GraphConfig(robust_kernel="tukey")
