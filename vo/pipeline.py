"""The run-time pipeline: frame source -> depth -> tracking -> pose graph, with per-stage timings.

Frames are streamed (one in memory at a time); what is kept per frame is one row of a
:class:`FrameLog` (a pose, its ground truth and a few numbers in growing numpy arrays), and the
keyframe map is capped, so memory does not grow with the sequence length beyond those.

A run never loses its work. Ctrl-C stops cleanly between frames (a second one at once): the
frames tracked so far are optimised and returned with ``interrupted=True``. An exception in any
stage stops the run the same way, with :attr:`RunResult.failure` naming the stage, the frame and
the error. A frame the source cannot read is skipped (it gets the motion model's pose and is
flagged as dropped); more than ``max_dropped_frames`` of them in a row stop the run.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import shutil
import time
import traceback
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import cv2
import numpy as np
from tqdm import tqdm

from vo.config import config_to_dict, environment, git_revision
from vo.data.frame import Frame, UnreadableFrame, resize_frame
from vo.data.images import to_gray
from vo.data.kitti import KittiOdometrySequence
from vo.data.video import VideoSequence
from vo.depth import depth_requirements, make_depth_source
from vo.depth.base import DepthMap, DepthSource
from vo.errors import ConfigError, DataError
from vo.eval import TrajectoryEvaluation, evaluate_trajectory
from vo.geometry import resize_intrinsics, se3_inverse
from vo.graph import PoseGraph
from vo.keyframe_map import KeyframeMap
from vo.mapping import LocalMapper, RetiredKeyframe
from vo.outputs import StagedOutputDir, write_json, write_map_ply, write_trajectories
from vo.pose_buffer import PoseBuffer
from vo.prefetch import OneAhead
from vo.run_config import RunConfig
from vo.stop_flag import StopFlag
from vo.tracking import TrackedFrame, Tracker
from vo.trajectory_io import Trajectory

log = logging.getLogger(__name__)

STAGES = ("read", "depth", "wait", "tracking", "mapping", "graph", "graph_final", "viz", "output")


class FrameSource(Protocol):
    """What the pipeline reads: KITTI sequences, synthetic sequences and videos all fit."""

    native_size: tuple[int, int]
    gt: Trajectory | None

    def __len__(self) -> int: ...

    def __iter__(self) -> Iterator[Frame]: ...

    def stream(self) -> Iterator[Frame | UnreadableFrame]:
        """Frames in order, an unreadable one as an :class:`UnreadableFrame` instead of an error."""
        ...


class FrameObserver(Protocol):
    """Receives every tracked frame (the Rerun viewer implements it)."""

    def log_ground_truth(self, positions_xyz: np.ndarray) -> None: ...

    def log_frame(self, tracked: TrackedFrame, image: np.ndarray, depth: np.ndarray, fps: float) -> None: ...

    def wants_map(self, is_keyframe: bool) -> bool: ...

    def log_map(self, points_xyz: np.ndarray, colors: np.ndarray) -> None: ...

    def log_window_points(self, points_xyz: np.ndarray) -> None: ...

    def log_final(self, positions_xyz: np.ndarray) -> None: ...


class StageTimer:
    """Wall-clock seconds per stage; time in a nested stage is charged to it, not to the outer one."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = dict.fromkeys(STAGES, 0.0)
        self._nested: list[float] = []
        self.failed_stage: str | None = None  # the innermost stage an exception left

    @contextlib.contextmanager
    def __call__(self, stage: str) -> Iterator[None]:
        start = time.perf_counter()
        self._nested.append(0.0)
        try:
            yield
        except Exception:
            self.failed_stage = self.failed_stage or stage
            raise
        finally:
            elapsed = time.perf_counter() - start
            inner = self._nested.pop()
            self.seconds[stage] = self.seconds.get(stage, 0.0) + elapsed - inner
            if self._nested:
                self._nested[-1] += elapsed


class _TimedGraph:
    """A :class:`PoseGraph` whose method calls are charged to the ``graph`` stage (the online
    part, per frame), except the final batch :meth:`PoseGraph.optimize`: ``graph_final``."""

    def __init__(self, graph: PoseGraph, timer: StageTimer) -> None:
        self._graph = graph
        self._timer = timer

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._graph, name)
        if not callable(attr):
            return attr

        stage = "graph_final" if name == "optimize" else "graph"

        def timed(*args: Any, **kwargs: Any) -> Any:
            with self._timer(stage):
                return attr(*args, **kwargs)

        return timed


class _TimedMapper:
    """A :class:`LocalMapper` whose bundle adjustments are charged to the ``mapping`` stage."""

    def __init__(self, mapper: LocalMapper, timer: StageTimer) -> None:
        self._mapper = mapper
        self._timer = timer

    def add_keyframe(self, *args: Any, **kwargs: Any) -> Any:
        with self._timer("mapping"):
            return self._mapper.add_keyframe(*args, **kwargs)


_FRAME_DTYPE = np.dtype([
    ("index", np.int64), ("timestamp", np.float64), ("keyframe", np.bool_), ("dvo_ok", np.bool_),
    ("scale", np.float64), ("in_view", np.float64), ("photometric_error", np.float64), ("dropped", np.bool_),
    ("from_rest", np.bool_), ("unit_outlier", np.bool_),
])


class FrameLog:
    """What a run keeps per frame, as growing numpy arrays (no per-frame Python objects).

    Columns (``log.column(name)``, each (N,)): ``index`` int64, ``timestamp`` float64 seconds,
    ``keyframe`` and ``dvo_ok`` bool, ``scale`` float64 (NaN for non-keyframes), ``in_view`` and
    ``photometric_error`` float64, ``dropped``, ``from_rest`` and ``unit_outlier`` bool (see :class:`vo.tracking.TrackedFrame`). ``raw`` holds the
    tracked (unsmoothed) ``T_world_cam`` per frame, ``gt`` the ground truth (None once a frame
    without it was appended); ``num_keyframes`` counts the keyframes.
    """

    def __init__(self, capacity: int = 256) -> None:
        self._rows = np.zeros(max(1, capacity), _FRAME_DTYPE)
        self._n = 0
        self.num_keyframes = 0
        self.raw = PoseBuffer(capacity)
        self.gt: PoseBuffer | None = PoseBuffer(capacity)

    def __len__(self) -> int:
        return self._n

    def append(self, tracked: TrackedFrame, T_world_cam_gt: np.ndarray | None) -> None:
        """One processed frame (in order) and its ground-truth pose, if known."""
        if self._n == len(self._rows):
            self._rows = np.concatenate([self._rows, np.zeros_like(self._rows)])
        self._rows[self._n] = (
            tracked.index, tracked.timestamp, tracked.is_keyframe, tracked.dvo_ok,
            np.nan if tracked.scale is None else tracked.scale, tracked.in_view_fraction, tracked.photometric_error,
            tracked.dropped, tracked.from_rest, tracked.unit_outlier,
        )
        self._n += 1
        self.num_keyframes += bool(tracked.is_keyframe)
        self.raw.append(tracked.index, tracked.T_world_cam)
        if self.gt is not None:
            if T_world_cam_gt is None:
                self.gt = None
            else:
                self.gt.append(tracked.index, T_world_cam_gt)

    def column(self, name: str) -> np.ndarray:
        """(N,) values of column ``name`` (a copy)."""
        return self._rows[name][: self._n].copy()

    def records(self) -> list[dict[str, Any]]:
        """One dict per frame in the ``run.json`` "frames" layout (``scale`` None off keyframes)."""
        rows = self._rows[: self._n]
        return [
            {"index": int(r["index"]), "timestamp": float(r["timestamp"]), "keyframe": bool(r["keyframe"]),
             "dvo_ok": bool(r["dvo_ok"]), "scale": None if np.isnan(r["scale"]) else float(r["scale"]),
             "in_view": float(r["in_view"]), "photometric_error": float(r["photometric_error"]),
             "dropped": bool(r["dropped"]), "from_rest": bool(r["from_rest"]), "unit_outlier": bool(r["unit_outlier"])}
            for r in rows
        ]


@dataclass(frozen=True)
class RunFailure:
    """Why a run stopped before the end of its source (what was tracked is still returned).

    Attributes:
        stage: the stage that raised (``read``, ``depth``, ``tracking``, ``graph``, ``viz``, ...).
        frame: index of the frame being processed, or None.
        error: ``"ExceptionType: message"``, one line.
        traceback: the full traceback, for run.json (not printed).
    """

    stage: str
    frame: int | None
    error: str
    traceback: str = ""

    def message(self) -> str:
        """One line for the user."""
        where = f" at frame {self.frame}" if self.frame is not None else ""
        return f"the {self.stage} stage failed{where}: {self.error}"

    def to_dict(self) -> dict[str, Any]:
        return {"stage": self.stage, "frame": self.frame, "error": self.error, "traceback": self.traceback}


@dataclass(frozen=True)
class RunResult:
    """What a run produced.

    Attributes:
        frames: the per-frame record of every processed frame, in order.
        est: final (smoothed) trajectory, first pose the identity.
        raw: the tracking result before the final pose-graph optimisation, same frames.
        gt: ground truth of the same frames re-expressed so its first pose is the identity, or None.
        timings_s: seconds per stage (``read``, ``depth``, ``tracking``, ``graph`` (online iSAM2
            steps), ``graph_final`` (the final batch optimisation), ``viz``) and ``total``.
        fps: processed frames per second over the whole loop.
        interrupted: the run was stopped by Ctrl-C or SIGTERM (``stopped_by`` says which).
        working_size: (width, height) tracking ran at.
        K: intrinsics at the working size.
        depth_metric: whether the depth source gave metres.
        map: the keyframe map, or None when disabled: the last ``tracking.map_keyframes``
            keyframes placed with the final poses, older ones with the graph's online estimate
            when they left the tracker's store (voxel-downsampled and capped either way).
        failure: why the run stopped early (an exception in a stage, too many unreadable
            frames), or None.
        dropped_frames: indices of the frames that could not be read (skipped).
        graph_stats: the pose graph's fallbacks (:class:`vo.graph.GraphStats`), or None without a graph.
        mapping_stats: the bundle adjustment's timings and sizes (:meth:`vo.mapping.LocalMapper.summary`),
            or None when it is off.
    """

    frames: FrameLog
    est: Trajectory
    raw: Trajectory
    gt: Trajectory | None
    timings_s: dict[str, float]
    fps: float
    interrupted: bool
    working_size: tuple[int, int]
    K: np.ndarray
    depth_metric: bool | None
    map: KeyframeMap | None
    failure: RunFailure | None = None
    dropped_frames: tuple[int, ...] = ()
    graph_stats: dict[str, Any] | None = None
    mapping_stats: dict[str, Any] | None = None
    stopped_by: str | None = None


def _trajectory(poses: np.ndarray, frames: FrameLog) -> Trajectory:
    """(N, 4, 4) poses of ``frames`` re-expressed relative to the first one (``T_world_cam[0] = I``)."""
    T = se3_inverse(poses[0])[None] @ poses
    return Trajectory(T, frames.column("timestamp"), frames.column("index"))


def run_pipeline(
    source: FrameSource,
    depth_source: DepthSource,
    config: RunConfig,
    *,
    observer: FrameObserver | None = None,
    progress: bool = True,
    on_retire: Callable[[RetiredKeyframe], None] | None = None,
) -> RunResult:
    """Track every frame of ``source`` (at most ``config.max_frames``) and optimise the pose graph.

    Frames are resized to ``config.working_size(source.native_size)`` (intrinsics follow); the
    depth source sees the working-size frame, or the native one with ``depth.native_resolution``.
    A failure mid-run ends the loop and is returned in :attr:`RunResult.failure` with everything
    tracked until then (see the module docstring). ``on_retire`` receives each keyframe leaving
    the bundle adjustment's window (:class:`vo.mapping.RetiredKeyframe`; measurement tools).

    Raises:
        DataError: the source gave no frame that could be tracked.
    """
    timer = StageTimer()
    size = config.working_size(source.native_size)
    limit = config.max_frames or None
    total = len(source) if limit is None else min(limit, len(source)) if len(source) else limit
    loop = _Loop(source, depth_source, config, timer, observer, size, on_retire)
    bar = tqdm(total=total or None, unit="frame", disable=not progress, dynamic_ncols=True)
    start = time.perf_counter()
    frames_iter = source.stream()
    reader = OneAhead(lambda: loop.prepare(frames_iter), enabled=config.depth.prefetch)
    with StopFlag("frame").installed() as flag, bar, reader:
        try:
            while limit is None or (taken := len(loop.frames) + loop.skipped_before_start) < limit:
                if flag.stop:
                    loop.interrupted = True
                    break
                with timer("wait") if config.depth.prefetch else contextlib.nullcontext():
                    prepared = reader.take(ahead=limit is None or taken + 1 < limit)
                if prepared.frame is None or not loop.step(prepared, start):
                    break
                bar.update(1)
                if len(loop.frames) % 10 == 0:
                    bar.set_postfix(fps=f"{loop.fps(start):.1f}", kf=loop.frames.num_keyframes)
        except KeyboardInterrupt:
            loop.interrupted = True
            flag.signal = flag.signal or "SIGINT"
            log.warning("Ctrl-C again: stopping now, writing what was tracked")
        except Exception as exc:  # any stage: the run stops, and what was tracked is kept
            loop.fail(timer.failed_stage or "pipeline", exc)
    loop_s = time.perf_counter() - start
    result = loop.finish(start, loop_s)
    return dataclasses.replace(result, stopped_by=flag.signal) if loop.interrupted else result


@dataclass
class _Prepared:
    """One frame read, resized and with its depth (:meth:`_Loop.prepare`), or the error that
    stopped it; ``frame`` None: the source has no more frames."""

    frame: Frame | UnreadableFrame | None
    work: Frame | None = None
    gray: np.ndarray | None = None
    depth: DepthMap | None = None
    seconds: dict[str, float] = dataclasses.field(default_factory=dict)
    error: Exception | None = None
    failed_stage: str | None = None


class _Loop:
    """The per-frame state of :func:`run_pipeline` (one object so that a failure anywhere can
    still hand over everything tracked so far)."""

    def __init__(self, source: FrameSource, depth_source: DepthSource, config: RunConfig, timer: StageTimer,
                 observer: FrameObserver | None, size: tuple[int, int],
                 on_retire: Callable[[RetiredKeyframe], None] | None = None) -> None:
        self.source, self.depth_source, self.config, self.timer = source, depth_source, config, timer
        self.observer, self.size, self.on_retire = observer, size, on_retire
        self.frames = FrameLog()
        self.tracker: Tracker | None = None
        self.graph: PoseGraph | None = None
        self.mapper: LocalMapper | None = None
        self.kmap: KeyframeMap | None = None
        self.final_map: KeyframeMap | None = None
        self.K_work: np.ndarray | None = None
        self.depth_metric: bool | None = None
        self.interrupted = False
        self.failure: RunFailure | None = None
        self.dropped: list[int] = []
        self.dropped_in_row = 0
        self.skipped_before_start = 0
        self.current: int | None = None

    def fps(self, start: float) -> float:
        return len(self.frames) / max(time.perf_counter() - start, 1e-9)

    def fail(self, stage: str, exc: BaseException) -> None:
        error = f"{type(exc).__name__}: {exc}".strip().splitlines()[0]
        self.failure = RunFailure(stage=stage, frame=self.current, error=error,
                                  traceback="".join(traceback.format_exception(exc)))
        log.error("%s; writing what was tracked", self.failure.message())

    def prepare(self, frames: Iterator[Frame | UnreadableFrame]) -> _Prepared:
        """Read the next frame, resize it and predict its depth (with ``depth.prefetch`` in the
        worker thread: it touches no state of the loop but the source and the depth source).
        Never raises: an error comes back with its stage and frame for :meth:`step` to raise."""
        timer = StageTimer()
        frame: Frame | UnreadableFrame | None = None
        try:
            with timer("read"):
                frame = next(frames, None)
            if frame is None or isinstance(frame, UnreadableFrame):
                return _Prepared(frame, seconds=timer.seconds)
            with timer("read"):
                work = resize_frame(frame, self.size)
                gray = to_gray(work.image)
            with timer("depth"):
                source_frame = frame if self.config.depth.native_resolution else work
                depth = self.depth_source.predict(source_frame).resized(self.size)
        except Exception as exc:
            return _Prepared(frame, seconds=timer.seconds, error=exc, failed_stage=timer.failed_stage)
        return _Prepared(frame, work, gray, depth, seconds=timer.seconds)

    def step(self, prepared: _Prepared, start: float) -> bool:
        """Process one prepared frame; False stops the run (too many unreadable frames in a row)."""
        frame, timer = prepared.frame, self.timer
        for stage, seconds in prepared.seconds.items():
            timer.seconds[stage] += seconds
        if frame is not None:
            self.current = frame.index
        if prepared.error is not None:
            timer.failed_stage = prepared.failed_stage
            raise prepared.error
        if isinstance(frame, UnreadableFrame):
            return self._drop(frame)
        self.dropped_in_row = 0
        work, gray, depth = prepared.work, prepared.gray, prepared.depth
        tracker = self.tracker or self._start(work, depth.depth, depth.metric, depth.exact)
        with timer("tracking"):
            tracked = tracker.track(work.index, work.timestamp, gray, depth.depth,
                                    colour=work.image if work.image.ndim == 3 else None,
                                    depth_error=depth.relative_error)
        self.frames.append(tracked, frame.T_world_cam_gt)
        observer = self.observer
        if observer is not None:
            with timer("viz"):
                if self.kmap is not None and tracked.is_keyframe:
                    self.kmap.add(*tracker.keyframe_points(last=1))
                observer.log_frame(tracked, work.image, depth.depth, self.fps(start))
                if self.kmap is not None and observer.wants_map(tracked.is_keyframe):
                    observer.log_map(*self.kmap.points())
                if self.mapper is not None and tracked.is_keyframe:
                    observer.log_window_points(self.mapper.points_world())
        return True

    def _drop(self, frame: UnreadableFrame) -> bool:
        self.dropped_in_row += 1
        if self.dropped_in_row > self.config.max_dropped_frames:
            self.failure = RunFailure(stage="read", frame=frame.index, error=(
                f"DataError: {self.dropped_in_row} unreadable frames in a row (max_dropped_frames="
                f"{self.config.max_dropped_frames}); the last: {frame.error}"))
            log.error("%s; writing what was tracked", self.failure.message())
            return False
        log.warning("%s: frame %d skipped (dropped)", frame.error, frame.index)
        self.dropped.append(frame.index)
        if self.tracker is None:
            self.skipped_before_start += 1
            return True
        with self.timer("tracking"):
            tracked = self.tracker.skip(frame.index, frame.timestamp)
        self.frames.append(tracked, frame.T_world_cam_gt)
        return True

    def _start(self, work: Frame, depth: np.ndarray, metric: bool, exact: bool) -> Tracker:
        config = self.config
        self.K_work = work.K
        self.graph = PoseGraph(config.graph) if config.graph.enabled else None
        self.depth_metric = metric
        voxel = _map_voxel_size(config, depth)
        if config.map.enabled:
            self.final_map = KeyframeMap(voxel_size=voxel, max_points=config.map.max_points)
        self.mapper = (LocalMapper(work.K, config.ba, metric=metric, on_retire=self.on_retire)
                       if config.ba.enabled else None)
        self.tracker = Tracker(work.K, config.tracking,
                               None if self.graph is None else _TimedGraph(self.graph, self.timer),
                               point_map=self.final_map,
                               mapper=None if self.mapper is None else _TimedMapper(self.mapper, self.timer),
                               metric_depth=metric, exact_depth=exact)
        if config.map.enabled and self.observer is not None:
            self.kmap = KeyframeMap(voxel_size=voxel, max_points=config.map.max_points)
        if self.observer is not None and self.source.gt is not None:
            _log_gt(self.observer, self.source.gt, config.max_frames or None)
        return self.tracker

    def finish(self, start: float, loop_s: float) -> RunResult:
        """The final trajectory of what was tracked (batch solve; raw poses if even that fails)."""
        tracker, frames, timer = self.tracker, self.frames, self.timer
        if tracker is None or not len(frames):
            reason = f": {self.failure.message()}" if self.failure is not None else ""
            raise DataError(f"the source yielded no frame that could be tracked{reason}")
        with timer("graph_final"):
            try:
                final = tracker.finish()
            except Exception as exc:  # keep the raw poses rather than lose the run
                final = tracker.poses
                if self.failure is None:
                    self.fail("graph_final", exc)
        if self.final_map is not None:
            try:
                self.final_map.add(*tracker.keyframe_points(final))
            except Exception as exc:  # the map is a by-product: the trajectory is still written
                self.final_map = None
                if self.failure is None:
                    self.fail("output", exc)
        raw_poses = frames.raw.poses
        est = _trajectory(np.stack([final.get(int(i), raw_poses[n]) for n, i in enumerate(frames.raw.indices)]), frames)
        raw = _trajectory(raw_poses, frames)
        gt = None if frames.gt is None else _trajectory(frames.gt.poses, frames)
        if self.observer is not None:
            with timer("viz"):
                self.observer.log_final(est.positions_xyz)
        timings = dict(timer.seconds)
        timings["total"] = time.perf_counter() - start
        return RunResult(
            frames=frames, est=est, raw=raw, gt=gt, timings_s=timings, fps=len(frames) / max(loop_s, 1e-9),
            interrupted=self.interrupted, working_size=self.size, K=self.K_work, depth_metric=self.depth_metric,
            map=self.final_map, failure=self.failure, dropped_frames=tuple(self.dropped),
            graph_stats=None if self.graph is None else self.graph.stats.to_dict(),
            mapping_stats=None if self.mapper is None else self.mapper.summary(),
        )


def _map_voxel_size(config: RunConfig, first_depth: np.ndarray) -> float:
    """``map.voxel_size``, or 1% of the first frame's median depth (the trajectory's unit)."""
    if config.map.voxel_size > 0:
        return config.map.voxel_size
    valid = first_depth[first_depth > 0]
    return 0.01 * float(np.median(valid)) if valid.size else 0.01


def _log_gt(observer: FrameObserver, gt: Trajectory, limit: int | None) -> None:
    T = gt.T_world_cam[: limit or len(gt)]
    T = se3_inverse(T[0])[None] @ T
    observer.log_ground_truth(T[:, :3, 3])


@dataclass(frozen=True)
class RunRequest:
    """Which frames to run on and where the results go (the command line, parsed).

    Attributes:
        dataset: ``kitti``, ``synthetic`` or ``video``.
        seq: sequence id (``kitti``, ``synthetic``).
        root: KITTI odometry root; for ``synthetic`` the cache root (None: the default cache).
        camera: KITTI camera 0..3.
        video: a video file or an image folder (``video``).
        calib: its ``fx fy cx cy`` file (``video``).
        out: the run folder.
        rerun_file: where ``rerun.mode=save`` writes (None: ``OUT/NN.rrd`` or ``rerun.path``).
        synthetic_frames: length of a synthetic sequence rendered on first use.
        progress: show a progress bar.
    """

    dataset: str
    out: Path
    seq: str | None = None
    root: Path | None = None
    camera: int = 2
    video: Path | None = None
    calib: Path | None = None
    rerun_file: Path | None = None
    synthetic_frames: int = 200
    progress: bool = True


@dataclass(frozen=True)
class RunSummary:
    """A finished run: where its files are, what it computed, and the evaluation (or None)."""

    out: Path
    name: str
    result: RunResult
    evaluation: TrajectoryEvaluation | None
    run_info: dict[str, Any]


DATASETS = ("kitti", "synthetic", "video")


def resolve_depth_spec(dataset: str, spec: str) -> str:
    """``auto`` becomes ``gt`` on synthetic sequences (they have exact depth) and ``model`` elsewhere."""
    if spec != "auto":
        return spec
    return "gt" if dataset == "synthetic" else "model"


def open_frame_source(request: RunRequest, depth_spec: str, config: RunConfig) -> tuple[FrameSource, str]:
    """The frame source of ``request`` and the run's name (``NN`` or the video's stem).

    ``depth_spec`` (a resolved ``depth.source``) says whether ground-truth depth or the stereo
    partner must be read; nothing is loaded for it, so bad input fails here before a model is.
    Synthetic sequences are rendered on first use into the cache (``request.synthetic_frames``
    frames at the configured working size) and read back like KITTI.
    """
    if request.dataset not in DATASETS:
        raise ConfigError(f"unknown dataset {request.dataset!r}: use {', '.join(DATASETS)}")
    needs_gt_depth, needs_stereo = depth_requirements(depth_spec)
    if request.dataset == "video":
        if request.video is None or request.calib is None:
            raise ConfigError("--video needs --calib FILE (one line 'fx fy cx cy')")
        if needs_gt_depth or needs_stereo:
            raise ConfigError(f"--depth {depth_spec} needs ground truth or a stereo pair; a video has "
                              "neither (use --depth model or --depth PATH.onnx)")
        source = VideoSequence(request.video, request.calib)
        return source, request.video.stem
    if request.seq is None:
        raise ConfigError("--seq is required (e.g. --seq 09)")
    root = request.root
    if request.dataset == "synthetic":
        from vo.data.synth import default_cache_dir, ensure_sequence

        root = root or default_cache_dir()
        log.info("synthetic sequence %s in %s (rendered on first use)", request.seq, root)
        ensure_sequence(root, request.seq, frames=request.synthetic_frames, width=config.width,
                        height=config.height, progress=request.progress)
    elif root is None:
        raise ConfigError("no KITTI root: pass --root DIR or set $KITTI_ROOT (the folder holding sequences/ and poses/)")
    source = KittiOdometrySequence(root, request.seq, camera=request.camera,
                                   with_right=needs_stereo, with_depth=needs_gt_depth)
    return source, source.seq


def run_to_folder(request: RunRequest, config: RunConfig) -> RunSummary:
    """Open everything (any bad input fails here, before a model is loaded and before ``out`` is
    touched), run, evaluate, write.

    The files are staged in a hidden sibling of ``out`` and moved in at the end. A run stopped
    by Ctrl-C or by a failure mid-run is written the same way (``run.json`` says which); only
    an error before the first frame, or one while writing, leaves ``out`` as it was.
    """
    spec = resolve_depth_spec(request.dataset, config.depth.source)
    if config.threads:
        cv2.setNumThreads(config.threads)
    source, name = open_frame_source(request, spec, config)
    depth_source = make_depth_source(spec, threads=config.threads, stereo=config.depth.stereo,
                                     mirror_confidence=config.depth.mirror_confidence)
    with StagedOutputDir(request.out) as staged:
        viewer = None
        rrd_name = f"{name}.rrd"
        if config.rerun.mode != "off":
            from vo.viz import RerunViewer

            size = config.working_size(source.native_size)
            K = resize_intrinsics(source.K, source.native_size, size)
            viewer = RerunViewer(config.rerun, K=K, size=size, rrd_path=staged.file(rrd_name),
                                 recording_name=f"{request.dataset} {name}")
        try:
            result = run_pipeline(source, depth_source, config, observer=viewer, progress=request.progress)
        finally:
            if viewer is not None:
                viewer.close()
        output_start = time.perf_counter()
        evaluation, evaluation_error = _evaluate(result)
        try:
            write_trajectories(staged.path, name, result.est, result.raw, result.gt)
            if result.map is not None and len(result.map):
                write_map_ply(staged.file("map.ply"), result.map.point_cloud())
            if evaluation is not None:
                write_json(staged.file("eval.json"), evaluation.to_dict())
            timings = dict(result.timings_s)
            timings["output"] = time.perf_counter() - output_start
            info = _run_info(request, name, spec, config, result, timings, evaluation, evaluation_error)
            write_json(staged.file("run.json"), info)
            out = staged.commit()
        except OSError as exc:
            raise DataError(f"{request.out}: could not write the run's files ({exc.strerror or exc}); "
                            f"{request.out} is as it was") from exc
    if config.rerun.mode == "save":
        _place_rrd(out / rrd_name, request.rerun_file or (Path(config.rerun.path) if config.rerun.path else None))
    return RunSummary(out=out, name=name, result=result, evaluation=evaluation, run_info=info)


def _evaluate(result: RunResult) -> tuple[TrajectoryEvaluation | None, str | None]:
    """The evaluation against ground truth (None without it), or the error that prevented it
    (a degenerate trajectory, e.g. one that never moved, cannot be aligned); never raises."""
    if result.gt is None or len(result.frames) < 3:
        return None, None
    try:
        return evaluate_trajectory(result.gt, result.est), None
    except Exception as exc:  # the trajectory is still written
        log.warning("evaluation failed: %s: %s", type(exc).__name__, exc)
        return None, f"{type(exc).__name__}: {exc}"


def _place_rrd(written: Path, target: Path | None) -> None:
    if target is None or target.resolve() == written.resolve():
        return
    target.parent.mkdir(parents=True, exist_ok=True)
    shutil.move(written, target)


def peak_rss_mb() -> float | None:
    """This process's peak resident memory in MB since it started the program (Linux ``VmHWM``:
    unlike ``getrusage``'s ``ru_maxrss``, it does not inherit the parent's size at fork); None
    where /proc is not there."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _run_info(request: RunRequest, name: str, spec: str, config: RunConfig, result: RunResult,
              timings: dict[str, float], evaluation: TrajectoryEvaluation | None,
              evaluation_error: str | None) -> dict[str, Any]:
    """The ``run.json`` document (contract "Run outputs")."""
    dvo_ok = result.frames.column("dvo_ok")
    return {
        "sequence": name,
        "dataset": request.dataset,
        "camera": request.camera if request.dataset != "video" else None,
        "depth": spec,
        "depth_metric": result.depth_metric,
        "working_size": list(result.working_size),
        "K": result.K.tolist(),
        "config": config_to_dict(config),
        "git_revision": git_revision(),
        "environment": environment(),
        "timings_s": timings,
        "fps": result.fps,
        "peak_rss_mb": peak_rss_mb(),
        "num_frames": len(result.frames),
        "num_keyframes": result.frames.num_keyframes,
        "frames": result.frames.records(),
        "num_failed_frames": int((~dvo_ok).sum()),
        "num_tracked_from_rest": int(result.frames.column("from_rest").sum()),
        "num_unit_outliers": int(result.frames.column("unit_outlier").sum()),
        "dropped_frames": list(result.dropped_frames),
        "interrupted": result.interrupted,
        "stopped_by": result.stopped_by,
        "failure": None if result.failure is None else result.failure.to_dict(),
        "graph": result.graph_stats,
        "mapping": result.mapping_stats,
        "evaluation": None if evaluation is None else evaluation.to_dict(),
        "evaluation_error": evaluation_error,
    }
