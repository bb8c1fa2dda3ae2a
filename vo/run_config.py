"""The config of ``vo-run``: frozen dataclasses, loaded with :func:`vo.config.load_config`.

Every key is documented with its default in ``vo/configs/default.yaml``.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from vo.depth.stereo import StereoConfig
from vo.errors import ConfigError
from vo.graph import GraphConfig
from vo.mapping import BAConfig
from vo.tracking import TrackingConfig

RERUN_MODES = ("off", "save", "live")


@dataclass(frozen=True)
class DepthConfig:
    """Where depth comes from.

    Attributes:
        source: ``auto`` (``gt`` on synthetic sequences, ``model`` elsewhere), ``model``, ``gt``,
            ``stereo`` or a path to an ``.onnx`` file; the ``--depth`` option sets it.
        native_resolution: run the depth source on the source's full-size frame (then resize the
            depth to the working size) instead of on the working-size frame.
        stereo: SGBM settings for ``stereo``.
        prefetch: read the next frame and predict its depth in a worker thread while the current
            one is tracked (same results, one frame read ahead; ``timings_s`` then gives the
            worker's read and depth seconds and, as ``wait``, the time the loop waited for it).
        mirror_confidence: a network also predicts the mirrored image, and DVO counts the pixels
            where the two disagree as that much less sure of their depth
            (:class:`vo.depth.onnx_model.OnnxDepthSource`); no effect on the other sources.
    """

    source: str = "auto"
    native_resolution: bool = False
    stereo: StereoConfig = field(default_factory=StereoConfig)
    prefetch: bool = True
    mirror_confidence: bool = False


@dataclass(frozen=True)
class RerunConfig:
    """The Rerun view (``vo/viz.py``).

    Attributes:
        mode: ``off``, ``save`` (write an .rrd, headless) or ``live`` (spawn or connect to a viewer).
        path: the .rrd file for ``save``; empty means ``OUT/NN.rrd``.
        url: for ``live``, a viewer's gRPC URL to connect to; empty spawns a new viewer.
        memory_limit: the spawned viewer's memory limit (``"2GB"``, ``"25%"``).
        jpeg_quality: 1..100, quality of the logged images.
        depth_every: log the depth image every this many frames.
        trajectory_every: re-log the estimated trajectory every this many frames.
        map_every: log the keyframe map every this many keyframes.
    """

    mode: str = "off"
    path: str = ""
    url: str = ""
    memory_limit: str = "25%"
    jpeg_quality: int = 80
    depth_every: int = 1
    trajectory_every: int = 5
    map_every: int = 10

    def __post_init__(self) -> None:
        if self.mode not in RERUN_MODES:
            raise ConfigError(f"rerun.mode must be one of {', '.join(RERUN_MODES)}, got {self.mode!r}")
        if not 1 <= self.jpeg_quality <= 100:
            raise ConfigError(f"rerun.jpeg_quality must be in 1..100, got {self.jpeg_quality}")
        for key in ("depth_every", "trajectory_every", "map_every"):
            if getattr(self, key) < 1:
                raise ConfigError(f"rerun.{key} must be at least 1, got {getattr(self, key)}")


@dataclass(frozen=True)
class MapConfig:
    """The keyframe point map (``map.ply`` and the viewer's ``world/map``).

    Attributes:
        enabled: collect keyframe points and write ``map.ply``.
        voxel_size: voxel edge for downsampling in world units; 0 picks 1% of the first frame's
            median depth (so relative-scale depth works too). Points per keyframe are set by
            ``tracking.map_stride``.
        max_points: cap of the map; when passed, the voxel size doubles and the map is re-downsampled.
    """

    enabled: bool = True
    voxel_size: float = 0.0
    max_points: int = 200_000

    def __post_init__(self) -> None:
        if self.max_points < 1 or self.voxel_size < 0:
            raise ConfigError("map.max_points must be positive and map.voxel_size >= 0")


@dataclass(frozen=True)
class RunConfig:
    """Everything ``vo-run`` can be told through ``--config FILE`` and ``key=value`` overrides.

    Attributes:
        width: working width in pixels for DVO (frames are resized, intrinsics follow).
        height: working height; with ``keep_aspect`` it is derived from the source's aspect instead.
        keep_aspect: derive the height from the width and the source's aspect ratio, rounded to
            a multiple of ``size_multiple``.
        size_multiple: the working height is a multiple of this (keeps the DVO pyramid exact).
        threads: CPU threads for OpenCV and onnxruntime; 0 lets each library choose.
        max_frames: process at most this many frames; 0 means all.
        max_dropped_frames: unreadable frames in a row after which the run stops (what was
            tracked is written); fewer are skipped with a warning and flagged as dropped.
        depth: the depth source.
        tracking: keyframes, motion model, scale (``vo.tracking.TrackingConfig``).
        graph: pose-graph smoothing (``vo.graph.GraphConfig``).
        ba: the local photometric bundle adjustment over the keyframe window (``vo.mapping.BAConfig``).
        rerun: the Rerun view.
        map: the keyframe point map.
    """

    width: int = 416
    height: int = 128
    keep_aspect: bool = True
    size_multiple: int = 16
    threads: int = 0
    max_frames: int = 0
    max_dropped_frames: int = 10
    depth: DepthConfig = field(default_factory=DepthConfig)
    tracking: TrackingConfig = field(default_factory=TrackingConfig)
    graph: GraphConfig = field(default_factory=GraphConfig)
    ba: BAConfig = field(default_factory=BAConfig)
    rerun: RerunConfig = field(default_factory=RerunConfig)
    map: MapConfig = field(default_factory=MapConfig)

    def working_size(self, native_size: tuple[int, int]) -> tuple[int, int]:
        """(width, height) DVO runs at for a source of ``native_size`` (width, height)."""
        if not self.keep_aspect:
            return self.width, self.height
        m = self.size_multiple
        height = max(m, round(self.width * native_size[1] / native_size[0] / m) * m)
        return self.width, int(height)

    def __post_init__(self) -> None:
        if self.width < 32 or self.height < 16 or self.size_multiple < 1:
            raise ConfigError(f"working size {self.width}x{self.height} too small (at least 32x16)")
        if self.threads < 0 or self.max_frames < 0:
            raise ConfigError("threads and max_frames must be >= 0")
        if self.max_dropped_frames < 1:
            raise ConfigError(f"max_dropped_frames must be at least 1, got {self.max_dropped_frames}")
