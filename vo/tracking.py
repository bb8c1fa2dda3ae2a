"""Keyframe-based DVO tracking: motion model, keyframes, depth-scale consistency, failure flags.

Every frame is tracked against the current keyframe (DVO initialised from a constant-velocity
guess), and optionally against the keyframes before it (extra graph measurements). A frame
becomes the new keyframe when too little of the keyframe stays in view or it moved too far
(translation relative to the keyframe's median depth, or rotation). Its depth is then taken at
the source's scale (``keyframe_scale="source"``), rescaled to the previous keyframe's geometry
(``"align"``, :func:`vo.scale.align_depth_scale`), or scaled to metres with the ground plane when
a camera height is given, so the trajectory has one scale. When DVO fails the
frame is tried again from rest (the previous frame's pose, the keyframe's); if that fails too it
keeps the motion-model pose and is flagged; after ``lost_after`` failures in a row the
current frame is made a keyframe at that pose so that tracking can restart.

Only the depth of frames that become keyframes is used. Poses are ``T_world_cam`` with the
first frame at the identity; :attr:`TrackedFrame.T_world_cam` is the raw (unsmoothed) estimate.
"""

from __future__ import annotations

import dataclasses
import logging
from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np

from vo.dvo import DvoConfig, DvoReference, DvoResult
from vo.errors import ConfigError
from vo.geometry import orthonormalize, rotation_angle_deg, se3_inverse, strided_intrinsics, unproject
from vo.graph import PoseGraph, block_diagonal_information
from vo.keyframe_map import KeyframeMap
from vo.mapping import LocalMapper
from vo.pose_buffer import PoseBuffer
from vo.scale import align_depth_scale, ground_plane_height

logger = logging.getLogger(__name__)

#: Pixel stride and RANSAC hypotheses of the road-plane fit for the attitude measurement: 1664
#: points at 416x128 and 100 hypotheses, a quarter and a third of the scale fit's (the normal needs
#: fewer; with half the lower image on the road, 100 hypotheses all miss it with probability 2e-6).
_ROAD_STRIDE = 4
_ROAD_HYPOTHESES = 100
#: Pixel stride of the unit check's alignment (``TrackingConfig.unit_outlier_ratio``): a test for
#: a factor of 1.5 needs no precision, and every 4th pixel costs a quarter of every 2nd's (1.2
#: against 5.0 ms a keyframe at 416x128; on the 134 keyframes of a 300-frame world within 0.5 % of it).
_UNIT_CHECK_STRIDE = 4

#: Values of ``TrackingConfig.keyframe_scale``.
KEYFRAME_SCALES = ("source", "align")


@dataclass(frozen=True)
class TrackingConfig:
    """Settings of :class:`Tracker`.

    Attributes:
        dvo: solver settings.
        keyframe_min_in_view: new keyframe when the in-view fraction against the keyframe drops
            below this.
        keyframe_translation: new keyframe when the translation from the keyframe exceeds this
            fraction of the keyframe's median depth.
        keyframe_rotation_deg: new keyframe when the rotation from the keyframe exceeds this.
        extra_keyframes: how many older keyframes each frame is also tracked against; each
            success is one more graph measurement (redundancy for smoothing). Costs one DVO
            solve per frame and older keyframe.
        extra_finest_level: the pyramid level those extra solves stop at (0 = full size). They
            start from the pose just tracked, composed with the keyframe poses, so the coarse
            levels converge at once; stopping at level 1 costs about a quarter of a full-size
            solve, and the graph weights the coarser measurement by its own (smaller)
            information.
        retry_at_rest: when DVO fails from the constant-velocity guess, solve again from the
            previous frame's pose (no motion since it) and from the keyframe's, and keep the
            successful solve with the lowest photometric error (a few of DSO's motion hypotheses).
            A guess is only as good as the last velocity: after a wrongly tracked frame, or where
            the motion changes abruptly, it starts DVO outside its basin, and every frame after
            repeats the wrong velocity. Costs one or two solves, and only on a failure (or, with
            ``retry_error_ratio``, on a suspect success).
        retry_error_ratio: with ``retry_at_rest``, a success whose photometric error exceeds this
            many times the previous tracked frame's is retried the same way, and the solve with
            the lowest error is kept (DSO's re-track threshold, ``setting_reTrackThreshold`` 1.5):
            in a sharp turn DVO can converge from a wrong velocity to a wrong minimum that still
            passes ``max_photometric_error``, and the next guess repeats it. None: failures only.
        lost_after: consecutive DVO failures after which the current frame becomes a keyframe at
            its motion-model pose.
        motion_information: information of the motion-model measurement that links a failed
            frame to the previous one in the graph, as a fraction of the information of the last
            successful DVO measurement: weak, it only keeps the graph determined. Relative, so it
            is in the same units as the measurements whatever the depth's unit (a fixed value was
            1e-12 of a DVO measurement with relative-scale depth, and GTSAM refused the system
            as indeterminate).
        keyframe_scale: how a new keyframe's depth is put in the trajectory's unit (without
            ``camera_height``). ``"source"``: as the depth source gives it (factor 1, or the
            first keyframe's factor): right for metric depth (ground truth, stereo) and for a
            learned model whose output scale is consistent from frame to frame, as our trained
            models' is (the scale anchor holds each image's mean raw inverse depth). ``"align"``:
            rescaled to agree with the previous keyframe's geometry
            (:func:`vo.scale.align_depth_scale`), for sources whose scale changes from frame to
            frame; each alignment inherits the depth's distance-dependent errors, so with
            predicted depth the scale drifts (measured on held-out synthetic worlds 01-04 with the
            default model: ATE after Sim(3) 2-13x that of ``"source"``).
        camera_height: camera height above the ground in metres; when set, every keyframe's
            depth is scaled to metres with the ground plane (falling back to ``keyframe_scale``
            where no plane is found).
        unit_outlier_ratio: with ``keyframe_scale="source"``, no ``camera_height`` and
            relative-unit depth (a network): a frame due to become a keyframe whose depth, aligned
            to the current keyframe's geometry (:func:`vo.scale.align_depth_scale`), needs a factor
            further than this from the source's unit (either way) is one where the network got the
            whole image wrong (a wall filling the view: 1.7-6x on unseen synthetic worlds, against
            a keyframe-to-keyframe spread of 1-4 % and at most 1.25x otherwise). While the frame
            still sees half of ``keyframe_min_in_view`` of the keyframe it does not become one
            (tracking stays on the keyframe and the next frame is tried); below that it becomes a
            keyframe at the alignment's factor, and the next keyframe starts from the source's unit
            again. Only against a keyframe that vouches for its unit: not the first (nothing
            checked it) nor one made at a pose DVO did not track. None: no check.
        unit_outlier_frames: at most this many such frames in a row stay off a keyframe; for as
            many more each frame due to become one does so at the alignment's factor; after twice
            this many the next due frame becomes one at the source's unit (a disagreement that
            outlasts the network's failures, measured at 1-11 frames, is its unit having moved
            with the scene: a 5x swing over the first 80 frames of long drive 08).
        scale_min_pixels: fewest co-visible pixels for a keyframe scale alignment; with fewer the
            previous keyframe's factor is reused.
        road_attitude_sigma_deg: standard deviation (degrees) of a measurement, per keyframe, that
            the road's normal (the ground plane fitted in the keyframe's depth,
            :func:`vo.scale.ground_plane_height`) points the same way in the world as at the
            first keyframe where a plane was found; it goes to the pose graph as an attitude
            factor (pitch and roll, not heading). A camera on a car keeps its tilt to the road,
            and roads tilt by a few degrees (grades up to 6-10 %, 3.4-5.7 deg); without it the
            front end's pitch and roll drift freely (a 3.7 km drive with the model: 29 deg of
            pitch). Relative-unit depth only (a network): with metric depth (ground truth, stereo)
            the front end holds its tilt better than the roads keep theirs (synthetic worlds 01-09
            with exact depth: ATE x1.32 with it). None: no such measurement (a handheld camera,
            or no road in view).
        map_stride: pixel subsampling of the keyframe points kept for the map / viewer.
        map_keyframes: how many of the most recent keyframes keep their points in camera
            coordinates (so :meth:`Tracker.keyframe_points` can place them with final poses);
            an older keyframe's points are placed with the graph's estimate at that moment and
            handed to the tracker's ``point_map`` (or dropped without one), so memory stays
            bounded on long sequences.
    """

    dvo: DvoConfig = field(default_factory=DvoConfig)
    keyframe_min_in_view: float = 0.7
    keyframe_translation: float = 0.1
    keyframe_rotation_deg: float = 5.0
    extra_keyframes: int = 1
    extra_finest_level: int = 0
    retry_at_rest: bool = True
    retry_error_ratio: float | None = 1.5
    lost_after: int = 2
    motion_information: float = 0.01
    keyframe_scale: str = "source"
    camera_height: float | None = None
    unit_outlier_ratio: float | None = 1.5
    unit_outlier_frames: int = 10
    scale_min_pixels: int = 100
    road_attitude_sigma_deg: float | None = 5.0
    map_stride: int = 8
    map_keyframes: int = 30

    def __post_init__(self) -> None:
        if self.keyframe_scale not in KEYFRAME_SCALES:
            raise ConfigError(f"tracking.keyframe_scale must be one of {', '.join(KEYFRAME_SCALES)}, "
                              f"got {self.keyframe_scale!r}")
        if not self.motion_information > 0:
            raise ConfigError(f"tracking.motion_information must be positive, got {self.motion_information}")
        if self.camera_height is not None and not self.camera_height > 0:
            raise ConfigError(f"tracking.camera_height must be positive (metres), got {self.camera_height}")
        if self.road_attitude_sigma_deg is not None and not self.road_attitude_sigma_deg > 0:
            raise ConfigError("tracking.road_attitude_sigma_deg must be positive (degrees) or null, got "
                              f"{self.road_attitude_sigma_deg}")
        if self.unit_outlier_ratio is not None and not self.unit_outlier_ratio > 1.0:
            raise ConfigError("tracking.unit_outlier_ratio must be above 1 (a factor either way) or null, got "
                              f"{self.unit_outlier_ratio}")
        if self.unit_outlier_frames < 0:
            raise ConfigError(f"tracking.unit_outlier_frames must be 0 or more, got {self.unit_outlier_frames}")
        if self.retry_error_ratio is not None and not self.retry_error_ratio > 1.0:
            raise ConfigError("tracking.retry_error_ratio must be above 1 (at or below it every frame whose error "
                              f"did not fall would be solved again) or null, got {self.retry_error_ratio}")


@dataclass(frozen=True)
class TrackedFrame:
    """Per-frame tracking result.

    Attributes:
        index, timestamp: as given to :meth:`Tracker.track`.
        T_world_cam: raw tracked pose (4x4, first frame = identity).
        is_keyframe: the frame became a keyframe.
        keyframe_index: frame index of the keyframe it was tracked against (itself for the first).
        dvo_ok: DVO against the keyframe succeeded (False: the pose is the motion-model guess).
        scale: for keyframes, the factor applied to the frame's input depth (trajectory units
            per input unit; metres per unit with ``camera_height``); None for other frames.
        in_view_fraction, photometric_error: of the DVO solve against the keyframe.
        dropped: the frame could not be read; its pose is the motion model's (``dvo_ok`` False).
        from_rest: DVO failed from the motion model's guess and was tracked from rest
            (``TrackingConfig.retry_at_rest``).
        unit_outlier: the frame was due to become a keyframe but its depth's unit disagreed with
            the keyframe's geometry (``TrackingConfig.unit_outlier_ratio``): it did not become one
            or, if ``is_keyframe``, it took the geometry's unit (``scale``).
    """

    index: int
    timestamp: float
    T_world_cam: np.ndarray
    is_keyframe: bool
    keyframe_index: int
    dvo_ok: bool
    scale: float | None
    in_view_fraction: float
    photometric_error: float
    dropped: bool = False
    from_rest: bool = False
    unit_outlier: bool = False


@dataclass
class _Keyframe:
    index: int
    T_world_cam: np.ndarray
    depth: np.ndarray  # scaled to trajectory units
    median_depth: float
    reference: DvoReference
    vouches: bool = True  # later frames' depth units may be checked against its geometry (unit_outlier_ratio)


class Tracker:
    """Feed frames in order with :meth:`track`; :meth:`finish` gives the final trajectory.

    Args:
        K: 3x3 intrinsics of the images passed to :meth:`track`.
        config: tracking settings.
        graph: pose graph fed with every measurement (None: no smoothing).
        point_map: bounded map that receives the points of keyframes older than the last
            ``config.map_keyframes`` (None: they are dropped).
        mapper: the local bundle adjustment (:class:`vo.mapping.LocalMapper`) that every new
            keyframe goes through: its refined pose and depth replace the tracked pose and the
            source's depth for the front end, the refined poses of the older keyframes replace
            theirs, and its relative pose goes to the graph (None: the front end alone).
        metric_depth: the depth source gives metres (ground truth, stereo): then no road attitude
            goes to the graph (``TrackingConfig.road_attitude_sigma_deg`` is for relative-unit
            depth).
        exact_depth: the depth is ground truth (:attr:`vo.depth.base.DepthMap.exact`): DVO takes
            it as exact (``dvo.depth_relative_error`` is not applied).
    """

    def __init__(self, K: np.ndarray, config: TrackingConfig = TrackingConfig(), graph: PoseGraph | None = None,
                 *, point_map: KeyframeMap | None = None, mapper: LocalMapper | None = None,
                 metric_depth: bool = False, exact_depth: bool = False):
        self.K = np.asarray(K, dtype=np.float64)
        self.config = config
        self.metric_depth = metric_depth
        self._dvo = dataclasses.replace(config.dvo, depth_relative_error=0.0) if exact_depth else config.dvo
        self.graph = graph
        self.point_map = point_map
        self.mapper = mapper
        self._keyframes: deque[_Keyframe] = deque(maxlen=1 + max(0, config.extra_keyframes))
        self._map: OrderedDict[int, tuple[np.ndarray, np.ndarray]] = OrderedDict()
        self._poses = PoseBuffer()
        self._prev: list[tuple[int, np.ndarray]] = []  # last two (index, T_world_cam)
        self._failures = 0
        self._unit_outliers = 0  # frames in a row whose depth's unit the check found off (unit_outlier_ratio)
        self._last_scale = 1.0
        self._road_world: np.ndarray | None = None
        self._last_information = np.eye(6)  # until the first DVO success
        self._last_error: float | None = None  # photometric error of the last tracked frame

    @property
    def poses(self) -> dict[int, np.ndarray]:
        """Raw tracked ``T_world_cam`` of every frame so far (a new dict: O(N), on demand)."""
        return self._poses.to_dict()

    def track(
        self,
        index: int,
        timestamp: float,
        gray: np.ndarray,
        depth: np.ndarray,
        *,
        colour: np.ndarray | None = None,
        depth_error: np.ndarray | None = None,
    ) -> TrackedFrame:
        """Track one frame.

        Args:
            index: frame index (increasing).
            timestamp: seconds.
            gray: (H, W) uint8 or float32 image 0..255.
            depth: (H, W) depth of this frame, metres or relative units, 0 / non-finite =
                invalid; only used if the frame becomes a keyframe.
            colour: optional (H, W, 3) uint8 RGB for the map points (else grey).
            depth_error: optional (H, W) relative error of ``depth`` per pixel, as the source
                estimates it (:attr:`vo.depth.base.DepthMap.relative_error`); DVO weighs the
                keyframe's pixels by it.
        """
        if not self._keyframes:
            return self._first_frame(index, timestamp, gray, depth, colour, depth_error)
        kf = self._keyframes[-1]
        T_pred = self._predict()
        guess = se3_inverse(T_pred) @ kf.T_world_cam
        result = kf.reference.track(gray, guess)
        from_rest = False
        if self.config.retry_at_rest and self._suspect(result):
            first = result
            result = self._retry_at_rest(index, gray, kf, result, guess)
            from_rest = result is not first
        ok = result.success
        if ok:
            self._last_error = result.photometric_error
        T_world_cur = kf.T_world_cam @ se3_inverse(result.T_cur_ref) if ok else T_pred
        self._add_to_graph(index, T_world_cur, kf, result)
        if ok:
            self._failures = 0
            self._track_extra(index, gray, T_world_cur)
        else:
            self._failures += 1
            logger.info("frame %d: DVO failed against keyframe %d, using the motion model", index, kf.index)
        if self.graph is not None:
            for held in self._keyframes:
                self.graph.keep(held.index)
            self.graph.update()
        new_kf = (ok and self._needs_keyframe(kf, result)) or self._failures >= self.config.lost_after
        unit = self._unit_outlier(index, depth, T_world_cur, kf) if new_kf and ok and kf.vouches else None
        if unit is not None:
            self._unit_outliers += 1
            n = self.config.unit_outlier_frames
            if self._unit_outliers > 2 * n:
                unit = None  # longer than the network's failures last: its unit has moved, take it
            elif result.in_view_fraction >= 0.5 * self.config.keyframe_min_in_view and self._unit_outliers <= n:
                new_kf = False  # tracking stays on the keyframe while it sees half of what keeps one
        scale = None
        if new_kf:
            if unit is None:
                self._unit_outliers = 0
            scale, T_world_cur = self._new_keyframe(index, gray, depth, colour, T_world_cur, kf, depth_error,
                                                    unit=unit, vouches=ok)
            self._failures = 0
        self._record(index, T_world_cur)
        return TrackedFrame(
            index=index, timestamp=float(timestamp), T_world_cam=T_world_cur, is_keyframe=new_kf,
            keyframe_index=kf.index, dvo_ok=ok, scale=scale,
            in_view_fraction=result.in_view_fraction, photometric_error=result.photometric_error,
            from_rest=from_rest, unit_outlier=unit is not None,
        )

    def skip(self, index: int, timestamp: float) -> TrackedFrame:
        """A frame that could not be read: it gets the motion model's pose (linked to the
        previous frame by a weak motion edge) so that the velocity model and the trajectory
        keep one pose per frame. Does not count towards ``lost_after`` (there is no image to
        restart from)."""
        if not self._keyframes:
            raise ValueError("the first frame cannot be skipped: there is no motion model yet")
        kf = self._keyframes[-1]
        T_world_cur = self._predict()
        if self.graph is not None:
            self.graph.add_pose(index, T_world_cur)
            self._add_motion_edge(index, T_world_cur)
            for held in self._keyframes:
                self.graph.keep(held.index)
            self.graph.update()
        self._record(index, T_world_cur)
        return TrackedFrame(
            index=index, timestamp=float(timestamp), T_world_cam=T_world_cur, is_keyframe=False,
            keyframe_index=kf.index, dvo_ok=False, scale=None, in_view_fraction=0.0,
            photometric_error=float("nan"), dropped=True,
        )

    def finish(self) -> dict[int, np.ndarray]:
        """Final ``T_world_cam`` per frame: batch-optimised by the graph, or the raw poses."""
        if self.graph is None:
            return self.poses
        return self.graph.optimize()

    def keyframe_points(
        self, poses: dict[int, np.ndarray] | None = None, *, last: int | None = None
    ) -> tuple[np.ndarray, np.ndarray]:
        """Points of the retained keyframes (the last ``config.map_keyframes``) in world
        coordinates and their colours.

        Args:
            poses: ``T_world_cam`` per frame index to place the keyframes with (e.g. the result
                of :meth:`finish`); the raw poses by default.
            last: only the ``last`` most recent keyframes (all retained ones by default).

        Returns:
            ((N, 3) float32 world points, (N, 3) uint8 RGB colours).
        """
        poses = self._poses if poses is None else poses
        items = list(self._map.items())
        if last is not None:
            items = items[-last:]
        pts = [_to_world(p, poses.get(i, self._poses[i])) for i, (p, _) in items]
        if not pts:
            return np.zeros((0, 3), np.float32), np.zeros((0, 3), np.uint8)
        return np.concatenate(pts), np.concatenate([c for _, (_, c) in items])

    def _first_frame(self, index: int, timestamp: float, gray: np.ndarray, depth: np.ndarray,
                     colour: np.ndarray | None, depth_error: np.ndarray | None) -> TrackedFrame:
        T = np.eye(4)
        if self.graph is not None:
            self.graph.add_pose(index, T)
            self.graph.update()
        scale = self._metric_scale(depth)
        if scale is None:
            scale = 1.0
        T = self._push_keyframe(index, gray, depth, colour, T, scale, depth_error, vouches=False)
        self._record(index, T)
        return TrackedFrame(
            index=index, timestamp=float(timestamp), T_world_cam=T, is_keyframe=True, keyframe_index=index,
            dvo_ok=True, scale=scale, in_view_fraction=1.0, photometric_error=0.0,
        )

    def _predict(self) -> np.ndarray:
        """Constant-velocity guess of the next ``T_world_cam``."""
        if len(self._prev) < 2:
            return self._prev[-1][1]
        (_, T_a), (_, T_b) = self._prev
        return T_b @ (se3_inverse(T_a) @ T_b)

    def _suspect(self, result: DvoResult) -> bool:
        """Whether the motion model's solve is retried: it failed, or (``retry_error_ratio``) its
        photometric error jumped against the previous tracked frame's."""
        if not result.success:
            return True
        ratio = self.config.retry_error_ratio
        return ratio is not None and self._last_error is not None and result.photometric_error > ratio * self._last_error

    def _retry_at_rest(self, index: int, gray: np.ndarray, kf: _Keyframe, first: DvoResult,
                       guess: np.ndarray) -> DvoResult:
        """DVO from the previous frame's pose and from the keyframe's (``retry_at_rest``): of
        these and ``first`` (the motion model's solve from ``guess``), the success with the lowest
        photometric error, or ``first`` if none succeeds. A guess already tried (the motion
        model's, or the other one: at rest the motion model's guess is the previous pose, and right
        after a keyframe the previous pose is the keyframe's) is not solved again."""
        tried = [guess]
        for T in (se3_inverse(self._prev[-1][1]) @ kf.T_world_cam, np.eye(4)):
            if not any(np.allclose(T, t) for t in tried):
                tried.append(T)
        solved = [r for r in (kf.reference.track(gray, T) for T in tried[1:]) if r.success]
        if first.success:
            solved.append(first)
        if not solved:
            return first
        best = min(solved, key=lambda r: r.photometric_error)
        if best is not first:
            logger.info("frame %d: tracked from rest (the motion model's solve %s)", index,
                        "failed" if not first.success else f"had {first.photometric_error:.1f} levels")
        return best

    def _carry_velocity(self, correction: np.ndarray) -> None:
        """Move the previous frame's pose in the motion model by the mapper's correction of the
        new keyframe (``T_refined T_tracked^-1``, in the world frame), so that the next guess
        keeps the tracked velocity. Without it the correction reads as one frame's motion, and
        is repeated at every frame after (an unseen world with the adjustment: a correction of
        four keyframe spacings sent DVO off track for the remaining 440 frames). Before the first
        frame is recorded there is no motion model to move."""
        if self._prev:
            prev_index, T_prev = self._prev[-1]
            self._prev[-1] = (prev_index, correction @ T_prev)

    def _record(self, index: int, T_world_cam: np.ndarray) -> None:
        # Chained products drift off SO(3) by rounding; the constant-velocity guess would amplify it.
        T_world_cam[:3, :3] = orthonormalize(T_world_cam[:3, :3])
        self._poses.append(index, T_world_cam)
        self._prev = [*self._prev[-1:], (index, T_world_cam)]

    def _add_to_graph(self, index: int, T_world_cur: np.ndarray, kf: _Keyframe, result: DvoResult) -> None:
        if self.graph is None:
            return
        self.graph.add_pose(index, T_world_cur)
        if result.success:
            self.graph.add_between(index, kf.index, result.T_cur_ref, result.information)
            self._last_information = result.information
        else:
            self._add_motion_edge(index, T_world_cur)

    def _add_motion_edge(self, index: int, T_world_cur: np.ndarray) -> None:
        """Link a frame DVO did not track to the previous one: the motion-model step, with a
        weak information of the measurements' units and no preferred direction."""
        prev_index, T_prev = self._prev[-1]
        info = block_diagonal_information(self._last_information) * self.config.motion_information
        self.graph.add_between(prev_index, index, se3_inverse(T_prev) @ T_world_cur, info)

    def _track_extra(self, index: int, gray: np.ndarray, T_world_cur: np.ndarray) -> None:
        if self.graph is None:
            return
        for kf in list(self._keyframes)[:-1]:
            level = min(self.config.extra_finest_level, kf.reference.num_levels - 1)
            result = kf.reference.track(gray, se3_inverse(T_world_cur) @ kf.T_world_cam, finest_level=level)
            if result.success:
                self.graph.add_between(index, kf.index, result.T_cur_ref, result.information)

    def _needs_keyframe(self, kf: _Keyframe, result: DvoResult) -> bool:
        cfg = self.config
        T = result.T_cur_ref
        return (
            result.in_view_fraction < cfg.keyframe_min_in_view
            or np.linalg.norm(T[:3, 3]) > cfg.keyframe_translation * kf.median_depth
            or rotation_angle_deg(T) > cfg.keyframe_rotation_deg
        )

    def _new_keyframe(self, index: int, gray: np.ndarray, depth: np.ndarray, colour: np.ndarray | None,
                      T_world_cur: np.ndarray, prev: _Keyframe,
                      depth_error: np.ndarray | None, *, unit: float | None = None,
                      vouches: bool = True) -> tuple[float, np.ndarray]:
        """The new keyframe's depth scale and its pose (refined by the mapper, if any). ``unit``:
        the factor the unit check found for a depth whose own unit is off (used for this keyframe
        only; the next one starts from the source's unit again). ``vouches``: whether later frames'
        units may be checked against it (not for a keyframe made at a pose DVO did not track)."""
        if unit is not None:
            source = self._last_scale
            T_world_cur = self._push_keyframe(index, gray, depth, colour, T_world_cur, unit, depth_error, vouches)
            self._last_scale = source
            return unit, T_world_cur
        scale = self._metric_scale(depth)
        if scale is None and self.config.keyframe_scale == "source":
            scale = self._last_scale
        if scale is None:
            scale = align_depth_scale(
                prev.depth, se3_inverse(T_world_cur) @ prev.T_world_cam, depth, self.K,
                min_pixels=self.config.scale_min_pixels,
            )
        if scale is None:
            logger.warning("keyframe %d: too little overlap to align the depth scale; reusing %.4g",
                           index, self._last_scale)
            scale = self._last_scale
        return scale, self._push_keyframe(index, gray, depth, colour, T_world_cur, scale, depth_error, vouches)

    def _unit_outlier(self, index: int, depth: np.ndarray, T_world_cur: np.ndarray, kf: _Keyframe) -> float | None:
        """The factor that aligns ``depth`` to keyframe ``kf``'s geometry where it is further than
        ``unit_outlier_ratio`` from the source's unit (``_last_scale``), else None. Only where the
        source's unit is the trajectory's: relative-unit depth, ``keyframe_scale="source"``, no
        camera height."""
        cfg = self.config
        if (cfg.unit_outlier_ratio is None or self.metric_depth or cfg.keyframe_scale != "source"
                or cfg.camera_height is not None):
            return None
        aligned = align_depth_scale(kf.depth, se3_inverse(T_world_cur) @ kf.T_world_cam, depth, self.K,
                                    stride=_UNIT_CHECK_STRIDE, min_pixels=cfg.scale_min_pixels)
        if aligned is None or abs(np.log(aligned / self._last_scale)) <= np.log(cfg.unit_outlier_ratio):
            return None
        logger.info("frame %d: its depth is %.2fx keyframe %d's geometry's unit", index, self._last_scale / aligned,
                    kf.index)
        return aligned

    def _metric_scale(self, depth: np.ndarray) -> float | None:
        if self.config.camera_height is None:
            return None
        plane = ground_plane_height(np.asarray(depth, dtype=np.float64), self.K)
        if plane is None:
            logger.info("no ground plane found; aligning the keyframe scale instead")
            return None
        return self.config.camera_height / plane.height

    def _push_keyframe(self, index: int, gray: np.ndarray, depth: np.ndarray, colour: np.ndarray | None,
                       T_world_cam: np.ndarray, scale: float, depth_error: np.ndarray | None,
                       vouches: bool = True) -> np.ndarray:
        """Make the frame a keyframe (through the mapper, if any); returns its pose."""
        d = np.asarray(depth, dtype=np.float32)
        d = np.where(np.isfinite(d) & (d > 0), d * np.float32(scale), 0.0).astype(np.float32)
        if self.mapper is not None:
            T_world_cam, d = self._map_keyframe(index, gray, d, T_world_cam)
        self._add_road_attitude(index, d, T_world_cam)
        valid = d > 0
        median = float(np.median(d[valid])) if np.any(valid) else 1.0
        self._keyframes.append(_Keyframe(
            index=index, T_world_cam=T_world_cam, depth=d, median_depth=median,
            reference=DvoReference(gray, d, self.K, self._dvo, depth_error=depth_error), vouches=vouches,
        ))
        self._map[index] = self._subsample_points(gray, d, colour)
        while len(self._map) > max(1, self.config.map_keyframes):
            old, (p, c) = self._map.popitem(last=False)
            if self.point_map is not None:
                T = self.graph.estimate(old) if self.graph is not None else self._poses[old]
                self.point_map.add(_to_world(p, T), c)
        self._last_scale = scale
        return T_world_cam

    def _add_road_attitude(self, index: int, depth: np.ndarray, T_world_cam: np.ndarray) -> None:
        """The keyframe's road normal as an attitude measurement in the graph
        (``road_attitude_sigma_deg``, relative-unit depth); the first one found sets its direction
        in the world."""
        sigma = self.config.road_attitude_sigma_deg
        if self.graph is None or sigma is None or self.metric_depth:
            return
        plane = ground_plane_height(np.asarray(depth, dtype=np.float64), self.K, stride=_ROAD_STRIDE,
                                    iterations=_ROAD_HYPOTHESES)
        if plane is None:
            return
        if self._road_world is None:
            self._road_world = T_world_cam[:3, :3] @ plane.normal
        self.graph.add_attitude(index, plane.normal, self._road_world, np.radians(sigma))

    def _map_keyframe(self, index: int, gray: np.ndarray, depth: np.ndarray,
                      T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run the bundle adjustment with the new keyframe; take its poses and refined depth."""
        update = self.mapper.add_keyframe(index, gray, depth, T_world_cam)
        for held in self._keyframes:
            if held.index in update.poses:
                held.T_world_cam = update.poses[held.index]
        if self.graph is not None and update.relative is not None:
            anchor, new, T_anchor_new, information = update.relative
            if anchor != new:
                self.graph.add_between(anchor, new, T_anchor_new, information)
        refined = update.depth if update.depth is not None else depth
        T_refined = update.poses.get(index, T_world_cam)
        self._carry_velocity(T_refined @ se3_inverse(T_world_cam))
        return T_refined, refined

    def _subsample_points(self, gray: np.ndarray, depth: np.ndarray,
                          colour: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        s = self.config.map_stride
        d = depth[::s, ::s]
        pts = unproject(d, strided_intrinsics(self.K, s)).reshape(-1, 3)
        valid = d.ravel() > 0
        if colour is not None:
            cols = np.asarray(colour)[::s, ::s].reshape(-1, 3)
        else:
            g = np.clip(np.asarray(gray)[::s, ::s], 0, 255).astype(np.uint8).ravel()
            cols = np.repeat(g[:, None], 3, axis=1)
        return pts[valid].astype(np.float32), cols[valid].astype(np.uint8)


def _to_world(points_cam: np.ndarray, T_world_cam: np.ndarray) -> np.ndarray:
    """(N, 3) float32 camera points placed with a 4x4 pose."""
    return points_cam @ T_world_cam[:3, :3].T.astype(np.float32) + T_world_cam[:3, 3].astype(np.float32)
