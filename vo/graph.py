"""Pose-graph smoothing with GTSAM: a fixed-lag iSAM2 smoother online, Levenberg-Marquardt at the end.

Nodes are camera poses ``T_world_cam`` keyed by frame index. Each DVO measurement ``T_i_j`` (maps
points of camera ``j`` into camera ``i``; for a frame tracked against keyframe ``k`` that is
``add_between(frame, k, T_cur_ref, information)``) becomes a ``BetweenFactorPose3(i, j, T_i_j)``:
gtsam's error is ``Log(T_i_j^-1 . T_world_i^-1 T_world_j)``, i.e. the measurement is perturbed on
the right, which is the convention of :attr:`vo.dvo.DvoResult.information`. The noise model is
``Gaussian.Information(information_scale * information)`` inside a robust kernel, so a wrong
measurement (a DVO solve stuck in a bad minimum) is down-weighted instead of bending the graph.
The first pose gets a tight prior (it fixes the gauge; monocular scale is fixed by the depth).
An attitude measurement (:meth:`PoseGraph.add_attitude`: a direction seen in one camera that is
known in the world, such as the road's normal) becomes an ``AttitudeFactorPose3`` on that pose,
which constrains its pitch and roll but not its heading.

Online cost: plain iSAM2 on a long chain re-eliminates more of the tree as it grows (measured:
0.13 -> 0.54 ms per update from 100 to 3000 nodes), so the online estimate comes from gtsam's
``IncrementalFixedLagSmoother`` (iSAM2 over the last ``window`` updates, older nodes
marginalised). A node stays in the window while measurements keep referring to it (a keyframe in
use is never marginalised). :meth:`PoseGraph.update` reads nothing back; :meth:`PoseGraph.estimate`
reads one node. :meth:`PoseGraph.estimates` and the final batch :meth:`PoseGraph.optimize` over
every factor are O(N), for the end of a run or on demand.

Why the online system stays determined (what made gtsam raise ``IndeterminateSystemException``
mid-run): each measurement's information is conditioned (:func:`condition_information`: its
unit-free condition number is capped, so a DVO solve that saw only road or sky, which leaves a
direction almost unobserved, cannot give a numerically singular factor); keys the tracker still
uses are kept in the window (:meth:`PoseGraph.keep`) and a measurement on a key that has left it
goes to the batch solve only. What is left is gtsam's own: its incremental fixed-lag smoother
cannot always marginalise a key that iSAM2's partial re-elimination has left inside the Bayes
tree instead of at a leaf (borglab/gtsam issues 1638 and 1976, pull request 1890), which an old
keyframe kept in the window next to frames being marginalised can cause; seen once in 4541 frames
of a synthetic drive along KITTI 00 with exact depth (frame 3955). So a failed smoother step is
caught: the smoother is re-seeded from its current estimates with a prior on the oldest key of
each connected part of the window, logged and counted (:attr:`PoseGraph.stats`). The final batch
solve falls back to the online estimates if it fails.
"""

from __future__ import annotations

import logging
from collections import deque
from dataclasses import dataclass, field

import gtsam
import numpy as np

from vo.pose_buffer import PoseBuffer

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class GraphConfig:
    """Settings of :class:`PoseGraph`.

    Attributes:
        enabled: False turns the graph into a pass-through (estimates = initial guesses).
        robust_kernel: "huber", "cauchy" or "none" (plain Gaussian).
        robust_threshold: kernel parameter on the whitened error (units of sigma).
        information_scale: factor on every measurement's information. DVO treats pixels as
            independent, which makes its information far too confident in absolute terms; the
            factor brings whitened errors of good measurements to O(1), so that the robust
            threshold means what it says. Only the ratio between measurements matters otherwise.
        prior_sigma: standard deviation (rad and pose units) of the prior on the first pose.
        window: updates (frames) a node stays in the online smoother after the last measurement
            that uses it; older nodes are marginalised, so each online step costs the same
            however long the sequence. The final batch solve uses every factor regardless.
        relinearize_threshold, relinearize_skip: iSAM2 relinearisation settings.
        batch_max_iterations: Levenberg-Marquardt iterations of the final :meth:`PoseGraph.optimize`.
        min_eigen_ratio: smallest eigenvalue of a measurement's information, relative to its
            largest, after scaling rotation and translation to unit mean information each
            (:func:`condition_information`); keeps each factor well conditioned whatever the
            depth's unit.
    """

    enabled: bool = True
    robust_kernel: str = "huber"
    robust_threshold: float = 1.345
    information_scale: float = 1e-3
    prior_sigma: float = 1e-6
    window: int = 100
    relinearize_threshold: float = 0.01
    relinearize_skip: int = 1
    batch_max_iterations: int = 100
    min_eigen_ratio: float = 1e-6

    def __post_init__(self) -> None:
        if self.robust_kernel not in ("huber", "cauchy", "none"):
            raise ValueError(f"robust_kernel must be huber, cauchy or none, got {self.robust_kernel!r}")
        if self.window < 2:
            raise ValueError(f"window must be at least 2 updates, got {self.window}")
        if not 0 < self.min_eigen_ratio < 1:
            raise ValueError(f"min_eigen_ratio must be in (0, 1), got {self.min_eigen_ratio}")


def condition_information(information: np.ndarray, min_eigen_ratio: float = 1e-6) -> np.ndarray:
    """A 6x6 (omega, v) information matrix with its unit-free condition number capped.

    Rotation and translation have different units (radians, depth units), so the matrix is first
    scaled to unit mean diagonal per block, ``S = D^-1/2 I D^-1/2``; eigenvalues of ``S`` below
    ``min_eigen_ratio`` times its largest are raised to that, and the result scaled back. A
    well-conditioned measurement is unchanged to ``min_eigen_ratio``; a degenerate one (a
    direction DVO could not see) stays weak in that direction but no longer singular.

    Raises:
        ValueError: the matrix is not finite, or a block has no positive information.
    """
    info = 0.5 * (np.asarray(information, dtype=np.float64) + np.asarray(information, dtype=np.float64).T)
    if info.shape != (6, 6) or not np.all(np.isfinite(info)):
        raise ValueError(f"information must be a finite 6x6 matrix, got shape {info.shape}")
    block = np.array([np.trace(info[:3, :3]), np.trace(info[3:, 3:])]) / 3.0
    if not np.all(block > 0):
        raise ValueError("information has no positive rotation or translation part")
    d = np.sqrt(np.repeat(block, 3))
    scaled = info / np.outer(d, d)
    eigval, eigvec = np.linalg.eigh(scaled)
    eigval = np.maximum(eigval, min_eigen_ratio * eigval[-1])
    return (eigvec * eigval) @ eigvec.T * np.outer(d, d)


def block_diagonal_information(information: np.ndarray) -> np.ndarray:
    """Isotropic per block: rotation and translation each get their mean diagonal information.

    The motion-model edge of a frame DVO could not track uses this form (scaled down): it carries
    the measurements' units but no direction from the last solve, so it is never degenerate.
    """
    info = np.asarray(information, dtype=np.float64)
    block = np.array([np.trace(info[:3, :3]), np.trace(info[3:, 3:])]) / 3.0
    return np.diag(np.repeat(block, 3))


@dataclass
class GraphStats:
    """What went wrong in the graph during a run, for ``run.json``.

    Attributes:
        fallbacks: smoother steps that failed and were recovered by re-seeding the smoother.
        fallback_steps: the frame (newest key) of each of them.
        skipped_factors: measurements on keys that had left the window (batch solve only).
        attitude_factors: attitude measurements added (:meth:`PoseGraph.add_attitude`).
        batch_failed: the final batch solve failed; the online estimates were used instead.
        errors: the first few error messages (one line each).
    """

    fallbacks: int = 0
    fallback_steps: list[int] = field(default_factory=list)
    skipped_factors: int = 0
    attitude_factors: int = 0
    batch_failed: bool = False
    errors: list[str] = field(default_factory=list)

    def note(self, message: str) -> None:
        if len(self.errors) < 10:
            self.errors.append(message)

    def to_dict(self) -> dict[str, object]:
        return {"fallbacks": self.fallbacks, "fallback_steps": list(self.fallback_steps),
                "skipped_factors": self.skipped_factors, "attitude_factors": self.attitude_factors,
                "batch_failed": self.batch_failed,
                "errors": list(self.errors)}


def _pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


class PoseGraph:
    """Incremental pose graph over frame indices (see the module docstring for conventions)."""

    def __init__(self, config: GraphConfig = GraphConfig()):
        self.config = config
        self._smoother = self._new_smoother()
        self._all_factors = gtsam.NonlinearFactorGraph()
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._new_stamps: dict[int, float] = {}
        self._stamp: dict[int, int] = {}  # key -> last step a factor or keep() referred to it
        self._recent: deque[tuple[int, tuple[int, ...], gtsam.NonlinearFactor]] = deque()
        self._step = 0
        self._initial = PoseBuffer()
        self._online = PoseBuffer()  # each node's estimate right after the update that added it
        self._final: dict[int, np.ndarray] | None = None
        self.stats = GraphStats()

    def _new_smoother(self) -> gtsam.IncrementalFixedLagSmoother:
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(self.config.relinearize_threshold)
        params.relinearizeSkip = self.config.relinearize_skip
        # Reuse the slots of marginalised factors: otherwise the smoother's factor list keeps
        # growing (with empty slots) and so does the cost of each step.
        params.findUnusedFactorSlots = True
        return gtsam.IncrementalFixedLagSmoother(float(self.config.window), params)

    def __len__(self) -> int:
        return len(self._initial)

    def __contains__(self, i: object) -> bool:
        return i in self._initial

    def add_pose(self, i: int, T_world_i: np.ndarray) -> None:
        """Add node ``i`` (larger than every node so far) with an initial guess; the first node
        added also gets the prior."""
        if i in self._initial:
            raise ValueError(f"pose {i} is already in the graph")
        T = np.asarray(T_world_i, dtype=np.float64)
        self._initial.append(i, T)
        self._final = None
        if not self.config.enabled:
            return
        self._new_values.insert(i, _pose3(T))
        self._touch(i)
        if len(self._initial) == 1:
            self._add_factor(gtsam.PriorFactorPose3(i, _pose3(T), self._prior_noise()), (i,))

    def _prior_noise(self) -> gtsam.noiseModel.Base:
        return gtsam.noiseModel.Isotropic.Sigma(6, self.config.prior_sigma)

    def _robust(self, noise: gtsam.noiseModel.Base) -> gtsam.noiseModel.Base:
        """``noise`` inside the configured robust kernel (if any)."""
        if self.config.robust_kernel == "none":
            return noise
        kernel_type = (
            gtsam.noiseModel.mEstimator.Huber
            if self.config.robust_kernel == "huber"
            else gtsam.noiseModel.mEstimator.Cauchy
        )
        return gtsam.noiseModel.Robust.Create(kernel_type.Create(self.config.robust_threshold), noise)

    def add_attitude(self, i: int, direction_cam: np.ndarray, direction_world: np.ndarray, sigma_rad: float) -> None:
        """Add a measurement of pose ``i``'s attitude: the unit vector ``direction_cam``, seen in
        camera ``i``, is ``direction_world`` in the world (``R_world_i @ direction_cam ==
        direction_world``), with an isotropic standard deviation ``sigma_rad`` on its 2-D tangent
        error and the robust kernel of the DVO measurements. Constrains the two rotations that tilt
        that direction (pitch and roll for a vertical one), not the rotation about it.

        Raises:
            ValueError: the pose was never added, a direction is not a finite non-zero 3-vector, or
                the sigma is not positive.
        """
        if i not in self._initial:
            raise ValueError(f"pose {i} must be added before a measurement uses it")
        if not sigma_rad > 0:
            raise ValueError(f"attitude measurement on pose {i}: sigma must be positive, got {sigma_rad}")
        units = []
        for name, d in (("camera", direction_cam), ("world", direction_world)):
            d = np.asarray(d, dtype=np.float64).reshape(-1)
            n = float(np.linalg.norm(d)) if d.shape == (3,) else 0.0
            if not (np.isfinite(n) and n > 0):
                raise ValueError(f"attitude measurement on pose {i}: the {name} direction must be a finite "
                                 f"non-zero 3-vector, got {d}")
            units.append(gtsam.Unit3(d / n))
        if not self.config.enabled:
            return
        noise = self._robust(gtsam.noiseModel.Isotropic.Sigma(2, float(sigma_rad)))
        factor = gtsam.AttitudeFactorPose3(i, units[1], noise, units[0])
        self.stats.attitude_factors += 1
        if not self._in_window(i):
            self._all_factors.add(factor)
            self._final = None
            self.stats.skipped_factors += 1
            return
        self._add_factor(factor, (i,))
        self._touch(i)

    def add_between(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray) -> None:
        """Add a measurement ``T_i_j`` (camera ``j`` to camera ``i``) with its 6x6 information
        in the (omega, v) right-perturbation convention of :class:`vo.dvo.DvoResult`.

        The information is conditioned (:func:`condition_information`). A measurement on a node
        that has already left the online window goes into the final batch solve only (counted
        in ``stats.skipped_factors``).

        Raises:
            ValueError: a node was never added, or the information is not finite with a
                positive rotation and translation part.
        """
        for k in (i, j):
            if k not in self._initial:
                raise ValueError(f"pose {k} must be added before a measurement uses it")
        if not self.config.enabled:
            return
        try:
            info = condition_information(information, self.config.min_eigen_ratio) * self.config.information_scale
        except ValueError as exc:
            raise ValueError(f"measurement {i}-{j}: {exc}") from None
        noise = self._robust(gtsam.noiseModel.Gaussian.Information(info))
        factor = gtsam.BetweenFactorPose3(i, j, _pose3(T_i_j), noise)
        if not all(self._in_window(k) for k in (i, j)):
            self._all_factors.add(factor)
            self._final = None
            self.stats.skipped_factors += 1
            return
        self._add_factor(factor, (i, j))
        self._touch(i)
        self._touch(j)

    def keep(self, i: int) -> None:
        """Keep node ``i`` in the online window for this step (the tracker calls it for the
        keyframes it still measures against, so a long stop or a run of failed solves against
        them does not marginalise them)."""
        if self.config.enabled and self._in_window(i):
            self._touch(i)

    def _in_window(self, i: int) -> bool:
        stamp = self._stamp.get(i)
        return stamp is not None and stamp >= self._step - self.config.window

    def _touch(self, i: int) -> None:
        self._new_stamps[i] = float(self._step)
        self._stamp[i] = self._step

    def _add_factor(self, factor: gtsam.NonlinearFactor, keys: tuple[int, ...]) -> None:
        self._new_factors.add(factor)
        self._recent.append((self._step, keys, factor))
        self._all_factors.add(factor)
        self._final = None

    def update(self) -> None:
        """One smoother step with everything added since the last one (reads no estimate back
        except the new nodes', kept as a fallback for when they leave the window).

        A failed step (gtsam raising, e.g. an indeterminate system) re-seeds the smoother from
        its last estimates (:meth:`_reseed`); it is logged and counted in :attr:`stats`."""
        if not self.config.enabled or not (self._new_factors.size() or self._new_values.size()):
            return
        added = sorted(int(k) for k in self._new_values.keys())
        try:
            self._smoother.update(self._new_factors, self._new_values, self._timestamps(self._new_stamps))
        except (RuntimeError, IndexError, ValueError) as exc:
            self._reseed(exc, added)
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._new_stamps = {}
        self._step += 1
        self._prune()
        for key in added:
            self._online.append(key, self._estimate_or_initial(key))

    @staticmethod
    def _timestamps(stamps: dict[int, float]) -> gtsam.FixedLagSmootherKeyTimestampMap:
        out = gtsam.FixedLagSmootherKeyTimestampMap()
        for key, stamp in stamps.items():
            out.insert((key, stamp))
        return out

    def _prune(self) -> None:
        """Forget bookkeeping of keys and factors that have left the window (every ``window`` steps)."""
        if self._step % self.config.window:
            return
        self._stamp = {k: s for k, s in self._stamp.items() if self._in_window(k)}
        self._recent = deque(e for e in self._recent if all(k in self._stamp for k in e[1]))

    def _estimate_or_initial(self, i: int) -> np.ndarray:
        try:
            return self._smoother.calculateEstimatePose3(i).matrix()
        except (RuntimeError, IndexError):
            return self._online.get(i, self._initial[i])

    def _reseed(self, error: Exception, added: list[int]) -> None:
        """Replace the smoother by a new one holding the window's keys at their last estimates,
        the window's factors, and a prior on the oldest key of each connected part (what the
        marginalised past pinned down). If even that fails, every key gets a prior alone."""
        step_key = added[-1] if added else int(self._initial.indices[-1])
        message = str(error).strip().splitlines()[0] if str(error).strip() else ""
        self.stats.fallbacks += 1
        self.stats.fallback_steps.append(step_key)
        self.stats.note(f"frame {step_key}: {type(error).__name__}: {message}")
        logger.warning("pose graph: smoother step failed at frame %d (%s: %s); re-seeding it from its estimates",
                       step_key, type(error).__name__, message)
        keys = sorted(k for k in self._stamp if self._in_window(k))
        estimates = {k: self._estimate_or_initial(k) for k in keys}
        factors = [(ks, f) for _, ks, f in self._recent if all(k in estimates for k in ks)]
        stamps = {k: float(self._stamp[k]) for k in keys}
        graph = gtsam.NonlinearFactorGraph()
        anchored: set[int] = set()
        for ks, f in factors:
            graph.add(f)
            if isinstance(f, gtsam.PriorFactorPose3):  # an attitude factor holds 2 of 6 directions
                anchored.add(ks[0])
        for root in _component_roots(keys, [ks for ks, _ in factors], anchored):
            graph.add(gtsam.PriorFactorPose3(root, _pose3(estimates[root]), self._prior_noise()))
        values = gtsam.Values()
        for k in keys:
            values.insert(k, _pose3(estimates[k]))
        try:
            self._smoother = self._new_smoother()
            self._smoother.update(graph, values, self._timestamps(stamps))
        except (RuntimeError, IndexError, ValueError) as exc:
            self.stats.note(f"frame {step_key}: re-seeding failed too ({type(exc).__name__}); priors only")
            logger.warning("pose graph: re-seeding failed at frame %d; every key held at its estimate", step_key)
            graph = gtsam.NonlinearFactorGraph()
            for k in keys:
                graph.add(gtsam.PriorFactorPose3(k, _pose3(estimates[k]), self._prior_noise()))
            self._smoother = self._new_smoother()
            self._smoother.update(graph, values, self._timestamps(stamps))
        self._recent = deque((self._step, ks, f) for ks, f in factors)

    def estimate(self, i: int) -> np.ndarray:
        """Current ``T_world_cam`` of node ``i``: the batch result after :meth:`optimize`; else the
        smoother's estimate as of the last :meth:`update` (for a node already marginalised, its
        estimate when it was added; for a node added since, or with the graph disabled, its
        initial guess)."""
        if i not in self._initial:
            raise KeyError(f"pose {i} is not in the graph")
        if self._final is not None:
            return self._final[i].copy()
        if not self.config.enabled or i not in self._online:
            return self._initial[i]
        if self._in_window(i):
            return self._estimate_or_initial(i)
        return self._online[i]

    def estimates(self) -> dict[int, np.ndarray]:
        """``estimate(i)`` of every node (O(N): on demand, not per frame)."""
        if self._final is not None:
            return {i: T.copy() for i, T in self._final.items()}
        estimates = self._initial.to_dict()
        if self.config.enabled:
            estimates.update(self._online.to_dict())
            try:
                estimates.update(_to_dict(self._smoother.calculateEstimate()))
            except (RuntimeError, IndexError) as exc:
                logger.warning("pose graph: no smoother estimate (%s); using each node's estimate when added", exc)
        return estimates

    def optimize(self) -> dict[int, np.ndarray]:
        """Batch Levenberg-Marquardt over all factors, started from the online estimates;
        ``T_world_cam`` of every node (also what :meth:`estimate` returns afterwards). If the
        solve fails, the online estimates are the result (``stats.batch_failed``)."""
        if not self.config.enabled or not len(self._initial):
            return self._initial.to_dict()
        self.update()
        start = self.estimates()
        initial = gtsam.Values()
        for i, T in start.items():
            initial.insert(i, _pose3(T))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.config.batch_max_iterations)
        try:
            result = gtsam.LevenbergMarquardtOptimizer(self._all_factors, initial, params).optimize()
        except (RuntimeError, IndexError, ValueError) as exc:
            self.stats.batch_failed = True
            self.stats.note(f"batch solve: {type(exc).__name__}: {str(exc).strip()[:200]}")
            logger.warning("pose graph: the final batch solve failed (%s); keeping the online estimates", exc)
            self._final = start
            return {i: T.copy() for i, T in start.items()}
        logger.debug(
            "pose graph: %d poses, %d factors, error %.4g -> %.4g",
            len(self._initial), self._all_factors.size(),
            self._all_factors.error(initial), self._all_factors.error(result),
        )
        self._final = _to_dict(result)
        return {i: T.copy() for i, T in self._final.items()}


def _component_roots(keys: list[int], factor_keys: list[tuple[int, ...]], anchored: set[int]) -> list[int]:
    """The oldest key of every connected part of the window (keys joined by factors) that holds
    no anchored key (one with a unary prior)."""
    parent = {k: k for k in keys}

    def find(k: int) -> int:
        while parent[k] != k:
            parent[k] = parent[parent[k]]
            k = parent[k]
        return k

    for ks in factor_keys:
        for a, b in zip(ks, ks[1:], strict=False):
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    has_anchor = {find(k) for k in anchored}
    return sorted({find(k) for k in keys} - has_anchor)


def _to_dict(values: gtsam.Values) -> dict[int, np.ndarray]:
    keys = list(values.keys())
    rows = gtsam.utilities.extractPose3(values)
    T = np.zeros((len(keys), 4, 4))
    T[:, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
    T[:, :3, 3] = rows[:, 9:]
    T[:, 3, 3] = 1.0
    return {int(k): T[n] for n, k in enumerate(keys)}
