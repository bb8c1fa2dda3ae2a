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

Units: images in intensity units 0..255 (uint8 or float), depth in metres or any relative unit
(translation then comes out in that unit), ``K`` in pixels at the image size.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import cv2
import numpy as np

from vo.geometry import depth_pyramid, image_pyramid, orthonormalize, pyramid_intrinsics, se3_exp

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
        convergence: a level stops when the update is below this, measured as
            ``max(|omega|, |v| * mean inverse depth)`` (radians; ``|v| / depth`` is the parallax
            angle the translation step causes, so the test is independent of the depth unit).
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
    """Per-level precomputation on the reference (pixel lists padded to ``_REMAP_COLUMNS``)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    count: int  # real (unpadded) pixels
    points: np.ndarray = field(repr=False)  # (3, Np) float32 normalised (x, y, 1)
    inv_depth: np.ndarray = field(repr=False)  # (Np,) float32, 0 for padding
    intensity: np.ndarray = field(repr=False)  # (Np,) float32 reference intensity
    jacobian: np.ndarray = field(repr=False)  # (Np, 6) float32 d r / d xi, columns (omega, v)
    jacobian_t: np.ndarray = field(repr=False)  # (6, Np) contiguous transpose
    real: np.ndarray = field(repr=False)  # (Np,) bool, False for padding
    mean_inv_depth: float


@dataclass
class _Evaluation:
    residual: np.ndarray  # (Np,) float32, 0 where not valid
    weights: np.ndarray  # (Np,) float32 robust weight x validity
    valid: int
    cost: float  # mean robust cost over valid pixels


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


def _build_level(gray: np.ndarray, depth: np.ndarray, K: np.ndarray, config: DvoConfig) -> _Level:
    H, W = gray.shape
    fx, fy, cx, cy = float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2])
    gx = np.zeros_like(gray)
    gy = np.zeros_like(gray)
    # Central differences [-1/2, 0, 1/2], as in the official DDVO; the 1-pixel border is unused.
    gx[:, 1:-1] = 0.5 * (gray[:, 2:] - gray[:, :-2])
    gy[1:-1, :] = 0.5 * (gray[2:, :] - gray[:-2, :])
    mag = np.abs(gx) + np.abs(gy)
    usable = depth > 0
    usable[0, :] = usable[-1, :] = False
    usable[:, 0] = usable[:, -1] = False
    usable &= mag > 0
    idx = np.flatnonzero(usable)
    keep = int(np.ceil(config.pixel_fraction * idx.size))
    if 0 < keep < idx.size and keep >= config.min_pixels:
        part = np.argpartition(-mag.ravel()[idx], keep - 1)[:keep]
        idx = np.sort(idx[part])
    n = idx.size
    n_pad = max(_REMAP_COLUMNS, -(-n // _REMAP_COLUMNS) * _REMAP_COLUMNS)
    v_pix, u_pix = np.divmod(idx, W)
    x = np.zeros(n_pad, np.float32)
    y = np.zeros(n_pad, np.float32)
    rho = np.zeros(n_pad, np.float32)
    x[:n] = (u_pix - cx) / fx
    y[:n] = (v_pix - cy) / fy
    rho[:n] = 1.0 / depth.ravel()[idx]
    ix = np.zeros(n_pad, np.float32)
    iy = np.zeros(n_pad, np.float32)
    ix[:n] = gx.ravel()[idx] * fx
    iy[:n] = gy.ravel()[idx] * fy
    # Warp Jacobian at the identity w.r.t. xi = (omega, v) in normalised coordinates (paper
    # eq. 12), times the image gradient in those coordinates (pixel gradient x focal length).
    jac = np.empty((n_pad, 6), np.float32)
    jac[:, 0] = -ix * x * y - iy * (1.0 + y * y)
    jac[:, 1] = ix * (1.0 + x * x) + iy * x * y
    jac[:, 2] = -ix * y + iy * x
    jac[:, 3] = ix * rho
    jac[:, 4] = iy * rho
    jac[:, 5] = -(ix * x + iy * y) * rho
    intensity = np.zeros(n_pad, np.float32)
    intensity[:n] = gray.ravel()[idx]
    real = np.zeros(n_pad, bool)
    real[:n] = True
    return _Level(
        fx=fx, fy=fy, cx=cx, cy=cy, width=W, height=H, count=n,
        points=np.stack([x, y, np.ones_like(x)]), inv_depth=rho, intensity=intensity,
        jacobian=jac, jacobian_t=np.ascontiguousarray(jac.T), real=real,
        mean_inv_depth=float(rho[:n].mean()) if n else 0.0,
    )


class DvoReference:
    """A reference image with depth, precomputed once, to track many current images against.

    Args:
        gray: (H, W) uint8 or float32 image, intensity 0..255.
        depth: (H, W) z-depth, metres or relative units; 0 or non-finite = invalid.
        K: 3x3 intrinsics in pixels at (H, W).
        config: solver settings.
    """

    def __init__(self, gray: np.ndarray, depth: np.ndarray, K: np.ndarray, config: DvoConfig = DvoConfig()):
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
        self.levels = [
            _build_level(images[i], depths[i], pyramid_intrinsics(self.K, i), config)
            for i in range(self.num_levels)
        ]

    def track(self, gray_cur: np.ndarray, T_init: np.ndarray | None = None) -> DvoResult:
        """Estimate ``T_cur_ref`` of a current image (same size and intrinsics as the reference).

        Args:
            gray_cur: (H, W) uint8 or float32 image, 0..255.
            T_init: initial ``T_cur_ref`` (identity if None).
        """
        cur = _as_gray(gray_cur, "current image")
        if cur.shape != self.shape:
            raise ValueError(f"current image has shape {cur.shape}, reference has {self.shape}")
        T0 = np.eye(4) if T_init is None else np.asarray(T_init, dtype=np.float64)
        if T0.shape != (4, 4) or not np.all(np.isfinite(T0)):
            raise ValueError("T_init must be a finite 4x4 transform")
        images = image_pyramid(cur, self.num_levels)
        cfg = self.config
        T = T0.copy()
        # The solver only composes rigid increments, so any non-rigid part of the initial guess
        # would survive into the result: project it out.
        T[:3, :3] = orthonormalize(T[:3, :3])
        iterations = 0
        final: _Evaluation | None = None
        for level in range(self.num_levels - 1, -1, -1):
            lvl = self.levels[level]
            if lvl.count < cfg.min_pixels:
                continue
            best_T, best = T, None
            for it in range(cfg.max_iterations + 1):
                ev = self._evaluate(lvl, images[level], T)
                if ev.valid < max(cfg.min_pixels, cfg.min_in_view * lvl.count) or (
                    best is not None and ev.cost > best.cost
                ):
                    T = best_T
                    break
                best_T, best = T, ev
                if it == cfg.max_iterations:
                    break
                xi = self._solve(lvl, ev)
                if xi is None:
                    break
                iterations += 1
                T = T @ se3_exp(-xi)
                if max(np.linalg.norm(xi[:3]), np.linalg.norm(xi[3:]) * lvl.mean_inv_depth) < cfg.convergence:
                    best_T = T
                    break
            T = best_T
            if level == 0:
                final = best
        return self._result(T0, T, final, iterations)

    def _evaluate(self, lvl: _Level, image: np.ndarray, T: np.ndarray) -> _Evaluation:
        R = T[:3, :3].astype(np.float32)
        t = T[:3, 3].astype(np.float32)
        q = R @ lvl.points + t[:, None] * lvl.inv_depth  # paper eq. 9, up to the 1/d factor
        z = q[2]
        front = lvl.real & (z > 1e-6)
        inv_z = np.where(front, 1.0 / np.where(front, z, 1.0), 0.0).astype(np.float32)
        u = lvl.fx * q[0] * inv_z + lvl.cx
        v = lvl.fy * q[1] * inv_z + lvl.cy
        inside = front & (u >= 0) & (u <= lvl.width - 1) & (v >= 0) & (v <= lvl.height - 1)
        shape = (-1, _REMAP_COLUMNS)
        warped = cv2.remap(
            image, u.reshape(shape), v.reshape(shape), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
        ).ravel()
        residual = np.where(inside, warped - lvl.intensity, 0.0).astype(np.float32)
        valid = int(np.count_nonzero(inside))
        abs_r = np.abs(residual)
        delta = self.config.huber_delta
        if delta > 0:
            weights = np.where(abs_r <= delta, 1.0, delta / np.maximum(abs_r, 1e-12)).astype(np.float32)
            loss = np.where(abs_r <= delta, 0.5 * residual**2, delta * (abs_r - 0.5 * delta))
        else:
            weights = np.ones_like(residual)
            loss = 0.5 * residual**2
        weights *= inside
        cost = float(np.sum(loss, where=inside) / valid) if valid else np.inf
        return _Evaluation(residual=residual, weights=weights, valid=valid, cost=cost)

    def _weighted_normal_equations(self, lvl: _Level, ev: _Evaluation) -> tuple[np.ndarray, np.ndarray]:
        jw = lvl.jacobian_t * ev.weights
        H = (jw @ lvl.jacobian).astype(np.float64)
        g = (jw @ ev.residual).astype(np.float64)
        return H, g

    def _solve(self, lvl: _Level, ev: _Evaluation) -> np.ndarray | None:
        H, g = self._weighted_normal_equations(lvl, ev)
        try:
            L = np.linalg.cholesky(H)
        except np.linalg.LinAlgError:
            return None
        # The Cholesky factor's diagonal bounds the conditioning cheaply: cond(H) >= (max/min)^2.
        d = np.diag(L)
        if not np.all(np.isfinite(L)) or (d.max() / d.min()) ** 2 > self.config.max_condition:
            return None
        xi = np.linalg.solve(L.T, np.linalg.solve(L, g))
        return xi if np.all(np.isfinite(xi)) else None

    def _result(self, T0: np.ndarray, T: np.ndarray, final: _Evaluation | None, iterations: int) -> DvoResult:
        lvl = self.levels[0]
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
        H, _ = self._weighted_normal_equations(lvl, final)
        w_sum = float(final.weights.sum())
        sigma2 = float(np.sum(final.weights * final.residual**2) / w_sum) if w_sum > 0 else 0.0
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
