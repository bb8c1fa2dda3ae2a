"""Photometric residuals of the window's points in the other keyframes, with their Jacobians.

A point ``p`` hosted in keyframe ``h`` at pixel ``(u, v)`` with inverse depth ``d`` is seen in
keyframe ``t`` over DSO's pattern ``q = (u, v) + o`` (:data:`vo.mapping.points.PATTERN`; one
inverse depth for the whole pattern). With ``x~_q = K^-1 (q, 1)`` and ``T_t_h = T_world_t^-1
T_world_h`` (rotation ``R``, translation ``t``)::

    X_q = x~_q / d,    X'_q = R X_q + t,    q' = pi(K X'_q)
    r_q = I_t(q') - b_t - exp(a_t - a_h) (I_h(q) - b_h)

(DSO's residual with an affine brightness transfer ``(a, b)`` per keyframe; exposure times are
unknown, 1). Weights: Huber on ``r_q`` times DSO's gradient weight ``c^2 / (c^2 + |grad I_h(q)|^2)``.

Perturbations: keyframe poses on the right, ``T_world_k <- T_world_k exp(delta_k)``, twist
``delta = (omega, v)``; so ``T_t_h <- exp(-delta_t) T_t_h exp(delta_h)``. With ``g = dr/dX'``
(the target's image gradient through the projection)::

    dr/d omega_t = g x X',      dr/d v_t = -g
    dr/d omega_h = X x (R^T g), dr/d v_h = R^T g
    dr/d d       = -(R^T g) . x~ / d^2
    dr/d a_t = -exp(a_t - a_h)(I_h - b_h),  dr/d a_h = -dr/d a_t,  dr/d b_t = -1,  dr/d b_h = exp(a_t - a_h)
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

#: Columns of a keyframe's block in the Jacobians: pose (omega, v), then a, b.
POSE_AFFINE = 8


@dataclass
class Observations:
    """Every (point, other keyframe) pair of the window.

    Attributes:
        point: (M,) index of the point.
        host: (M,) window slot of its host keyframe.
        target: (M,) window slot of the keyframe it is seen in.
    """

    point: np.ndarray
    host: np.ndarray
    target: np.ndarray

    @classmethod
    def all_pairs(cls, host_of_point: np.ndarray, active: np.ndarray, slots: int) -> Observations:
        """Each active point in every keyframe of the window but its host."""
        points = np.flatnonzero(active)
        targets = np.arange(slots)
        p = np.repeat(points, slots)
        t = np.tile(targets, len(points))
        keep = host_of_point[p] != t
        return cls(point=p[keep], host=host_of_point[p[keep]], target=t[keep])


@dataclass
class Evaluation:
    """Residuals (M, 8) and weights (M, 8) of the observations (0 where not in view); with
    ``jacobians``, also the host and target blocks (M, 8, 8) and the inverse-depth column (M, 8)."""

    residual: np.ndarray
    weight: np.ndarray
    in_view: np.ndarray
    cost: float
    J_host: np.ndarray | None = None
    J_target: np.ndarray | None = None
    J_depth: np.ndarray | None = None


def huber_weight(residual: np.ndarray, delta: float) -> np.ndarray:
    """IRLS weight of the Huber norm: 1 inside ``delta``, ``delta / |r|`` beyond."""
    a = np.abs(residual)
    return np.where(a <= delta, 1.0, delta / np.maximum(a, 1e-12)).astype(np.float32)


def huber_cost(residual: np.ndarray, delta: float) -> np.ndarray:
    """The Huber norm: ``r^2 / 2`` inside ``delta``, ``delta (|r| - delta / 2)`` beyond."""
    a = np.abs(residual)
    return np.where(a <= delta, 0.5 * a * a, delta * (a - 0.5 * delta))


def evaluate(
    obs: Observations,
    rays: np.ndarray,
    inv_depth: np.ndarray,
    host_intensity: np.ndarray,
    gradient_weight: np.ndarray,
    T_world: np.ndarray,
    affine: np.ndarray,
    images: list[np.ndarray],
    K: np.ndarray,
    huber_delta: float,
    *,
    jacobians: bool,
    min_scale: float = 0.0,
) -> Evaluation:
    """Residuals of every observation (module docstring), optionally with Jacobians.

    Args:
        obs: the (point, host, target) triples.
        rays: (P, 8, 3) ``x~`` of each point's pattern pixels in its host (normalised, z = 1).
        inv_depth: (P,) inverse depths in the host.
        host_intensity: (P, 8) host intensities of the pattern.
        gradient_weight: (P, 8) DSO's gradient weights.
        T_world: (S, 4, 4) ``T_world_cam`` of each window slot.
        affine: (S, 2) ``(a, b)`` of each slot.
        images: per slot an (H, W, 3) float32 stack of intensity, gx, gy.
        K: 3x3 intrinsics.
        huber_delta: Huber threshold (intensity levels).
        jacobians: also compute the Jacobians.
        min_scale: an observation whose pattern appears smaller than this fraction of its size in
            the host (``z_host / z_target``) is left out: the target's image holds less detail
            than the host's pattern there, so the residual is biased (seen looking back along a
            forward drive), not noisy.
    """
    p, h, t = obs.point, obs.host, obs.target
    M, n_pat = len(p), rays.shape[1]
    T_inv = np.linalg.inv(T_world)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    x = rays[p]  # (M, 8, 3)
    d = inv_depth[p][:, None, None]
    X = x / d
    Xp = np.empty_like(X)
    R_obs = np.empty((M, 3, 3))
    sampled = np.empty((M, n_pat, 3), np.float32)
    pair = h * len(T_world) + t
    order = np.argsort(pair, kind="stable")
    bounds = np.flatnonzero(np.diff(pair[order])) + 1
    for rows in np.split(order, bounds) if M else []:
        T_th = T_inv[t[rows[0]]] @ T_world[h[rows[0]]]  # one rigid motion per (host, target) pair
        R = T_th[:3, :3]
        Xp[rows] = X[rows] @ R.T + T_th[:3, 3]
        R_obs[rows] = R
        z = Xp[rows, :, 2]
        inv_z = 1.0 / np.where(z > 1e-6, z, 1.0)
        u = (fx * Xp[rows, :, 0] * inv_z + cx).astype(np.float32)
        v = (fy * Xp[rows, :, 1] * inv_z + cy).astype(np.float32)
        sampled[rows] = cv2.remap(images[t[rows[0]]], u, v, cv2.INTER_LINEAR,
                                  borderMode=cv2.BORDER_CONSTANT, borderValue=(np.nan, np.nan, np.nan))
    z = Xp[..., 2]
    front = z > 1e-6
    inv_z = 1.0 / np.where(front, z, 1.0)
    I_t, gx, gy = sampled[..., 0], sampled[..., 1], sampled[..., 2]
    in_view = front & np.isfinite(I_t) & np.isfinite(gx) & np.isfinite(gy)
    if min_scale > 0:
        in_view &= X[..., 2] >= min_scale * z
    a_h, b_h = affine[h, 0][:, None], affine[h, 1][:, None]
    a_t, b_t = affine[t, 0][:, None], affine[t, 1][:, None]
    gain = np.exp(a_t - a_h)
    I_h = host_intensity[p]
    residual = np.where(in_view, I_t - b_t - gain * (I_h - b_h), 0.0)
    weight = huber_weight(residual, huber_delta) * gradient_weight[p] * in_view
    cost = float(np.sum(gradient_weight[p] * huber_cost(residual, huber_delta) * in_view))
    ev = Evaluation(residual=residual, weight=weight, in_view=in_view, cost=cost)
    if not jacobians:
        return ev
    gx = np.where(in_view, gx, 0.0)
    gy = np.where(in_view, gy, 0.0)
    g = np.empty(X.shape)  # dr/dX', (M, 8, 3)
    g[..., 0] = gx * fx * inv_z
    g[..., 1] = gy * fy * inv_z
    g[..., 2] = -(g[..., 0] * Xp[..., 0] + g[..., 1] * Xp[..., 1]) * inv_z
    # R^T g as rows: g_i R_ij summed over i
    gR = g[..., 0:1] * R_obs[:, None, 0, :] + g[..., 1:2] * R_obs[:, None, 1, :] + g[..., 2:3] * R_obs[:, None, 2, :]
    J_t = np.empty(g.shape[:2] + (POSE_AFFINE,))
    J_t[..., :3] = np.cross(g, Xp)
    J_t[..., 3:6] = -g
    J_h = np.empty_like(J_t)
    J_h[..., :3] = np.cross(X, gR)
    J_h[..., 3:6] = gR
    da = gain * (I_h - b_h)
    J_t[..., 6] = -da
    J_t[..., 7] = -1.0
    J_h[..., 6] = da
    J_h[..., 7] = gain
    J_t[~in_view] = 0.0
    J_h[~in_view] = 0.0
    ev.J_host, ev.J_target = J_h, J_t
    ev.J_depth = np.where(in_view, -(gR * x).sum(axis=-1) / d[..., 0] ** 2, 0.0)
    return ev
