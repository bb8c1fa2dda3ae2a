"""Pose-graph smoothing with GTSAM: a fixed-lag iSAM2 smoother online, Levenberg-Marquardt at the end.

Nodes are camera poses ``T_world_cam`` keyed by frame index. Each DVO measurement ``T_i_j`` (maps
points of camera ``j`` into camera ``i``; for a frame tracked against keyframe ``k`` that is
``add_between(frame, k, T_cur_ref, information)``) becomes a ``BetweenFactorPose3(i, j, T_i_j)``:
gtsam's error is ``Log(T_i_j^-1 . T_world_i^-1 T_world_j)``, i.e. the measurement is perturbed on
the right, which is the convention of :attr:`vo.dvo.DvoResult.information`. The noise model is
``Gaussian.Information(information_scale * information)`` inside a robust kernel, so a wrong
measurement (a DVO solve stuck in a bad minimum) is down-weighted instead of bending the graph.
The first pose gets a tight prior (it fixes the gauge; monocular scale is fixed by the depth).

Online cost: plain iSAM2 on a long chain re-eliminates more of the tree as it grows (measured:
0.13 -> 0.54 ms per update from 100 to 3000 nodes), so the online estimate comes from gtsam's
``IncrementalFixedLagSmoother`` (iSAM2 over the last ``window`` updates, older nodes
marginalised). A node stays in the window while measurements keep referring to it (a keyframe in
use is never marginalised). :meth:`PoseGraph.update` reads nothing back; :meth:`PoseGraph.estimate`
reads one node. :meth:`PoseGraph.estimates` and the final batch :meth:`PoseGraph.optimize` over
every factor are O(N), for the end of a run or on demand.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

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

    def __post_init__(self) -> None:
        if self.robust_kernel not in ("huber", "cauchy", "none"):
            raise ValueError(f"robust_kernel must be huber, cauchy or none, got {self.robust_kernel!r}")
        if self.window < 2:
            raise ValueError(f"window must be at least 2 updates, got {self.window}")


def _pose3(T: np.ndarray) -> gtsam.Pose3:
    return gtsam.Pose3(np.asarray(T, dtype=np.float64))


class PoseGraph:
    """Incremental pose graph over frame indices (see the module docstring for conventions)."""

    def __init__(self, config: GraphConfig = GraphConfig()):
        self.config = config
        params = gtsam.ISAM2Params()
        params.setRelinearizeThreshold(config.relinearize_threshold)
        params.relinearizeSkip = config.relinearize_skip
        # Reuse the slots of marginalised factors: otherwise the smoother's factor list keeps
        # growing (with empty slots) and so does the cost of each step.
        params.findUnusedFactorSlots = True
        self._smoother = gtsam.IncrementalFixedLagSmoother(float(config.window), params)
        self._all_factors = gtsam.NonlinearFactorGraph()
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._new_stamps: dict[int, float] = {}
        self._step = 0
        self._initial = PoseBuffer()
        self._online = PoseBuffer()  # each node's estimate right after the update that added it
        self._final: dict[int, np.ndarray] | None = None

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
        self._new_stamps[i] = float(self._step)
        if len(self._initial) == 1:
            noise = gtsam.noiseModel.Isotropic.Sigma(6, self.config.prior_sigma)
            self._add_factor(gtsam.PriorFactorPose3(i, _pose3(T), noise))

    def add_between(self, i: int, j: int, T_i_j: np.ndarray, information: np.ndarray) -> None:
        """Add a measurement ``T_i_j`` (camera ``j`` to camera ``i``) with its 6x6 information
        in the (omega, v) right-perturbation convention of :class:`vo.dvo.DvoResult`. Both nodes
        must still be in the online window (the tracker only measures against recent frames and
        its current keyframes, which the measurement keeps in the window)."""
        for k in (i, j):
            if k not in self._initial:
                raise ValueError(f"pose {k} must be added before a measurement uses it")
        if not self.config.enabled:
            return
        info = 0.5 * (information + information.T) * self.config.information_scale
        if not np.all(np.isfinite(info)) or np.linalg.eigvalsh(info)[0] <= 0:
            raise ValueError(f"information of measurement {i}-{j} is not finite positive definite")
        noise = gtsam.noiseModel.Gaussian.Information(info)
        if self.config.robust_kernel != "none":
            kernel_type = (
                gtsam.noiseModel.mEstimator.Huber
                if self.config.robust_kernel == "huber"
                else gtsam.noiseModel.mEstimator.Cauchy
            )
            noise = gtsam.noiseModel.Robust.Create(kernel_type.Create(self.config.robust_threshold), noise)
        self._add_factor(gtsam.BetweenFactorPose3(i, j, _pose3(T_i_j), noise))
        self._new_stamps[i] = self._new_stamps[j] = float(self._step)

    def _add_factor(self, factor: gtsam.NonlinearFactor) -> None:
        self._new_factors.add(factor)
        self._all_factors.add(factor)
        self._final = None

    def update(self) -> None:
        """One smoother step with everything added since the last one (reads no estimate back
        except the new nodes', kept as a fallback for when they leave the window)."""
        if not self.config.enabled or not (self._new_factors.size() or self._new_values.size()):
            return
        stamps = gtsam.FixedLagSmootherKeyTimestampMap()
        for key, stamp in self._new_stamps.items():
            stamps.insert((key, stamp))
        added = [int(k) for k in self._new_values.keys()]
        self._smoother.update(self._new_factors, self._new_values, stamps)
        self._new_factors = gtsam.NonlinearFactorGraph()
        self._new_values = gtsam.Values()
        self._new_stamps = {}
        self._step += 1
        for key in sorted(added):
            self._online.append(key, self._smoother.calculateEstimatePose3(key).matrix())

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
        try:
            return self._smoother.calculateEstimatePose3(i).matrix()
        except RuntimeError:  # marginalised out of the window
            return self._online[i]

    def estimates(self) -> dict[int, np.ndarray]:
        """``estimate(i)`` of every node (O(N): on demand, not per frame)."""
        if self._final is not None:
            return {i: T.copy() for i, T in self._final.items()}
        estimates = self._initial.to_dict()
        if self.config.enabled:
            estimates.update(self._online.to_dict())
            estimates.update(_to_dict(self._smoother.calculateEstimate()))
        return estimates

    def optimize(self) -> dict[int, np.ndarray]:
        """Batch Levenberg-Marquardt over all factors, started from the online estimates;
        ``T_world_cam`` of every node (also what :meth:`estimate` returns afterwards)."""
        if not self.config.enabled or not len(self._initial):
            return self._initial.to_dict()
        self.update()
        initial = gtsam.Values()
        for i, T in self.estimates().items():
            initial.insert(i, _pose3(T))
        params = gtsam.LevenbergMarquardtParams()
        params.setMaxIterations(self.config.batch_max_iterations)
        result = gtsam.LevenbergMarquardtOptimizer(self._all_factors, initial, params).optimize()
        logger.debug(
            "pose graph: %d poses, %d factors, error %.4g -> %.4g",
            len(self._initial), self._all_factors.size(),
            self._all_factors.error(initial), self._all_factors.error(result),
        )
        self._final = _to_dict(result)
        return {i: T.copy() for i, T in self._final.items()}


def _to_dict(values: gtsam.Values) -> dict[int, np.ndarray]:
    keys = list(values.keys())
    rows = gtsam.utilities.extractPose3(values)
    T = np.zeros((len(keys), 4, 4))
    T[:, :3, :3] = rows[:, :9].reshape(-1, 3, 3)
    T[:, :3, 3] = rows[:, 9:]
    T[:, 3, 3] = 1.0
    return {int(k): T[n] for n, k in enumerate(keys)}
