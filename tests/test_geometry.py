"""Geometry invariants: exp/log, inverse, project/unproject, intrinsics scaling."""

from __future__ import annotations

import numpy as np
import pytest

from vo import geometry as g


def test_se3_exp_log_round_trip(rng: np.random.Generator) -> None:
    for _ in range(50):
        xi = np.concatenate([rng.normal(scale=0.8, size=3), rng.normal(scale=5.0, size=3)])
        T = g.se3_exp(xi)
        np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
        np.testing.assert_allclose(g.se3_log(T), xi, atol=1e-9)


def test_so3_log_near_pi() -> None:
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    for theta in (np.pi - 1e-7, np.pi - 1e-3, 3.0):
        w = g.so3_log(g.so3_exp(theta * axis))
        np.testing.assert_allclose(g.so3_exp(w), g.so3_exp(theta * axis), atol=1e-9)


def test_small_angle_is_first_order() -> None:
    xi = np.array([1e-9, -2e-9, 3e-9, 0.1, 0.2, 0.3])
    np.testing.assert_allclose(g.se3_exp(xi)[:3, 3], xi[3:], atol=1e-12)


def test_inverse_and_relative(rng: np.random.Generator) -> None:
    A = g.se3_exp(rng.normal(size=6))
    B = g.se3_exp(rng.normal(size=6))
    np.testing.assert_allclose(g.se3_inverse(A) @ A, np.eye(4), atol=1e-12)
    np.testing.assert_allclose(A @ g.relative_pose(A, B), B, atol=1e-12)


def test_project_unproject_round_trip(rng: np.random.Generator) -> None:
    K = g.intrinsics_matrix(240.0, 245.0, 207.5, 63.5)
    depth = rng.uniform(1.0, 80.0, size=(128, 416)).astype(np.float32)
    uv, z = g.project(g.unproject(depth, K), K)
    u, v = g.pixel_grid(128, 416)
    np.testing.assert_allclose(uv[..., 0], u, atol=1e-6)
    np.testing.assert_allclose(uv[..., 1], v, atol=1e-6)
    np.testing.assert_allclose(z, depth, rtol=1e-6)


def test_points_behind_camera_are_nan() -> None:
    uv, _ = g.project(np.array([[0.0, 0.0, -1.0]]), np.eye(3))
    assert np.isnan(uv).all()


def test_scale_intrinsics_maps_pixel_edges() -> None:
    K = g.intrinsics_matrix(100.0, 100.0, 49.5, 24.5)  # exact centre of a 100x50 image
    K2 = g.resize_intrinsics(K, (100, 50), (50, 25))
    assert K2[0, 2] == pytest.approx(24.5) and K2[1, 2] == pytest.approx(12.0)
    assert K2[0, 0] == pytest.approx(50.0)


def test_flip_intrinsics() -> None:
    K = g.intrinsics_matrix(100.0, 100.0, 30.0, 20.0)
    assert g.flip_intrinsics_horizontal(K, 101)[0, 2] == pytest.approx(70.0)


def test_orthonormalize() -> None:
    R = g.so3_exp([0.3, -0.2, 0.1]) + 1e-4
    Q = g.orthonormalize(R)
    assert g.orthonormality_error(Q) < 1e-12 and np.linalg.det(Q) == pytest.approx(1.0)
    assert np.abs(Q - R).max() < 1e-3
