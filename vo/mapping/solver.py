"""Normal equations of the window and their solution by the Schur complement.

Variables: per window slot a camera block of 9 (pose twist ``(omega, v)``, affine ``a``, ``b``,
and the scale ``s`` of its depth prior), and one inverse depth per point. Gauss-Newton on
``sum w r^2`` gives ``H dx = -b`` with the arrow-shaped

    H = [[H_cc, H_cp], [H_pc, H_pp]],   H_pp diagonal,

because a point's inverse depth meets only its own residuals. Eliminating the points,

    (H_cc - H_cp H_pp^-1 H_pc) dx_c = -b_c + H_cp H_pp^-1 b_p,   dx_p = H_pp^-1 (-b_p - H_pc dx_c),

leaves a dense system of ``9 x slots`` (63 for 7 keyframes) whatever the number of points.
Levenberg-Marquardt damping scales the diagonal: ``H + lambda diag(H)``. Variables held fixed (the
gauge) are dropped from the system.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vo.mapping import kernels
from vo.mapping.photometric import POSE_AFFINE, Evaluation, Observations

#: Size of a keyframe's block: pose 6, affine 2, prior scale 1.
BLOCK = 9
SCALE = 8  # index of the prior scale inside a block
_AFFINE_A_UNIT = 255.0  # a gain of exp(a) changes a mid-grey pixel by about 255 a / 2 levels


@dataclass
class NormalEquations:
    """``H`` and ``b`` of the window, points not yet eliminated.

    Attributes:
        Hcc: (C, C) camera block, C = 9 x slots.  bc: (C,).
        Hcp: (C, P) camera-point coupling.  Hpp: (P,) diagonal point block.  bp: (P,).
    """

    Hcc: np.ndarray
    bc: np.ndarray
    Hcp: np.ndarray
    Hpp: np.ndarray
    bp: np.ndarray


def photometric_equations(ev: Evaluation, obs: Observations, slots: int, num_points: int) -> NormalEquations:
    """``J^T W J`` and ``J^T W r`` of the photometric residuals (Jacobians from ``ev``).

    Per (host, target) pair only the 8x8 block ``H_tt = J_t^T W J_t`` of the target's parameters
    is summed; the host's blocks follow from the pair's host map ``M`` (``J_h = J_t M``, see
    :class:`vo.mapping.photometric.Evaluation`): ``H_ht = M^T H_tt``, ``H_hh = M^T H_tt M``, so the
    host's Jacobians are never formed (the sums over residuals run compiled:
    :func:`vo.mapping.kernels.photometric_sums`)."""
    C = BLOCK * slots
    ne = NormalEquations(np.zeros((C, C)), np.zeros(C), np.zeros((C, num_points)), np.zeros(num_points),
                         np.zeros(num_points))
    if ev.J_target is None or not len(obs.point):
        return ne
    n = len(ev.pairs)
    hosts = np.array([h for h, _, _ in ev.pairs])
    targets = np.array([t for _, t, _ in ev.pairs])
    H_tt = np.zeros((n, POSE_AFFINE, POSE_AFFINE))
    b_t = np.zeros((n, POSE_AFFINE))
    kernels.photometric_sums(obs.point, obs.host, obs.target, obs.pair_index(), ev.host_maps, ev.weight, ev.residual,
                             ev.J_target, ev.J_depth, H_tt, b_t, ne.Hcp, ne.Hpp, ne.bp)
    M_ = ev.host_maps
    H_ht = np.einsum("nji,njk->nik", M_, H_tt)  # M^T H_tt
    H_hh = H_ht @ M_
    blocks = ne.Hcc.reshape(slots, BLOCK, slots, BLOCK)
    pa = slice(0, POSE_AFFINE)
    np.add.at(blocks, (hosts, pa, hosts, pa), H_hh)
    np.add.at(blocks, (hosts, pa, targets, pa), H_ht)
    np.add.at(blocks, (targets, pa, hosts, pa), np.swapaxes(H_ht, 1, 2))
    np.add.at(blocks, (targets, pa, targets, pa), H_tt)
    rhs = ne.bc.reshape(slots, BLOCK)
    np.add.at(rhs, (hosts, pa), np.einsum("nji,nj->ni", M_, b_t))
    np.add.at(rhs, (targets, pa), b_t)
    return ne


def add_depth_prior(ne: NormalEquations, host: np.ndarray, inv_depth: np.ndarray, prior: np.ndarray,
                    scale: np.ndarray, weight: float | np.ndarray, active: np.ndarray) -> float:
    """Add each active point's prior ``sqrt(w) (d / d_prior - s_host)`` (unit-free: a relative
    inverse-depth error against the depth source, whose unit in the host is ``s_host``; ``w``
    one weight or one per point); returns its cost ``sum r^2 / 2``."""
    sw = np.sqrt(weight)
    r = np.where(active, sw * (inv_depth / prior - scale[host]), 0.0)
    jd = np.where(active, sw / prior, 0.0)
    ne.Hpp += jd * jd
    ne.bp += jd * r
    rows = BLOCK * host + SCALE
    P = len(host)
    ne.Hcp[rows, np.arange(P)] += -sw * jd
    C = ne.Hcc.shape[0]
    ne.Hcc[np.arange(SCALE, C, BLOCK), np.arange(SCALE, C, BLOCK)] += np.bincount(
        host, weights=active * weight, minlength=C // BLOCK)
    ne.bc[SCALE::BLOCK] += np.bincount(host, weights=-sw * r, minlength=C // BLOCK)
    return 0.5 * float(np.dot(r, r))


def add_scale_chain(ne: NormalEquations, scale: np.ndarray, weight: float, unit_weight: float = 0.0) -> float:
    """``sqrt(w) (s_k - s_k-1)`` between consecutive keyframes' prior scales: a new keyframe's
    points are seen in no other keyframe yet, so without it its scale and its points' depths
    could move together at no cost; the images take over as later keyframes see them. With
    ``unit_weight`` also ``sqrt(w_u) (s_k - 1)`` on every keyframe but the first (the anchor): the
    depth source's own unit, so that the window's scale cannot wander off it as keyframes
    leave."""
    sw = np.sqrt(weight)
    cost = 0.0
    if unit_weight > 0:
        rows = BLOCK * np.arange(1, len(scale)) + SCALE
        ne.Hcc[rows, rows] += unit_weight
        ne.bc[rows] += unit_weight * (scale[1:] - 1.0)
        cost += 0.5 * unit_weight * float(np.sum((scale[1:] - 1.0) ** 2))
    for k in range(1, len(scale)):
        i, j = BLOCK * k + SCALE, BLOCK * (k - 1) + SCALE
        r = sw * (scale[k] - scale[k - 1])
        ne.Hcc[i, i] += weight
        ne.Hcc[j, j] += weight
        ne.Hcc[i, j] -= weight
        ne.Hcc[j, i] -= weight
        ne.bc[i] += sw * r
        ne.bc[j] -= sw * r
        cost += 0.5 * r * r
    return cost


def add_affine_prior(ne: NormalEquations, affine: np.ndarray, weight: float) -> float:
    """A weak pull of every ``(a, b)`` towards 0 (in intensity levels: ``255 a`` and ``b``), so that
    a keyframe with little texture cannot drift in brightness; returns its cost."""
    scale = np.array([_AFFINE_A_UNIT**2, 1.0]) * weight
    for slot, (a, b) in enumerate(affine):
        i = BLOCK * slot + 6
        ne.Hcc[i, i] += scale[0]
        ne.Hcc[i + 1, i + 1] += scale[1]
        ne.bc[i] += scale[0] * a
        ne.bc[i + 1] += scale[1] * b
    return 0.5 * float(np.sum(scale * affine**2))


def _damped(ne: NormalEquations, free: np.ndarray, lam: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    Hcc = ne.Hcc[np.ix_(free, free)]
    Hcc = Hcc + np.diag(lam * np.diag(Hcc) + 1e-9 * (1.0 + np.abs(np.diag(Hcc))))
    Hpp = ne.Hpp * (1.0 + lam)
    Hpp = np.where(Hpp > 0, Hpp, 1.0)  # a point without residuals does not move
    return Hcc, ne.Hcp[free], Hpp


def solve_schur(ne: NormalEquations, free: np.ndarray, lam: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The (damped) Gauss-Newton step ``(dx_c, dx_p)`` by eliminating the points (module
    docstring); ``dx_c`` has zeros at the fixed variables. Points without residuals or prior
    (dropped ones) have zero rows and do not move; they are left out of the products."""
    Hcc = ne.Hcc[np.ix_(free, free)]
    Hcc = Hcc + np.diag(lam * np.diag(Hcc) + 1e-9 * (1.0 + np.abs(np.diag(Hcc))))
    live = np.flatnonzero(ne.Hpp > 0)
    Hcp = ne.Hcp[np.ix_(free, live)]
    inv = 1.0 / (ne.Hpp[live] * (1.0 + lam))
    S = Hcc - (Hcp * inv) @ Hcp.T
    bp = ne.bp[live]
    rhs = -ne.bc[free] + Hcp @ (inv * bp)
    dc_free = np.linalg.solve(S, rhs)
    dp = np.zeros(len(ne.Hpp))
    dp[live] = inv * (-bp - Hcp.T @ dc_free)
    dc = np.zeros(len(free))
    dc[free] = dc_free
    return dc, dp


def solve_dense(ne: NormalEquations, free: np.ndarray, lam: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The same step from the full normal equations (for tests and small problems)."""
    Hcc, Hcp, Hpp = _damped(ne, free, lam)
    n = Hcc.shape[0]
    H = np.block([[Hcc, Hcp], [Hcp.T, np.diag(Hpp)]])
    step = np.linalg.solve(H, -np.concatenate([ne.bc[free], ne.bp]))
    dc = np.zeros(len(free))
    dc[free] = step[:n]
    return dc, step[n:]


def reduced_camera_system(ne: NormalEquations, free: np.ndarray) -> np.ndarray:
    """The Schur complement ``H_cc - H_cp H_pp^-1 H_pc`` over the free camera variables: the
    information of the keyframes once the points are marginalised."""
    Hcc, Hcp, Hpp = _damped(ne, free, 0.0)
    return Hcc - (Hcp / Hpp) @ Hcp.T
