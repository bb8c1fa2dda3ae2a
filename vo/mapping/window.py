"""The sliding window of keyframes and their points: the local photometric bundle adjustment.

Keyframes come in from the tracker with their tracked pose and their depth (the depth source's,
in the trajectory's unit). Each hosts points chosen for gradient and spread
(:func:`vo.mapping.points.select_points`), initialised from that depth, which stays on as a prior
(:func:`vo.mapping.solver.add_depth_prior`). At every new keyframe, Levenberg-Marquardt refines
all poses, affine brightness parameters, prior scales and inverse depths of the window against
every keyframe the points are seen in (:mod:`vo.mapping.photometric`), eliminating the points by
the Schur complement (:mod:`vo.mapping.solver`).

Gauge and scale: the oldest keyframe of the window is held fixed (pose, brightness, prior scale);
it carries the trajectory's frame and scale from the windows before. Every other keyframe's prior
has a scale of its own (relative-unit depth) or scale 1 (metric depth); the points that several
keyframes see tie those scales together.

Leaving the window: the oldest keyframe and its points go, and the next one becomes the fixed
anchor at its last estimate. With ``ba.marginalize`` what they said about the remaining keyframes
is kept as a quadratic prior (:mod:`vo.mapping.marginal`, DSO's Schur-complement marginalisation
without its first-estimate Jacobians); without it that information is dropped and only the pose
graph keeps long-range constraints.
"""

from __future__ import annotations

import functools
import logging
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ParamSpec, TypeVar

import cv2
import numpy as np
from threadpoolctl import ThreadpoolController

from vo.dvo import depth_edges
from vo.geometry import se3_exp, se3_inverse
from vo.mapping.config import BAConfig
from vo.mapping.depth_check import epipolar_check
from vo.mapping.marginal import MarginalPrior, marginalize_oldest
from vo.mapping.photometric import Evaluation, Observations, evaluate
from vo.mapping.points import PATTERN, image_gradients, select_points
from vo.mapping.solver import (
    BLOCK,
    SCALE,
    NormalEquations,
    add_affine_prior,
    add_depth_prior,
    add_scale_chain,
    photometric_equations,
    reduced_camera_system,
    solve_schur,
)

logger = logging.getLogger(__name__)

_AFFINE_PRIOR_WEIGHT = 1.0
_CORRECTION_SPACINGS = 1.0  # Gaussian of the dense depth correction, in mean point spacings
_CORRECTION_MAX = 2.0  # a point's refined depth this many times nearer or farther than the pixel it lands on is left out


_P = ParamSpec("_P")
_R = TypeVar("_R")
_BLAS = ThreadpoolController()


def _one_blas_thread(method: Callable[_P, _R]) -> Callable[_P, _R]:
    """Run ``method`` with BLAS limited to one thread. The window's products are small (63 x 1000
    at most) and come by the thousand per second: a second BLAS thread buys nothing, and while
    another process keeps the cores busy OpenBLAS's waiting threads spin against the one working
    (measured: 0.34 s per keyframe with two threads against 0.036 s with one, beside one other
    busy process on 2 cores)."""

    @functools.wraps(method)
    def wrapper(*args: _P.args, **kwargs: _P.kwargs) -> _R:
        with _BLAS.limit(limits=1, user_api="blas"):
            return method(*args, **kwargs)

    return wrapper


@dataclass
class _Keyframe:
    index: int
    T_world_cam: np.ndarray
    images: np.ndarray  # (H, W, 3) float32: intensity, gx, gy
    depth: np.ndarray  # (H, W) the depth it came with (trajectory units)
    affine: np.ndarray = field(default_factory=lambda: np.zeros(2))
    scale: float = 1.0
    # its points
    u: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    v: np.ndarray = field(default_factory=lambda: np.zeros(0, np.float32))
    inv_depth: np.ndarray = field(default_factory=lambda: np.zeros(0))
    prior: np.ndarray = field(default_factory=lambda: np.zeros(0))
    intensity: np.ndarray = field(default_factory=lambda: np.zeros((0, len(PATTERN)), np.float32))
    gradient_weight: np.ndarray = field(default_factory=lambda: np.zeros((0, len(PATTERN))))
    active: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))
    observed: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int32))
    confidence: np.ndarray = field(default_factory=lambda: np.zeros(0))  # factor on each point's prior weight
    front_depth: np.ndarray | None = None  # the dense depth handed to the front end


@dataclass(frozen=True)
class MapperUpdate:
    """What one bundle adjustment gives back to the tracker.

    Attributes:
        poses: refined ``T_world_cam`` of every keyframe in the window, by frame index.
        depth: refined dense depth of the new keyframe for the front end, or None.
        relative: ``(anchor index, new index, T_anchor_new, 6x6 information)`` for the pose
            graph (information in the right-perturbation convention of :class:`vo.dvo.DvoResult`),
            or None.
        stats: iterations, seconds, cost before/after, points, residuals, outliers dropped.
    """

    poses: dict[int, np.ndarray]
    depth: np.ndarray | None
    relative: tuple[int, int, np.ndarray, np.ndarray] | None
    stats: dict[str, float]


@dataclass(frozen=True)
class RetiredKeyframe:
    """A keyframe's points as they leave the window, for measuring what the window did to them.

    Attributes:
        index: the keyframe's frame index.
        u, v: (P,) its points' pixels.
        prior_depth: (P,) the depth it came with at those pixels (trajectory units).
        refined_depth: (P,) the window's last estimate (trajectory units).
        observed: (P,) other keyframes each point was compared in at the last adjustment.
        active: (P,) False for points dropped as outliers.
        depth: (H, W) the dense depth it came with (trajectory units, 0 = none).
        front_depth: (H, W) the dense depth the front end tracked against (the refined one, or
            ``depth`` where there was none).
    """

    index: int
    u: np.ndarray
    v: np.ndarray
    prior_depth: np.ndarray
    refined_depth: np.ndarray
    observed: np.ndarray
    active: np.ndarray
    depth: np.ndarray
    front_depth: np.ndarray


class LocalMapper:
    """The window (module docstring). Feed keyframes with :meth:`add_keyframe`.

    Args:
        K: 3x3 intrinsics of the images (pixels).
        config: settings.
        metric: whether the depth is metric (then every prior keeps scale 1 with ``auto``).
        on_retire: called with each keyframe leaving the window (measurement tools:
            ``tools/mapping_points.py``).
    """

    def __init__(self, K: np.ndarray, config: BAConfig | None = None, *, metric: bool = True,
                 on_retire: Callable[[RetiredKeyframe], None] | None = None) -> None:
        self.K = np.asarray(K, dtype=np.float64)
        self.on_retire = on_retire
        config = config or BAConfig()
        self.config = config
        self.free_scale = config.prior_scale == "free" or (config.prior_scale == "auto" and not metric)
        self.prior_weight = config.prior_weight_metric if metric else config.prior_weight
        self.graph_scale = config.graph_information_scale_metric if metric else config.graph_information_scale
        # Metric depth goes to the front end as it is: correcting exact depth with the window's
        # points (which carry the poses' errors) doubled the ATE on a synthetic world.
        self.refine_depth = config.refine_depth and not metric
        self.check_depth = config.depth_check and not metric  # metric depth is trusted as it is
        self.checked = self.contradicted = 0  # points searched and points the images contradicted
        self.keyframes: list[_Keyframe] = []
        self._history: list[tuple[float, int, int, int]] = []  # seconds, iterations, points, outliers
        self.marginal: MarginalPrior | None = None

    @_one_blas_thread
    def add_keyframe(self, index: int, gray: np.ndarray, depth: np.ndarray, T_world_cam: np.ndarray, *,
                     hold_poses: bool = False) -> MapperUpdate:
        """Add a keyframe (its depth in the trajectory's unit, 0 = none), optimise the window
        (``hold_poses``: every pose as given, for measurements with exact poses)."""
        start = time.perf_counter()
        cfg = self.config
        if len(self.keyframes) == cfg.window:
            if cfg.marginalize:
                self._marginalize_oldest()
            self._retire(self.keyframes.pop(0))
        kf = self._make_keyframe(index, gray, depth, T_world_cam)
        self.keyframes.append(kf)
        stats = self.optimize(hold_poses=hold_poses)
        stats["seconds"] = time.perf_counter() - start
        self._history.append((stats["seconds"], int(stats["iterations"]), int(stats["points"]), int(stats["outliers"])))
        refined = self._refined_depth(kf) if self.refine_depth and len(self.keyframes) > 1 else None
        kf.front_depth = kf.depth if refined is None else refined
        return MapperUpdate(poses={k.index: k.T_world_cam.copy() for k in self.keyframes}, depth=refined,
                            relative=self._relative(stats), stats=stats)

    def _retire(self, kf: _Keyframe) -> None:
        if self.on_retire is not None:
            self.on_retire(RetiredKeyframe(index=kf.index, u=kf.u.copy(), v=kf.v.copy(), prior_depth=1.0 / kf.prior,
                                           refined_depth=1.0 / kf.inv_depth, observed=kf.observed.copy(),
                                           active=kf.active.copy(), depth=kf.depth,
                                           front_depth=kf.depth if kf.front_depth is None else kf.front_depth))

    def _make_keyframe(self, index: int, gray: np.ndarray, depth: np.ndarray, T_world_cam: np.ndarray) -> _Keyframe:
        g = np.asarray(gray, dtype=np.float32)
        gx, gy = image_gradients(g)
        d = np.asarray(depth, dtype=np.float32)
        valid = np.isfinite(d) & (d > 0)
        edges = np.zeros_like(valid)
        # Edges of the 5x5 median of the depth: occlusion boundaries survive it, per-pixel noise
        # (which would make every pixel an edge) does not.
        edges[1:-1, 1:-1] = depth_edges(cv2.medianBlur(np.where(valid, d, 0.0).astype(np.float32), 5), 0.05)
        # The pattern reaches 2 pixels: keep it clear of depth edges (occlusion boundaries).
        valid &= cv2.dilate(edges.astype(np.uint8), np.ones((5, 5), np.uint8)) == 0
        share = max(1, self.config.points // self.config.window)
        u, v = select_points(gx, gy, valid, share, block=self.config.block, min_gradient=self.config.min_gradient)
        kf = _Keyframe(index=index, T_world_cam=np.asarray(T_world_cam, dtype=np.float64).copy(),
                       images=np.dstack([g, gx, gy]), depth=d)
        if self.keyframes:  # the depth source's unit, as the window sees it so far
            kf.scale = self.keyframes[-1].scale if self.free_scale else 1.0
            kf.affine = self.keyframes[-1].affine.copy()
        qu = u[:, None] + PATTERN[None, :, 0].astype(np.int32)
        qv = v[:, None] + PATTERN[None, :, 1].astype(np.int32)
        kf.u, kf.v = u.astype(np.float32), v.astype(np.float32)
        kf.prior = 1.0 / d[v, u].astype(np.float64)
        kf.inv_depth = kf.scale * kf.prior
        kf.intensity = g[qv, qu]
        c2 = self.config.gradient_c**2
        kf.gradient_weight = c2 / (c2 + gx[qv, qu] ** 2 + gy[qv, qu] ** 2)
        kf.active = np.ones(len(u), bool)
        kf.observed = np.zeros(len(u), np.int32)
        kf.confidence = np.ones(len(u))
        if self.check_depth and self.keyframes and len(u):
            self._check_depth(kf, self.keyframes[-1])
        return kf

    def _check_depth(self, kf: _Keyframe, previous: _Keyframe) -> None:
        """Points the previous keyframe's image contradicts (:mod:`vo.mapping.depth_check`) start
        where the search found them, with their prior weakened by ``ba.depth_check_weight``."""
        best, contradicted = epipolar_check(
            self._pattern_rays(kf.u, kf.v), kf.inv_depth, kf.intensity.astype(np.float64), kf.gradient_weight,
            np.stack([kf.T_world_cam, previous.T_world_cam]), np.stack([kf.affine, previous.affine]),
            [kf.images, previous.images], self.K, self.config.huber_delta, search_range=self.config.depth_check_range,
            min_scale=self.config.min_scale)
        kf.inv_depth = np.where(contradicted, best, kf.inv_depth)
        kf.confidence = np.where(contradicted, self.config.depth_check_weight, 1.0)
        self.contradicted += int(contradicted.sum())
        self.checked += len(contradicted)

    def _marginalize_oldest(self) -> None:
        """Replace the marginal prior by what the oldest keyframe, its points and the old prior
        leave on the others (:func:`vo.mapping.marginal.marginalize_oldest`)."""
        ne, leaving = self.leaving_equations()
        T, affine, scale = self._state()
        self.marginal = marginalize_oldest(ne, leaving, self._indices(), T, affine, scale)

    def leaving_equations(self) -> tuple[NormalEquations, np.ndarray]:
        """The normal equations of what leaves with the oldest keyframe, at the current estimates:
        its points' residuals in the other keyframes, their depth priors and the old marginal
        prior; and the mask of those points. Residuals of other keyframes' points in the oldest
        one are dropped, as DSO drops them."""
        arrays = self._arrays()
        leaving = arrays["active"] & (arrays["host"] == 0)
        n = len(self.keyframes)
        obs = Observations.all_pairs(arrays["host"], leaving, n)
        T, affine, scale = self._state()
        ev = evaluate(obs, arrays["rays"], arrays["inv_depth"], arrays["intensity"], arrays["gradient_weight"], T,
                      affine, arrays["images"], self.K, self.config.huber_delta, jacobians=True,
                      min_scale=self.config.min_scale)
        ne = photometric_equations(ev, obs, n, len(leaving))
        add_depth_prior(ne, arrays["host"], arrays["inv_depth"], arrays["prior"], scale, arrays["prior_weight"], leaving)
        if self.marginal is not None:
            self.marginal.add_to(ne, self._indices(), T, affine, scale)
        return ne, leaving

    def _indices(self) -> list[int]:
        return [k.index for k in self.keyframes]

    # --- the problem as flat arrays ---------------------------------------------------------

    def _arrays(self) -> dict[str, np.ndarray]:
        kfs = self.keyframes
        host = np.concatenate([np.full(len(k.u), s) for s, k in enumerate(kfs)])
        return {
            "host": host.astype(np.int64),
            "rays": self._pattern_rays(np.concatenate([k.u for k in kfs]), np.concatenate([k.v for k in kfs])),
            "inv_depth": np.concatenate([k.inv_depth for k in kfs]),
            "prior": np.concatenate([k.prior for k in kfs]),
            "intensity": np.concatenate([k.intensity for k in kfs]).astype(np.float64),
            "gradient_weight": np.concatenate([k.gradient_weight for k in kfs]).astype(np.float64),
            "active": np.concatenate([k.active for k in kfs]),
            "prior_weight": self.prior_weight * np.concatenate([k.confidence for k in kfs]),
            "images": np.stack([k.images for k in kfs]),
        }

    def _pattern_rays(self, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """(P, 8, 3) normalised rays ``K^-1 (q, 1)`` of the pattern pixels around points (u, v)."""
        K_inv = np.linalg.inv(self.K)
        qu = u[:, None] + PATTERN[None, :, 0]
        qv = v[:, None] + PATTERN[None, :, 1]
        rays = np.stack([K_inv[0, 0] * qu + K_inv[0, 2], K_inv[1, 1] * qv + K_inv[1, 2], np.ones_like(qu)], axis=-1)
        return rays.astype(np.float64)

    def _state(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        kfs = self.keyframes
        return (np.stack([k.T_world_cam for k in kfs]), np.stack([k.affine for k in kfs]),
                np.array([k.scale for k in kfs]))

    def _free(self, hold_poses: bool = False) -> np.ndarray:
        free = np.ones(BLOCK * len(self.keyframes), bool)
        free[:BLOCK] = False  # the anchor: oldest keyframe fixed (gauge and scale)
        if not self.free_scale:
            free[SCALE::BLOCK] = False
        if hold_poses:
            for k in range(6):
                free[k::BLOCK] = False
        return free

    def _evaluate(self, arrays: dict[str, np.ndarray], obs: Observations, T: np.ndarray, affine: np.ndarray,
                  scale: np.ndarray, inv_depth: np.ndarray, *, jacobians: bool) -> tuple[Evaluation, float]:
        ev = evaluate(obs, arrays["rays"], inv_depth, arrays["intensity"], arrays["gradient_weight"], T, affine,
                      arrays["images"], self.K, self.config.huber_delta, jacobians=jacobians,
                      min_scale=self.config.min_scale)
        sw = np.sqrt(arrays["prior_weight"])
        r = np.where(arrays["active"], sw * (inv_depth / arrays["prior"] - scale[arrays["host"]]), 0.0)
        scale_a = np.array([255.0**2, 1.0]) * _AFFINE_PRIOR_WEIGHT
        cost = ev.cost + 0.5 * float(r @ r) + 0.5 * float(np.sum(scale_a * affine**2))
        if self.free_scale:
            cost += 0.5 * self.config.scale_weight * float(np.sum(np.diff(scale) ** 2))
            cost += 0.5 * self.config.unit_weight * float(np.sum((scale[1:] - 1.0) ** 2))
        if self.marginal is not None:
            cost += self.marginal.energy(self._indices(), T, affine, scale)
        return ev, cost

    def _equations(self, arrays: dict[str, np.ndarray], obs: Observations, ev: Evaluation, T: np.ndarray,
                   affine: np.ndarray, scale: np.ndarray, inv_depth: np.ndarray) -> NormalEquations:
        ne = photometric_equations(ev, obs, len(self.keyframes), len(inv_depth))
        add_depth_prior(ne, arrays["host"], inv_depth, arrays["prior"], scale, arrays["prior_weight"],
                        arrays["active"])
        add_affine_prior(ne, affine, _AFFINE_PRIOR_WEIGHT)
        if self.free_scale:
            add_scale_chain(ne, scale, self.config.scale_weight, self.config.unit_weight)
        if self.marginal is not None:
            self.marginal.add_to(ne, self._indices(), T, affine, scale)
        return ne

    def normal_equations(self, *, hold_poses: bool = False) -> tuple[NormalEquations, np.ndarray]:
        """The window's normal equations at the current estimates and the mask of its free
        camera variables (for inspection and tests)."""
        arrays = self._arrays()
        obs = Observations.all_pairs(arrays["host"], arrays["active"], len(self.keyframes))
        T, affine, scale = self._state()
        ev, _ = self._evaluate(arrays, obs, T, affine, scale, arrays["inv_depth"], jacobians=True)
        return self._equations(arrays, obs, ev, T, affine, scale, arrays["inv_depth"]), self._free(hold_poses)

    @_one_blas_thread
    def optimize(self, iterations: int | None = None, *, hold_poses: bool = False) -> dict[str, float]:
        """Levenberg-Marquardt over the window; writes the result back into the keyframes.
        ``hold_poses`` keeps every pose as it is (depths, brightness and scales only).
        Returns statistics (see :class:`MapperUpdate`)."""
        stats: dict[str, float] = {"iterations": 0, "points": 0, "residuals": 0, "outliers": 0,
                                   "cost_before": 0.0, "cost_after": 0.0}
        if len(self.keyframes) < 2:
            return stats
        arrays = self._arrays()
        obs = Observations.all_pairs(arrays["host"], arrays["active"], len(self.keyframes))
        T, affine, scale = self._state()
        inv_depth = arrays["inv_depth"].copy()
        free = self._free(hold_poses)
        ev, cost = self._evaluate(arrays, obs, T, affine, scale, inv_depth, jacobians=True)
        stats["cost_before"] = cost
        lam = 1e-4
        ne = None
        for _ in range(iterations or self.config.iterations):
            ne = self._equations(arrays, obs, ev, T, affine, scale, inv_depth)
            accepted = False
            for _attempt in range(4):
                try:
                    dc, dp = solve_schur(ne, free, lam)
                except np.linalg.LinAlgError:
                    lam *= 10.0
                    continue
                T_new, affine_new, scale_new = _apply(T, affine, scale, dc)
                d_new = np.maximum(inv_depth + dp, 1e-6 * np.maximum(inv_depth, 1e-12))
                ev_new, cost_new = self._evaluate(arrays, obs, T_new, affine_new, scale_new, d_new, jacobians=True)
                stats["iterations"] += 1
                if cost_new < cost:
                    T, affine, scale, inv_depth, ev, cost = T_new, affine_new, scale_new, d_new, ev_new, cost_new
                    lam = max(lam / 3.0, 1e-7)
                    accepted = True
                    break
                lam *= 10.0
            if not accepted:
                break
        stats["cost_after"] = cost
        self._write_back(arrays, ev, obs, T, affine, scale, inv_depth)
        stats["points"] = int(arrays["active"].sum())
        stats["residuals"] = int(ev.in_view.sum())
        stats["outliers"] = int(arrays["active"].sum() - sum(k.active.sum() for k in self.keyframes))
        self._last = (arrays, obs, ev, T, affine, scale, inv_depth, free, ne)
        return stats

    def _write_back(self, arrays: dict[str, np.ndarray], ev: Evaluation, obs: Observations, T: np.ndarray,
                    affine: np.ndarray, scale: np.ndarray, inv_depth: np.ndarray) -> None:
        """Store the estimates in the keyframes; points whose residual energy is too high
        (occlusions, moving objects) are deactivated."""
        n_px = np.bincount(obs.point, weights=ev.in_view.sum(axis=1), minlength=len(inv_depth))
        weighted = ev.residual**2 * arrays["gradient_weight"][obs.point] * ev.in_view  # as DSO's energy
        energy = np.bincount(obs.point, weights=weighted.sum(axis=1), minlength=len(inv_depth))
        mean_energy = np.where(n_px > 0, energy / np.maximum(n_px, 1), 0.0)
        outlier = arrays["active"] & (mean_energy > self.config.outlier_energy)
        start = 0
        for s, k in enumerate(self.keyframes):
            n = len(k.u)
            k.T_world_cam, k.affine, k.scale = T[s], affine[s], float(scale[s])
            k.inv_depth = inv_depth[start : start + n]
            k.observed = (n_px[start : start + n] // len(PATTERN)).astype(np.int32)
            k.active = k.active & ~outlier[start : start + n]
            start += n

    def _relative(self, stats: dict[str, float]) -> tuple[int, int, np.ndarray, np.ndarray] | None:
        """The anchor-to-newest relative pose with the information of the newest pose once the
        points and the other keyframes are marginalised (for the pose graph), divided among the
        windows that share its observations."""
        if self.graph_scale <= 0 or len(self.keyframes) < 2 or not stats["iterations"]:
            return None
        arrays, obs, ev, T, affine, scale, inv_depth, free, _ = self._last
        ne = self._equations(arrays, obs, ev, T, affine, scale, inv_depth)
        S = reduced_camera_system(ne, free)
        slots = np.flatnonzero(free)
        new = BLOCK * (len(self.keyframes) - 1)
        pose_rows = np.flatnonzero((slots >= new) & (slots < new + 6))
        try:
            cov = np.linalg.inv(S)[np.ix_(pose_rows, pose_rows)]
            info = np.linalg.inv(cov)
        except np.linalg.LinAlgError:
            return None
        w = ev.weight
        sigma2 = float(np.sum(w * ev.residual**2) / max(np.sum(w), 1e-12))
        if not (sigma2 > 0 and np.all(np.isfinite(info))):
            return None
        # Consecutive windows share all but one keyframe, so the same observations reach the graph
        # in up to (keyframes - 1) of these relative poses: each carries that share of them.
        share = 1.0 / max(1, len(self.keyframes) - 1)
        info = 0.5 * (info + info.T) / sigma2 * share * self.graph_scale
        anchor, newest = self.keyframes[0], self.keyframes[-1]
        return anchor.index, newest.index, se3_inverse(anchor.T_world_cam) @ newest.T_world_cam, info

    def _refined_depth(self, kf: _Keyframe) -> np.ndarray:
        """The new keyframe's depth corrected by the window's refined points: every active,
        observed point of the window (its own included) projected into it, with the log ratio of
        its refined depth to the source's depth at the pixel it lands on (ratios beyond a factor of
        :data:`_CORRECTION_MAX` are occlusions or points gone astray, and left out); the ratios are spread over
        the image by normalised convolution (a Gaussian of :data:`_CORRECTION_SPACINGS` times the
        points' mean spacing; far from any point the correction falls back to their median) and
        applied to the dense depth (DSO tracks against the window's projected points; our DVO
        needs a dense map). With fixed prior scales and without ``ba.refine_unit`` the ratios'
        median is taken out first: the correction changes the depth's shape, not its unit."""
        H, W = kf.depth.shape
        us, vs, ratios = [], [], []
        T_cam_world = se3_inverse(kf.T_world_cam)
        K_inv = np.linalg.inv(self.K)
        for other in self.keyframes:
            ok = other.active & (other.observed > 0)
            if not ok.any():
                continue
            rays = np.stack([K_inv[0, 0] * other.u[ok] + K_inv[0, 2], K_inv[1, 1] * other.v[ok] + K_inv[1, 2],
                             np.ones(int(ok.sum()))], axis=-1)
            X = (rays / other.inv_depth[ok][:, None]) @ (T_cam_world @ other.T_world_cam)[:3, :3].T
            X += (T_cam_world @ other.T_world_cam)[:3, 3]
            z = X[:, 2]
            front = z > 1e-6
            u = np.round(self.K[0, 0] * X[:, 0] / np.where(front, z, 1.0) + self.K[0, 2]).astype(np.int64)
            v = np.round(self.K[1, 1] * X[:, 1] / np.where(front, z, 1.0) + self.K[1, 2]).astype(np.int64)
            inside = front & (u >= 0) & (u < W) & (v >= 0) & (v < H)
            given = kf.depth[v[inside], u[inside]]
            has = given > 0
            ratio = np.log(z[inside][has] / given[has])
            # A point landing on a surface more than _CORRECTION_MAX nearer or farther than itself is
            # an occlusion or a point gone astray, not a correction: left out.
            keep = np.abs(ratio) <= np.log(_CORRECTION_MAX)
            us.append(u[inside][has][keep])
            vs.append(v[inside][has][keep])
            ratios.append(ratio[keep])
        if not us or sum(len(r) for r in ratios) < 10:
            return (kf.depth / np.float32(kf.scale)).astype(np.float32)
        u, v, log_ratio = np.concatenate(us), np.concatenate(vs), np.concatenate(ratios)
        if not (self.free_scale or self.config.refine_unit):
            log_ratio = log_ratio - np.median(log_ratio)
        pixel = v * W + u
        mass = np.bincount(pixel, minlength=H * W).reshape(H, W).astype(np.float32)
        total = np.bincount(pixel, weights=log_ratio, minlength=H * W).reshape(H, W).astype(np.float32)
        sigma = _CORRECTION_SPACINGS * float(np.sqrt(H * W / len(log_ratio)))
        mass = cv2.GaussianBlur(mass, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
        total = cv2.GaussianBlur(total, (0, 0), sigma, borderType=cv2.BORDER_REPLICATE)
        floor = np.float32(0.25 / (2.0 * np.pi * sigma**2))  # a quarter of one point's peak
        median = np.float32(np.median(log_ratio))
        dense = (total + floor * median) / (mass + floor)
        return (kf.depth * np.exp(dense)).astype(np.float32)

    def summary(self) -> dict[str, float]:
        """Keyframes adjusted, median seconds per keyframe and per iteration, mean points and
        outliers dropped per adjustment (for run.json)."""
        if not self._history:
            return {"keyframes": 0}
        h = np.array(self._history, dtype=np.float64)
        its = np.maximum(h[:, 1], 1)
        return {"keyframes": len(h), "seconds_per_keyframe": float(np.median(h[:, 0])),
                "seconds_per_iteration": float(np.median(h[:, 0] / its)), "seconds_total": float(h[:, 0].sum()),
                "points": float(h[:, 2].mean()), "outliers": float(h[:, 3].mean()),
                "contradicted_share": self.contradicted / self.checked if self.checked else 0.0}

    def points_world(self) -> np.ndarray:
        """(N, 3) world positions of the window's active points (for the viewer)."""
        K_inv = np.linalg.inv(self.K)
        out = []
        for k in self.keyframes:
            a = k.active
            rays = np.stack([K_inv[0, 0] * k.u[a] + K_inv[0, 2], K_inv[1, 1] * k.v[a] + K_inv[1, 2],
                             np.ones(int(a.sum()))], axis=-1)
            X = rays / k.inv_depth[a][:, None]
            out.append(X @ k.T_world_cam[:3, :3].T + k.T_world_cam[:3, 3])
        return np.concatenate(out) if out else np.zeros((0, 3))


def _apply(T: np.ndarray, affine: np.ndarray, scale: np.ndarray, dc: np.ndarray) -> tuple[np.ndarray, ...]:
    """The camera variables after the step ``dc`` (poses on the right: ``T exp(delta)``)."""
    blocks = dc.reshape(len(T), BLOCK)
    T_new = np.stack([T[s] @ se3_exp(blocks[s, :6]) for s in range(len(T))])
    return T_new, affine + blocks[:, 6:8], scale + blocks[:, SCALE]
