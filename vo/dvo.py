"""Direct visual odometry: inverse-compositional Gauss-Newton on SE(3) (paper section 3.1).

Given a reference image ``I`` with its depth and a current image ``I'``, find ``T_cur_ref`` (maps
points of the reference camera into the current camera) minimising the photometric error of
paper eq. 11, ``sum_i rho(I'(W(x_i; T)) - I(x_i))``, over a coarse-to-fine image pyramid.

Warp (paper eq. 9): a reference pixel with normalised coordinates ``x~ = (x, y, 1)`` and inverse
depth ``d`` maps to ``<R x~ + d t>`` in the current image, ``(R, t)`` the parts of ``T_cur_ref``.

Inverse compositional step (paper eqs. 12-14). The Jacobian is taken on the reference image at
the identity, for a perturbation ``Delta = exp(xi)`` of the *reference* points:
``I'(W(x; T)) ~ I(W(x; Delta)) ~ I(x) + J_x xi``, ``J_x = grad I(x) . dW/dxi|_0`` (paper eq. 12),
so ``xi = (J^T W J)^-1 J^T W r`` with ``r = I'(W(x; T)) - I(x)``. Writing ``y = W(x; Delta)``,
``I'(T X_x) = I(Delta X_x)`` means ``I'(T Delta^-1 X_y) = I(y)``: the update is

    T_cur_ref <- T_cur_ref . exp(xi)^-1 = T_cur_ref . exp(Delta_p),   Delta_p = -xi,

with ``Delta_p = J^+ W (I - I'_p)`` exactly paper eq. 13. Paper eq. 14 calls this a left
multiplicative update: it is left-multiplicative on ``T_ref_cur`` (``T_ref_cur <- exp(xi) T_ref_cur``)
and right-multiplicative on ``T_cur_ref``. (The official code applies ``exp(-xi)`` on the left of
``T_cur_ref`` instead, which agrees only to first order near the identity.)

Robust weights and the Hessian: with Huber weights and the in-view mask the weighted Hessian
``J^T W J`` changes every iteration, so a fixed pseudo-inverse (paper eq. 12) would give a biased,
too short step whenever pixels leave the view or are down-weighted. We therefore keep the per-pixel
Jacobian ``J`` fixed (the inverse-compositional saving: no image gradients, no warp Jacobians per
iteration) and rebuild the 6x6 ``J^T W J`` each iteration (iteratively re-weighted least squares);
that is one (6, N) x (N, 6) product, cheap next to the warp.

Depth that is not exact (``DvoConfig.depth_relative_error``): the least squares above take the
reference depth as known. A pixel's inverse depth off by a fraction ``e`` moves its warp by ``e``
times the translation part of its flow, which adds ``e |J_t . t|`` of intensity error to its
residual (``J_t`` the translation rows of ``J``, linear in inverse depth). Weighing that against
the photometric noise gives each pixel a fixed factor on its weight for the solve, taken at the
initial guess; near pixels with gradients along their epipolar lines, whose warp the depth
decides, count less. This is the per-pixel variance of D3VO's uncertainty-weighted residuals
with a constant relative error in place of a predicted one (our network predicts none).

Units: images in intensity units 0..255 (uint8 or float), depth in metres or any relative unit
(translation then comes out in that unit), ``K`` in pixels at the image size.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from vo.errors import ConfigError
from vo.geometry import (
    depth_pyramid,
    image_pyramid,
    orthonormalize,
    pyramid_intrinsics,
    se3_exp,
    se3_inverse,
    se3_log,
)

logger = logging.getLogger(__name__)

# Maps passed to cv2.remap must be smaller than 32767 in each dimension: sampled pixel lists are
# laid out as (rows, _REMAP_COLUMNS).
_REMAP_COLUMNS = 512


@dataclass(frozen=True)
class DvoConfig:
    """Settings of :class:`DvoReference` / :func:`estimate_relative_pose`.

    Attributes:
        levels: pyramid levels (5 at 416x128 goes down to 26x8); fewer are used if the image is
            too small for them (a level needs at least ``min_level_size`` pixels per side).
        max_iterations: Gauss-Newton iterations per level (at most).
        convergence: the finest level stops when the update is below this, measured as
            ``max(|omega|, |v| * mean inverse depth)`` (radians; ``|v| / depth`` is the parallax
            angle the translation step causes, so the test is independent of the depth unit).
            Level ``l`` uses ``convergence * 2^l``: the same fraction of its (2^l times wider)
            pixel, since the finer levels refine what it leaves.
        huber_delta: Huber threshold on the residual in intensity units (0..255); <= 0 means plain
            least squares.
        min_in_view: the fraction of the used reference pixels that must land inside the current
            image (at the finest level) for a successful result; coarser levels below it are
            skipped.
        pixel_fraction: fraction of the valid reference pixels used per level, those with the
            largest gradient magnitude (1.0 = every valid pixel with a non-zero gradient).
        min_pixels: a level with fewer usable pixels is skipped; if the finest level has fewer,
            the result is a failure.
        min_level_size: smallest image side (pixels) of a pyramid level.
        max_condition: a weighted Hessian with a larger condition number is treated as singular.
        max_photometric_error: a final mean absolute residual above this (intensity units) is a
            failure: aligned natural images stay well below it, misaligned ones reach 40-60.
        max_depth_gradient: reference pixels where the log depth changes by more than this per
            pixel (central differences; ``max_depth_gradient * 2^l`` at level ``l``, whose pixels
            are 2^l times wider) are not used; 0 uses them all. Depth edges are where the image
            gradient, and so the pixel selection, is largest, and where a depth map is least
            reliable: a predicted or resized one blends the two sides, so the warp of those
            pixels is wrong on one side. In log depth the test is unit-free (relative depth works).
            A plane stays in: the road's log depth changes by ``1 / (v - cy)`` per row.
        depth_relative_error: how far off the reference depth may be, as a relative error of
            inverse depth (one standard deviation); 0 takes it as exact (the paper's DVO). A
            pixel whose inverse depth is off by that fraction lands elsewhere by an amount that
            grows with the translation: its intensity changes by about
            ``depth_relative_error * |J_t . t|`` (``J_t`` the translation rows of the pixel's warp
            Jacobian, linear in inverse depth; ``t`` the initial guess's translation, so the
            weights stay fixed through a solve and its cost is one function). Added in quadrature
            to ``depth_noise_scale``, this divides the pixel's weight by
            ``1 + (depth_relative_error * |J_t . t| / depth_noise_scale)^2``: the pixels whose warp
            depends most on their depth (near, an image gradient along the epipolar line) count
            less, those the pose alone decides (far, a gradient across it) keep their weight, so a
            depth that is wrong in a structured way (a network's) bends the pose less. From the
            identity (no translation) nothing changes.
        depth_noise_scale: the photometric noise, in intensity units, that the depth's intensity
            error is weighed against (only the ratio ``depth_relative_error /
            depth_noise_scale`` matters).
        recheck_guess: a level after the first one solved starts from whichever of the coarser
            levels' pose and the initial guess its cost prefers, when the coarser levels moved
            the guess by more than one pixel of the coarsest level solved (16 pixels at full size
            with 5 levels). The coarsest levels (26x8 and 52x16 pixels at 416x128) widen the
            basin, but with so few pixels they can prefer a wrong minimum, a sideways slide for a
            forward motion in a sharp turn, most of all when a moving object fills much of them;
            the finer levels then start in its basin and stay there, though a good guess (the
            motion model's) was at hand. Smaller moves are refinements inside one basin and are
            kept: without the gate, going back to the guess on every small disagreement made
            30 %-noisy depth track worse (tuning worlds 10-12, front end: ATE x1.1-1.9). Costs
            one cost evaluation more at a level where it compares (the chosen start's evaluation
            is the level's first); nothing measurable in the frame rate.
    """

    levels: int = 5
    max_iterations: int = 30
    convergence: float = 1e-5
    huber_delta: float = 10.0
    min_in_view: float = 0.3
    pixel_fraction: float = 0.5
    min_pixels: int = 50
    min_level_size: int = 8
    max_condition: float = 1e10
    max_photometric_error: float = 35.0
    max_extrapolation: float = 3.0
    max_depth_gradient: float = 0.05
    depth_relative_error: float = 0.3
    depth_noise_scale: float = 10.0
    recheck_guess: bool = True

    def __post_init__(self) -> None:
        if not self.depth_relative_error >= 0:
            raise ConfigError(f"tracking.dvo.depth_relative_error must be 0 or more, got {self.depth_relative_error}")
        if not self.depth_noise_scale > 0:
            raise ConfigError(f"tracking.dvo.depth_noise_scale must be positive (intensity units), got "
                              f"{self.depth_noise_scale}")


@dataclass(frozen=True)
class DvoResult:
    """Outcome of one DVO solve.

    Attributes:
        T_cur_ref: 4x4 float64, maps points of the reference camera into the current camera. On
            failure it is the initial pose (identity without one). Always finite.
        information: 6x6 inverse covariance of the tangent ``delta = (omega, v)`` in the convention
            ``T_true = T_cur_ref . exp(delta)`` (gtsam Pose3 local coordinates, so it suits a
            ``BetweenFactorPose3(cur, ref, T_cur_ref)`` noise model directly). It is
            ``J^T W J / sigma^2`` at the finest level, ``sigma`` the weighted residual RMS;
            zeros on failure. Pixels are treated as independent, so it is over-confident in
            absolute terms but consistent across measurements.
        in_view_fraction: fraction of the used finest-level reference pixels that land in view.
        photometric_error: mean absolute residual (intensity units) of the in-view pixels at the
            finest level, at the returned pose (``inf`` when nothing was in view).
        success: True when the finest level converged to a finite pose with enough pixels in
            view and a well-conditioned Hessian.
        iterations: Gauss-Newton steps taken, all levels together.
    """

    T_cur_ref: np.ndarray
    information: np.ndarray
    in_view_fraction: float
    photometric_error: float
    success: bool
    iterations: int


@dataclass
class _Level:
    """Per-level precomputation on the reference (pixel lists padded to ``_REMAP_COLUMNS``).

    Padding pixels have ``points = 0`` (so they project behind the camera and are never in view),
    zero inverse depth and zero Jacobian.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    count: int  # real (unpadded) pixels
    points: np.ndarray = field(repr=False)  # (3, Np) float32 normalised (x, y, 1), 0 for padding
    inv_depth: np.ndarray = field(repr=False)  # (Np,) float32, 0 for padding
    intensity: np.ndarray = field(repr=False)  # (Np,) float32 reference intensity
    jacobian_t: np.ndarray = field(repr=False)  # (6, Np) float32 d r / d xi, rows (omega, v)
    mean_inv_depth: float
    # (Np,) hypot(source's relative depth error, depth_relative_error) / depth_noise_scale, where the
    # source gave an error map; 0 for padding
    depth_error_scale: np.ndarray | None = field(default=None, repr=False)


@dataclass
class _Evaluation:
    residual: np.ndarray  # (Np,) float32, 0 where not valid
    weights: np.ndarray  # (Np,) float32 robust weight x validity
    valid: int
    cost: float  # mean robust cost over valid pixels
    normal: tuple[np.ndarray, np.ndarray] | None = None  # (J^T W J, J^T W r), once computed


def _as_gray(image: np.ndarray, name: str) -> np.ndarray:
    arr = np.asarray(image)
    if arr.ndim != 2:
        raise ValueError(f"{name} must be a (H, W) greyscale image, got shape {arr.shape}")
    out = arr.astype(np.float32, copy=False)
    if not np.all(np.isfinite(out)):
        out = np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)
    return out


def _usable_levels(shape: tuple[int, int], config: DvoConfig) -> int:
    levels = 1
    h, w = shape
    while levels < config.levels and min(h, w) // 2 >= config.min_level_size:
        h, w = h // 2, w // 2
        levels += 1
    return levels


def depth_edges(depth: np.ndarray, threshold: float) -> np.ndarray:
    """Interior mask (H-2, W-2): |central-difference gradient of log depth| above ``threshold``,
    or a neighbour without depth."""
    valid = depth > 0
    log_d = np.log(np.where(valid, depth, 1.0), dtype=np.float32)
    gx = 0.5 * (log_d[1:-1, 2:] - log_d[1:-1, :-2])
    gy = 0.5 * (log_d[2:, 1:-1] - log_d[:-2, 1:-1])
    neighbours = valid[1:-1, 2:] & valid[1:-1, :-2] & valid[2:, 1:-1] & valid[:-2, 1:-1]
    return ~neighbours | (np.hypot(gx, gy) > threshold)


def _build_level(gray: np.ndarray, depth: np.ndarray, K: np.ndarray, config: DvoConfig, level: int = 0,
                 depth_error: np.ndarray | None = None) -> _Level:
    H, W = gray.shape
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    # Central differences [-1/2, 0, 1/2], as in the official DDVO, on the interior only (the
    # 1-pixel border is unused).
    gx = 0.5 * (gray[1:-1, 2:] - gray[1:-1, :-2])
    gy = 0.5 * (gray[2:, 1:-1] - gray[:-2, 1:-1])
    mag = np.abs(gx) + np.abs(gy)
    usable = (depth[1:-1, 1:-1] > 0) & (mag > 0)
    if config.max_depth_gradient > 0:
        usable &= ~depth_edges(depth, config.max_depth_gradient * 2**level)
    idx = np.flatnonzero(usable)
    keep = int(np.ceil(config.pixel_fraction * idx.size))
    if 0 < keep < idx.size and keep >= config.min_pixels:
        part = np.argpartition(-mag.ravel()[idx], keep - 1)[:keep]
        idx = np.sort(idx[part])
    n = idx.size
    n_pad = max(_REMAP_COLUMNS, -(-n // _REMAP_COLUMNS) * _REMAP_COLUMNS)
    v_in, u_in = np.divmod(idx, W - 2)
    full = (v_in + 1) * W + (u_in + 1)  # index into the full image
    points = np.zeros((3, n_pad), np.float32)
    x, y = points[0, :n], points[1, :n]
    x[:] = (u_in + 1 - cx) / fx
    y[:] = (v_in + 1 - cy) / fy
    points[2, :n] = 1.0
    rho = np.zeros(n_pad, np.float32)
    rho[:n] = 1.0 / depth.ravel()[full]
    r = rho[:n]
    ix = gx.ravel()[idx] * np.float32(fx)
    iy = gy.ravel()[idx] * np.float32(fy)
    # Warp Jacobian at the identity w.r.t. xi = (omega, v) in normalised coordinates (paper
    # eq. 12), times the image gradient in those coordinates (pixel gradient x focal length).
    jac_t = np.zeros((6, n_pad), np.float32)
    jac_t[0, :n] = -ix * x * y - iy * (1.0 + y * y)
    jac_t[1, :n] = ix * (1.0 + x * x) + iy * x * y
    jac_t[2, :n] = -ix * y + iy * x
    jac_t[3, :n] = ix * r
    jac_t[4, :n] = iy * r
    jac_t[5, :n] = -(ix * x + iy * y) * r
    intensity = np.zeros(n_pad, np.float32)
    intensity[:n] = gray.ravel()[full]
    error_scale = None
    if depth_error is not None:
        error_scale = np.zeros(n_pad, np.float32)
        error_scale[:n] = np.hypot(depth_error.ravel()[full], np.float32(config.depth_relative_error))
        error_scale[:n] *= np.float32(1.0 / config.depth_noise_scale)
    return _Level(
        fx=fx, fy=fy, cx=cx, cy=cy, width=W, height=H, count=n, points=points, inv_depth=rho,
        intensity=intensity, jacobian_t=jac_t, mean_inv_depth=float(r.mean()) if n else 0.0,
        depth_error_scale=error_scale,
    )


class DvoReference:
    """A reference image with depth, precomputed once, to track many current images against.

    Args:
        gray: (H, W) uint8 or float32 image, intensity 0..255.
        depth: (H, W) z-depth, metres or relative units; 0 or non-finite = invalid.
        K: 3x3 intrinsics in pixels at (H, W).
        config: solver settings.
        depth_error: optional (H, W) relative error of ``depth`` per pixel, as its source
            estimates it; added in quadrature to ``config.depth_relative_error`` (ignored when
            that is 0: the depth is taken as exact).
    """

    def __init__(self, gray: np.ndarray, depth: np.ndarray, K: np.ndarray, config: DvoConfig = DvoConfig(),
                 *, depth_error: np.ndarray | None = None):
        gray = _as_gray(gray, "reference image")
        depth = np.asarray(depth)
        if depth.shape != gray.shape:
            raise ValueError(f"reference depth has shape {depth.shape}, image has {gray.shape}")
        self.config = config
        self.shape = gray.shape
        self.K = np.asarray(K, dtype=np.float64)
        self.num_levels = _usable_levels(gray.shape, config)
        images = image_pyramid(gray, self.num_levels)
        depths = depth_pyramid(depth, self.num_levels)
        errors: list[np.ndarray | None] = [None] * self.num_levels
        if depth_error is not None and config.depth_relative_error > 0:
            depth_error = np.asarray(depth_error, dtype=np.float32)
            if depth_error.shape != gray.shape:
                raise ValueError(f"reference depth error has shape {depth_error.shape}, image has {gray.shape}")
            errors = image_pyramid(depth_error, self.num_levels)
        self.levels = [
            _build_level(images[i], depths[i], pyramid_intrinsics(self.K, i), config, i, errors[i])
            for i in range(self.num_levels)
        ]

    def track(self, gray_cur: np.ndarray, T_init: np.ndarray | None = None, *, finest_level: int = 0) -> DvoResult:
        """Estimate ``T_cur_ref`` of a current image (same size and intrinsics as the reference).

        Args:
            gray_cur: (H, W) uint8 or float32 image, 0..255.
            T_init: initial ``T_cur_ref`` (identity if None).
            finest_level: stop after this pyramid level (0 = full size). A coarser stop is a
                cheaper, less precise measurement; its information, in-view fraction and
                photometric error are those of that level.
        """
        cur = _as_gray(gray_cur, "current image")
        if cur.shape != self.shape:
            raise ValueError(f"current image has shape {cur.shape}, reference has {self.shape}")
        T0 = np.eye(4) if T_init is None else np.asarray(T_init, dtype=np.float64)
        if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
            raise ValueError("T_init must be a finite 4x4 transform")
        if not 0 <= finest_level < self.num_levels:
            raise ValueError(f"finest_level must be in 0..{self.num_levels - 1}, got {finest_level}")
        images = image_pyramid(cur, self.num_levels)
        cfg = self.config
        T = T0.copy()
        # The solver only composes rigid increments, so any non-rigid part of the initial guess
        # would survive into the result: project it out.
        T[:3, :3] = orthonormalize(T[:3, :3])
        iterations = 0
        final: _Evaluation | None = None
        first_level: int | None = None
        for level in range(self.num_levels - 1, finest_level - 1, -1):
            lvl = self.levels[level]
            if lvl.count < cfg.min_pixels:
                continue
            # The same fraction of a pixel at every level: a pixel spans 2^level finest pixels.
            threshold = cfg.convergence * 2.0**level
            min_valid = max(cfg.min_pixels, cfg.min_in_view * lvl.count)
            best_T, best = T, None
            metric = np.array([1.0, 1.0, 1.0, lvl.mean_inv_depth, lvl.mean_inv_depth, lvl.mean_inv_depth])
            previous: np.ndarray | None = None
            depth_weight = self._depth_weight(lvl, T0)
            if first_level is None:
                first_level = level
            start = None
            if cfg.recheck_guess:  # gate: one pixel of the coarsest level solved, in this level's pixels
                start = self._better_start(lvl, images[level], T, T0, depth_weight, min_valid,
                                           2.0 ** (first_level - level))
            for it in range(cfg.max_iterations + 1):
                if start is not None:
                    T, ev, start = start[0], start[1], None
                else:
                    ev = self._evaluate(lvl, images[level], T, depth_weight)
                if ev.valid < min_valid or (best is not None and ev.cost > best.cost):
                    T = best_T
                    break
                best_T, best = T, ev
                if it == cfg.max_iterations:
                    break
                self._normal_equations(lvl, ev)
                xi = self._solve(ev)
                if xi is None:
                    break
                iterations += 1
                if max(np.linalg.norm(xi[:3]), np.linalg.norm(xi[3:]) * lvl.mean_inv_depth) < threshold:
                    best_T = T @ se3_exp(-xi)
                    break
                T = T @ se3_exp(-xi * _step_extrapolation(xi * metric, previous, cfg.max_extrapolation))
                previous = xi * metric
            T = best_T
            if level == finest_level:
                final = best
        return self._result(self.levels[finest_level], T0, T, final, iterations)

    def _better_start(self, lvl: _Level, image: np.ndarray, T: np.ndarray, T0: np.ndarray,
                      depth_weight: tuple[np.ndarray, np.ndarray] | None, min_valid: float,
                      min_shift: float) -> tuple[np.ndarray, _Evaluation] | None:
        """Of the pose the coarser levels reached and the initial guess, the one this level's cost
        prefers, with its evaluation; None (go on from ``T``) when the coarser levels moved the
        guess by less than ``min_shift`` of this level's pixels (the parallax angle of the move
        times the focal length, as in the convergence test): then both lie in one basin, and
        going back to the guess would only throw away what the coarser levels refined."""
        xi = se3_log(se3_inverse(T0) @ T)
        moved = max(np.linalg.norm(xi[:3]), np.linalg.norm(xi[3:]) * lvl.mean_inv_depth) * max(lvl.fx, lvl.fy)
        if moved < min_shift:
            return None
        ev = self._evaluate(lvl, image, T, depth_weight)
        ev0 = self._evaluate(lvl, image, T0, depth_weight)
        if ev0.valid >= min_valid and (ev.valid < min_valid or ev0.cost < ev.cost):
            return T0, ev0
        return T, ev

    def _evaluate(self, lvl: _Level, image: np.ndarray, T: np.ndarray,
                  depth_weight: tuple[np.ndarray, np.ndarray] | None = None) -> _Evaluation:
        R = T[:3, :3].astype(np.float32)
        t = T[:3, 3].astype(np.float32)
        q = R @ lvl.points
        q += np.outer(t, lvl.inv_depth)  # paper eq. 9, up to the 1/d factor
        z = q[2]
        front = z > 1e-6  # padding has q = 0
        inv_z = np.float32(1.0) / np.maximum(z, np.float32(1e-6))
        u = q[0] * inv_z
        u *= np.float32(lvl.fx)
        u += np.float32(lvl.cx)
        v = q[1] * inv_z
        v *= np.float32(lvl.fy)
        v += np.float32(lvl.cy)
        shape = (-1, _REMAP_COLUMNS)
        # NaN border: a sample that needs a pixel outside the image (it left the view) is NaN.
        warped = cv2.remap(
            image, u.reshape(shape), v.reshape(shape), cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=float("nan"),
        ).ravel()
        residual = warped - lvl.intensity
        inside = np.isfinite(residual)
        inside &= front
        residual[~inside] = 0.0
        valid = int(np.count_nonzero(inside))
        abs_r = np.abs(residual)
        if depth_weight is not None:
            abs_r *= depth_weight[1]  # the residual in units of its own noise: Huber on that
        delta = np.float32(self.config.huber_delta)
        if delta > 0:
            weights = delta / np.maximum(abs_r, delta)
            clipped = np.minimum(abs_r, delta)
            abs_r -= np.float32(0.5) * clipped
            loss_sum = float(np.dot(clipped, abs_r))  # Huber: r^2/2 inside delta, delta(|r| - delta/2) beyond
        else:
            weights = np.ones_like(residual)
            loss_sum = 0.5 * float(np.dot(residual, residual))
        weights *= inside
        if depth_weight is not None:
            weights *= depth_weight[0]
        cost = loss_sum / valid if valid else np.inf
        return _Evaluation(residual=residual, weights=weights, valid=valid, cost=cost)

    def _depth_weight(self, lvl: _Level, T: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """Per-pixel factor ``w = 1 / (1 + (e |J_t . t| / s)^2)`` on the weights and its square root
        (``e`` = ``depth_relative_error``, with the source's own error estimate of the pixel added
        in quadrature where it gave one; ``s`` = ``depth_noise_scale``, ``t`` the translation of
        ``T``), or None without it. ``J_t . t`` is the intensity change of the pixel's warp when
        its inverse depth doubles (the translation part of the warp is linear in inverse depth)."""
        eps = self.config.depth_relative_error
        if eps <= 0:
            return None
        s = np.asarray(T[:3, 3], dtype=np.float32) @ lvl.jacobian_t[3:6]
        if lvl.depth_error_scale is None:
            s *= np.float32(eps / self.config.depth_noise_scale)
        else:
            s *= lvl.depth_error_scale
        s *= s
        s += np.float32(1.0)
        w = np.reciprocal(s, out=s)
        return w, np.sqrt(w)

    @staticmethod
    def _normal_equations(lvl: _Level, ev: _Evaluation) -> tuple[np.ndarray, np.ndarray]:
        """``(J^T W J, J^T W r)`` in float64, cached on the evaluation."""
        if ev.normal is None:
            jw = lvl.jacobian_t * ev.weights
            ev.normal = (jw @ lvl.jacobian_t.T).astype(np.float64), (jw @ ev.residual).astype(np.float64)
        return ev.normal

    def _solve(self, ev: _Evaluation) -> np.ndarray | None:
        H, g = ev.normal
        try:
            L = np.linalg.cholesky(H)
        except np.linalg.LinAlgError:
            return None
        # The Cholesky factor's diagonal bounds the conditioning cheaply: cond(H) >= (max/min)^2.
        d = np.diag(L)
        if not np.all(np.isfinite(L)) or (d.max() / d.min()) ** 2 > self.config.max_condition:
            return None
        xi = np.linalg.solve(H, g)
        return xi if np.all(np.isfinite(xi)) else None

    def _result(self, lvl: _Level, T0: np.ndarray, T: np.ndarray, final: _Evaluation | None,
                iterations: int) -> DvoResult:
        failed = DvoResult(
            T_cur_ref=T0, information=np.zeros((6, 6)), in_view_fraction=0.0,
            photometric_error=float("inf"), success=False, iterations=iterations,
        )
        if final is None or lvl.count == 0:
            if final is None:
                logger.debug("DVO failed: finest level had too few usable or in-view pixels")
            return failed
        in_view = final.valid / lvl.count
        inside = final.weights > 0
        photometric = float(np.mean(np.abs(final.residual[inside]))) if final.valid else float("inf")
        H, _ = self._normal_equations(lvl, final)
        sigma2 = _residual_variance(final)
        ok = (
            in_view >= self.config.min_in_view
            and np.all(np.isfinite(T))
            and _well_conditioned(H, self.config.max_condition)
            and sigma2 > 0
            and photometric <= self.config.max_photometric_error
        )
        if not ok:
            return DvoResult(
                T_cur_ref=T0, information=np.zeros((6, 6)), in_view_fraction=float(in_view),
                photometric_error=photometric, success=False, iterations=iterations,
            )
        return DvoResult(
            T_cur_ref=T, information=H / sigma2, in_view_fraction=float(in_view),
            photometric_error=photometric, success=True, iterations=iterations,
        )


def _step_extrapolation(step: np.ndarray, previous: np.ndarray | None, limit: float) -> float:
    """Factor on a Gauss-Newton step that follows the previous one in nearly the same direction.

    The inverse-compositional Hessian comes from the reference image's gradients; when the
    current image is a zoomed (forward motion) or blurred view of it, that Hessian is too large
    and the steps shrink geometrically, ``xi_k ~ rho xi_{k-1}``, each one a fraction of the way.
    The sum of that series is ``xi_k / (1 - rho)``: with ``rho`` measured as the projection of
    the step on the previous one (both in the unit-free metric of the convergence test), the step
    is stretched by ``1 / (1 - rho)``, at most ``limit``. Only for well-aligned steps (cosine
    above 0.9, ``0 < rho < 1``); an overshoot raises the cost and is undone by the caller.
    """
    if previous is None or limit <= 1.0:
        return 1.0
    norms = float(np.linalg.norm(step) * np.linalg.norm(previous))
    dot = float(step @ previous)
    if norms == 0.0 or dot < 0.9 * norms:
        return 1.0
    rho = dot / float(previous @ previous)
    return min(limit, 1.0 / (1.0 - rho)) if 0.0 < rho < 1.0 else 1.0


def _residual_variance(ev: _Evaluation) -> float:
    """Weighted mean squared residual ``sum w r^2 / sum w`` of the in-view pixels (0 if none)."""
    w_sum = float(ev.weights.sum())
    return float(np.dot(ev.weights, ev.residual**2) / w_sum) if w_sum > 0 else 0.0


def _well_conditioned(H: np.ndarray, max_condition: float) -> bool:
    if not np.all(np.isfinite(H)):
        return False
    eig = np.linalg.eigvalsh(0.5 * (H + H.T))
    return bool(eig[0] > 0 and eig[-1] / eig[0] < max_condition)


def estimate_relative_pose(
    ref_gray: np.ndarray,
    ref_depth: np.ndarray,
    cur_gray: np.ndarray,
    K: np.ndarray,
    config: DvoConfig = DvoConfig(),
    T_init: np.ndarray | None = None,
) -> DvoResult:
    """One-shot DVO: ``T_cur_ref`` of ``cur_gray`` against ``ref_gray`` with ``ref_depth``."""
    return DvoReference(ref_gray, ref_depth, K, config).track(cur_gray, T_init)
