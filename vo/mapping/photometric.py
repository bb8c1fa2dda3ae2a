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

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from vo.mapping import kernels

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
    _groups: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)  # pairs, pair index

    @classmethod
    def all_pairs(cls, host_of_point: np.ndarray, active: np.ndarray, slots: int) -> Observations:
        """Each active point in every keyframe of the window but its host, grouped by target,
        then host."""
        points = np.flatnonzero(active)
        p = np.tile(points, slots)
        t = np.repeat(np.arange(slots), len(points))
        keep = host_of_point[p] != t
        p, t = p[keep], t[keep]
        h = host_of_point[p]
        order = np.argsort(t * slots + h, kind="stable")
        return cls(point=p[order], host=h[order], target=t[order])

    def pairs(self) -> list[tuple[int, int, np.ndarray | slice]]:
        """``(host, target, rows)`` of each (host, target) pair (computed once)."""
        if "pairs" not in self._groups:
            slots = int(max(self.host.max(), self.target.max())) + 1 if len(self.point) else 1
            self._groups["pairs"] = [(int(self.host[_first(rows)]), int(self.target[_first(rows)]), rows)
                                     for rows in _group(self.target * slots + self.host)]
        return self._groups["pairs"]

    def pair_index(self) -> np.ndarray:
        """(M,) the position of each observation's pair in :meth:`pairs` (computed once)."""
        if "index" not in self._groups:
            index = np.empty(len(self.point), np.int64)
            for n, (_, _, rows) in enumerate(self.pairs()):
                index[rows] = n
            self._groups["index"] = index
        return self._groups["index"]


def _group(key: np.ndarray) -> list[np.ndarray | slice]:
    """Rows of each value of ``key``, in increasing order of the value: a slice where they are
    contiguous (as :meth:`Observations.all_pairs` makes them), else an index array."""
    if not len(key):
        return []
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    out: list[np.ndarray | slice] = []
    for rows in np.split(order, bounds):
        contiguous = bool(np.all(np.diff(rows) == 1))
        out.append(slice(int(rows[0]), int(rows[-1]) + 1) if contiguous else rows)
    return out


def _first(rows: np.ndarray | slice) -> int:
    return int(rows.start) if isinstance(rows, slice) else int(rows[0])


@dataclass
class Evaluation:
    """Residuals (M, 8) and weights (M, 8) of the observations (0 where not in view); with
    ``jacobians``, also the target block (M, 8, 8), the inverse-depth column (M, 8) and, per
    (host, target) pair of ``pairs``, the (8, 8) map from the target block to the host block
    (:meth:`host_jacobian`)."""

    residual: np.ndarray
    weight: np.ndarray
    in_view: np.ndarray
    cost: float
    pairs: list[tuple[int, int, np.ndarray | slice]] = field(default_factory=list)
    J_target: np.ndarray | None = None
    J_depth: np.ndarray | None = None
    host_maps: np.ndarray | None = None

    def host_jacobian(self) -> np.ndarray:
        """(M, 8, 8) Jacobians of the residuals in the host's pose and affine parameters."""
        assert self.J_target is not None and self.host_maps is not None
        J = np.empty_like(self.J_target)
        for (_, _, rows), A in zip(self.pairs, self.host_maps, strict=True):
            J[rows] = self.J_target[rows] @ A
        return J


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
    images: list[np.ndarray] | np.ndarray,
    K: np.ndarray,
    huber_delta: float,
    *,
    jacobians: bool,
    min_scale: float = 0.0,
) -> Evaluation:
    """Residuals of every observation (module docstring), optionally with Jacobians (the loops
    run compiled: :func:`vo.mapping.kernels.photometric_terms`).

    Args:
        obs: the (point, host, target) triples.
        rays: (P, 8, 3) ``x~`` of each point's pattern pixels in its host (normalised, z = 1).
        inv_depth: (P,) inverse depths in the host.
        host_intensity: (P, 8) host intensities of the pattern.
        gradient_weight: (P, 8) DSO's gradient weights.
        T_world: (S, 4, 4) ``T_world_cam`` of each window slot.
        affine: (S, 2) ``(a, b)`` of each slot.
        images: per slot an (H, W, 3) float32 stack of intensity, gx, gy (a list, or one
            (S, H, W, 3) array); sampled bilinearly, out of view where the 2x2 footprint leaves
            the image.
        K: 3x3 intrinsics.
        huber_delta: Huber threshold (intensity levels).
        jacobians: also compute the Jacobians.
        min_scale: an observation whose pattern appears smaller than this fraction of its size in
            the host (``z_host / z_target``) is left out: the target's image holds less detail
            than the host's pattern there, so the residual is biased (seen looking back along a
            forward drive), not noisy.
    """
    p = obs.point
    M, n_pat = len(p), rays.shape[1]
    pairs = obs.pairs()
    T_inv = np.linalg.inv(T_world)
    gain = np.exp(affine[:, 0][None, :] - affine[:, 0][:, None])  # (host, target): exp(a_t - a_h)
    hosts = np.array([hh for hh, _, _ in pairs], np.int64)
    targets = np.array([tt for _, tt, _ in pairs], np.int64)
    T_th = T_inv[targets] @ T_world[hosts]  # one rigid motion per (host, target) pair
    R_pair, t_pair = np.ascontiguousarray(T_th[:, :3, :3]), np.ascontiguousarray(T_th[:, :3, 3])
    # The host's pose enters as T_t_h exp(delta_h) = exp(Ad(T_t_h) delta_h) T_t_h, against
    # exp(-delta_t) T_t_h for the target's: J_host = -J_target Ad(T_t_h); its (a, b) columns
    # are the target's times -1 and -exp(a_t - a_h).
    t_hat = np.zeros((len(pairs), 3, 3))
    t_hat[:, 0, 1], t_hat[:, 0, 2], t_hat[:, 1, 2] = -t_pair[:, 2], t_pair[:, 1], -t_pair[:, 0]
    t_hat -= np.swapaxes(t_hat, 1, 2)
    host_maps = np.zeros((len(pairs), POSE_AFFINE, POSE_AFFINE))
    host_maps[:, :3, :3] = -R_pair
    host_maps[:, 3:6, :3] = -t_hat @ R_pair
    host_maps[:, 3:6, 3:6] = -R_pair
    host_maps[:, 6, 6] = -1.0
    host_maps[:, 7, 7] = -gain[hosts, targets]
    residual = np.empty((M, n_pat))
    weight = np.empty((M, n_pat))
    in_view = np.empty((M, n_pat), bool)
    J_t = np.empty((M if jacobians else 0, n_pat, POSE_AFFINE))
    J_d = np.empty((M if jacobians else 0, n_pat))
    stack = images if isinstance(images, np.ndarray) else np.stack(images)
    cost = kernels.photometric_terms(
        p, obs.host, obs.target, obs.pair_index(), R_pair, t_pair, np.ascontiguousarray(rays, dtype=np.float64),
        np.ascontiguousarray(inv_depth, dtype=np.float64), np.ascontiguousarray(host_intensity, dtype=np.float64),
        np.ascontiguousarray(gradient_weight, dtype=np.float64), np.ascontiguousarray(affine, dtype=np.float64),
        np.ascontiguousarray(stack, dtype=np.float32), np.asarray(K, dtype=np.float64), float(huber_delta),
        float(min_scale), jacobians, residual, weight, in_view, J_t, J_d)
    ev = Evaluation(residual=residual, weight=weight, in_view=in_view, cost=cost, pairs=pairs)
    if jacobians:
        ev.J_target, ev.J_depth, ev.host_maps = J_t, J_d, host_maps
    return ev
