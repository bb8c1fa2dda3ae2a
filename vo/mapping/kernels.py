"""Compiled inner loops of the bundle adjustment (numba): one pass over every pattern pixel of
every observation, instead of some forty numpy temporaries of that size per evaluation.

The formulas are those of :mod:`vo.mapping.photometric` (residual, weights, Jacobians) and
:mod:`vo.mapping.solver` (their normal equations); the callers there own the conventions and the
documentation, these functions only run them. Serial loops: every sum is taken in the same order
on every run, so results are deterministic. Compiled on first use and cached next to this file
(or in ``NUMBA_CACHE_DIR``).
"""

from __future__ import annotations

import numba
import numpy as np

_BLOCK = 9  # a keyframe's block in the normal equations (vo.mapping.solver.BLOCK)
_PA = 8  # pose and affine columns of a block (vo.mapping.photometric.POSE_AFFINE)


@numba.njit(cache=True, nogil=True)
def photometric_terms(point: np.ndarray, host: np.ndarray, target: np.ndarray, pair: np.ndarray,
                      R_pair: np.ndarray, t_pair: np.ndarray, rays: np.ndarray, inv_depth: np.ndarray,
                      host_intensity: np.ndarray, gradient_weight: np.ndarray, affine: np.ndarray,
                      images: np.ndarray, K: np.ndarray, huber_delta: float, min_scale: float, jacobians: bool,
                      residual: np.ndarray, weight: np.ndarray, in_view: np.ndarray, J_t: np.ndarray,
                      J_d: np.ndarray) -> float:
    """Fill residual, weight, in_view (M, 8) and, with ``jacobians``, the target block J_t
    (M, 8, 8) and the inverse-depth column J_d (M, 8) of every observation; returns the robust
    cost. Out of view everything is 0."""
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    H, W = images.shape[1], images.shape[2]
    cost = 0.0
    for m in range(point.shape[0]):
        p, h, t, n = point[m], host[m], target[m], pair[m]
        d = inv_depth[p]
        gain = np.exp(affine[t, 0] - affine[h, 0])
        b_h, b_t = affine[h, 1], affine[t, 1]
        R00, R01, R02 = R_pair[n, 0, 0], R_pair[n, 0, 1], R_pair[n, 0, 2]
        R10, R11, R12 = R_pair[n, 1, 0], R_pair[n, 1, 1], R_pair[n, 1, 2]
        R20, R21, R22 = R_pair[n, 2, 0], R_pair[n, 2, 1], R_pair[n, 2, 2]
        t0, t1, t2 = t_pair[n, 0], t_pair[n, 1], t_pair[n, 2]
        for k in range(rays.shape[1]):
            residual[m, k] = 0.0
            weight[m, k] = 0.0
            in_view[m, k] = False
            if jacobians:
                J_d[m, k] = 0.0
                for j in range(_PA):
                    J_t[m, k, j] = 0.0
            x0, x1, x2 = rays[p, k, 0], rays[p, k, 1], rays[p, k, 2]
            r0 = R00 * x0 + R01 * x1 + R02 * x2  # R x~
            r1 = R10 * x0 + R11 * x1 + R12 * x2
            r2 = R20 * x0 + R21 * x1 + R22 * x2
            X = r0 / d + t0
            Y = r1 / d + t1
            Z = r2 / d + t2
            if Z <= 1e-6 or (min_scale > 0 and x2 / d < min_scale * Z):
                continue
            inv_z = 1.0 / Z
            u = fx * X * inv_z + cx
            v = fy * Y * inv_z + cy
            # bilinear sample of (intensity, gx, gy); out of view where the 2x2 footprint leaves the image
            fu0, fv0 = np.floor(u), np.floor(v)
            if not (0.0 <= fu0 <= W - 2 and 0.0 <= fv0 <= H - 2):
                continue
            i, j = int(fv0), int(fu0)
            fu, fv = u - fu0, v - fv0
            w00, w01, w10, w11 = (1 - fu) * (1 - fv), fu * (1 - fv), (1 - fu) * fv, fu * fv
            I_t = (w00 * images[t, i, j, 0] + w01 * images[t, i, j + 1, 0]
                   + w10 * images[t, i + 1, j, 0] + w11 * images[t, i + 1, j + 1, 0])
            gx = (w00 * images[t, i, j, 1] + w01 * images[t, i, j + 1, 1]
                  + w10 * images[t, i + 1, j, 1] + w11 * images[t, i + 1, j + 1, 1])
            gy = (w00 * images[t, i, j, 2] + w01 * images[t, i, j + 1, 2]
                  + w10 * images[t, i + 1, j, 2] + w11 * images[t, i + 1, j + 1, 2])
            centred = host_intensity[p, k] - b_h
            r = I_t - b_t - gain * centred
            a = abs(r)
            gw = gradient_weight[p, k]
            in_view[m, k] = True
            residual[m, k] = r
            if a <= huber_delta:
                weight[m, k] = gw
                cost += gw * 0.5 * a * a
            else:
                weight[m, k] = gw * huber_delta / a
                cost += gw * huber_delta * (a - 0.5 * huber_delta)
            if not jacobians:
                continue
            g0 = gx * fx * inv_z  # dr/dX'
            g1 = gy * fy * inv_z
            g2 = -(g0 * X + g1 * Y) * inv_z
            J_t[m, k, 0] = g1 * Z - g2 * Y  # g x X'
            J_t[m, k, 1] = g2 * X - g0 * Z
            J_t[m, k, 2] = g0 * Y - g1 * X
            J_t[m, k, 3] = -g0
            J_t[m, k, 4] = -g1
            J_t[m, k, 5] = -g2
            J_t[m, k, 6] = -gain * centred
            J_t[m, k, 7] = -1.0
            J_d[m, k] = -(g0 * r0 + g1 * r1 + g2 * r2) / (d * d)
    return cost


@numba.njit(cache=True, nogil=True)
def photometric_sums(point: np.ndarray, host: np.ndarray, target: np.ndarray, pair: np.ndarray,
                     host_maps: np.ndarray, weight: np.ndarray, residual: np.ndarray, J_t: np.ndarray,
                     J_d: np.ndarray, H_tt: np.ndarray, b_t: np.ndarray, Hcp: np.ndarray, Hpp: np.ndarray,
                     bp: np.ndarray) -> None:
    """Add to the per-pair target blocks ``H_tt`` (n, 8, 8) and ``b_t`` (n, 8), the coupling
    ``Hcp`` (C, P; the host's columns through the pair's host map) and the point terms ``Hpp``,
    ``bp`` (P,)."""
    c = np.empty(_PA)
    for m in range(point.shape[0]):
        p, n = point[m], pair[m]
        for j in range(_PA):
            c[j] = 0.0
        for k in range(J_t.shape[1]):
            w = weight[m, k]
            if w == 0.0:
                continue
            r, jd = residual[m, k], J_d[m, k]
            for i in range(_PA):
                wi = w * J_t[m, k, i]
                b_t[n, i] += wi * r
                c[i] += wi * jd
                for j in range(i, _PA):
                    H_tt[n, i, j] += wi * J_t[m, k, j]
            Hpp[p] += w * jd * jd
            bp[p] += w * jd * r
        rt, rh = _BLOCK * target[m], _BLOCK * host[m]
        for j in range(_PA):
            Hcp[rt + j, p] += c[j]
            s = 0.0
            for i in range(_PA):
                s += c[i] * host_maps[n, i, j]
            Hcp[rh + j, p] += s
    for n in range(H_tt.shape[0]):
        for i in range(_PA):
            for j in range(i):
                H_tt[n, i, j] = H_tt[n, j, i]
