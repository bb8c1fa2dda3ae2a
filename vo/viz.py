"""Everything Rerun: the live or saved view of a run (nothing else in the project imports rerun).

Entities (KITTI camera convention, x right, y down, z forward, so the world is ``RDF``):

- ``world``: view coordinates, static.
- ``world/camera``: ``Transform3D`` of ``T_world_cam`` (parent from child) per frame.
- ``world/camera/image``: ``Pinhole`` (static) and the frame as a JPEG ``EncodedImage``.
- ``world/camera/depth``: ``Pinhole`` (static) and the depth fed to tracking as a ``DepthImage``.
- ``world/trajectory/est``, ``world/trajectory/gt``: ``LineStrips3D`` of camera centres.
- ``world/map``: ``Points3D`` of the keyframe map (throttled: every few keyframes).
- ``plots/fps``, ``plots/in_view``, ``plots/photometric_error``, ``plots/scale``: ``Scalars``.

Per frame the ``frame`` (sequence) and ``time`` (seconds) timelines are set once.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from vo.data.images import to_rgb
from vo.errors import ConfigError
from vo.run_config import RerunConfig

if TYPE_CHECKING:
    from vo.tracking import TrackedFrame

log = logging.getLogger(__name__)

APPLICATION_ID = "ddvo-vo"
#: Depth images are sent as uint16 with this many steps per metre (KITTI's PNG convention).
DEPTH_STEPS_PER_UNIT = 256.0
EST_COLOR = (255, 140, 0)
WINDOW_COLOR = (255, 200, 0)  # the bundle adjustment's active points
GT_COLOR = (60, 200, 60)


def default_blueprint() -> rrb.Blueprint:
    """3D view of the world beside the image, the depth and the time series plots."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(origin="world", name="3D"),
            rrb.Vertical(
                rrb.Spatial2DView(origin="world/camera/image", name="image"),
                rrb.Spatial2DView(origin="world/camera/depth", name="depth"),
                rrb.TimeSeriesView(origin="plots", name="plots"),
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


class RerunViewer:
    """Logs a run to Rerun: ``save`` writes an ``.rrd`` (headless), ``live`` streams to a viewer.

    Args:
        config: the ``rerun`` section of the run config (``mode`` must be ``save`` or ``live``).
        K: 3x3 intrinsics of the logged (working-resolution) images.
        size: (width, height) of the logged images.
        rrd_path: where ``save`` writes; required for that mode.
        recording_name: shown in the viewer (e.g. ``kitti 09``).
    """

    def __init__(
        self,
        config: RerunConfig,
        *,
        K: np.ndarray,
        size: tuple[int, int],
        rrd_path: Path | None = None,
        recording_name: str = "vo-run",
    ) -> None:
        self.config = config
        self.rec = rr.RecordingStream(APPLICATION_ID)
        blueprint = default_blueprint()
        if config.mode == "save":
            if rrd_path is None:
                raise ConfigError("rerun.mode=save needs a path for the .rrd file")
            self.rec.save(rrd_path, default_blueprint=blueprint)
        elif config.mode == "live":
            if config.url:
                self.rec.connect_grpc(config.url, default_blueprint=blueprint)
            else:
                self.rec.spawn(memory_limit=config.memory_limit, default_blueprint=blueprint)
        else:
            raise ConfigError(f"rerun.mode must be save or live for a viewer, got {config.mode!r}")
        self.rec.send_recording_name(recording_name)
        self._positions: list[np.ndarray] = []
        self._frames = 0
        self._keyframes = 0
        self._log_static(K, size)

    def _log_static(self, K: np.ndarray, size: tuple[int, int]) -> None:
        self.rec.log("world", rr.ViewCoordinates.RDF, static=True)
        for path in ("world/camera/image", "world/camera/depth"):
            self.rec.log(path, rr.Pinhole(image_from_camera=K, resolution=size, camera_xyz=rr.ViewCoordinates.RDF), static=True)

    def log_ground_truth(self, positions_xyz: np.ndarray) -> None:
        """The ground-truth camera centres (N, 3) of the frames to be processed, as a static strip."""
        self.rec.log("world/trajectory/gt", rr.LineStrips3D([positions_xyz], colors=[GT_COLOR]), static=True)

    def log_frame(self, tracked: TrackedFrame, image: np.ndarray, depth: np.ndarray, fps: float) -> None:
        """One tracked frame: pose, JPEG image, depth (every ``depth_every`` frames), plots, trajectory.

        Args:
            tracked: the tracker's result for the frame.
            image: uint8 (H, W) or (H, W, 3) RGB at the working resolution.
            depth: float32 (H, W) depth given to the tracker (metres or relative units), 0 = none.
            fps: current processing rate in frames per second.
        """
        rec, cfg = self.rec, self.config
        rec.set_time("frame", sequence=tracked.index)
        rec.set_time("time", duration=float(tracked.timestamp))
        T = tracked.T_world_cam
        rec.log("world/camera", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3],
                                               relation=rr.TransformRelation.ParentFromChild))
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(to_rgb(image), cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        if ok:
            rec.log("world/camera/image", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
        if self._frames % cfg.depth_every == 0:
            steps = np.clip(np.nan_to_num(depth) * DEPTH_STEPS_PER_UNIT, 0, 65535).astype(np.uint16)
            rec.log("world/camera/depth", rr.DepthImage(steps, meter=DEPTH_STEPS_PER_UNIT))
        plots = {"fps": fps, "in_view": tracked.in_view_fraction,
                 "photometric_error": tracked.photometric_error, "scale": tracked.scale}
        for name, value in plots.items():
            if value is not None and np.isfinite(value):  # no scale on non-keyframes, inf error on failure
                rec.log(f"plots/{name}", rr.Scalars(float(value)))
        self._positions.append(T[:3, 3].copy())
        if self._frames % cfg.trajectory_every == 0:
            self._log_trajectory(np.array(self._positions))
        self._frames += 1

    def _log_trajectory(self, positions_xyz: np.ndarray) -> None:
        self.rec.log("world/trajectory/est", rr.LineStrips3D([positions_xyz], colors=[EST_COLOR]))

    def wants_map(self, is_keyframe: bool) -> bool:
        """Whether this keyframe's map update should be logged (every ``map_every`` keyframes)."""
        if not is_keyframe:
            return False
        self._keyframes += 1
        return (self._keyframes - 1) % self.config.map_every == 0

    def log_map(self, points_xyz: np.ndarray, colors: np.ndarray) -> None:
        """The current keyframe map: world points (N, 3) and uint8 RGB colours (N, 3)."""
        self.rec.log("world/map", rr.Points3D(points_xyz, colors=colors, radii=rr.Radius.ui_points(1.5)))

    def log_window_points(self, points_xyz: np.ndarray) -> None:
        """The bundle adjustment's active points (N, 3), world coordinates, after each adjustment."""
        self.rec.log("world/ba_window", rr.Points3D(points_xyz, colors=[WINDOW_COLOR], radii=rr.Radius.ui_points(2.5)))

    def log_final(self, positions_xyz: np.ndarray) -> None:
        """The smoothed trajectory (N, 3) after the final batch optimisation, at the last frame."""
        self._log_trajectory(positions_xyz)

    def close(self) -> None:
        """Flush everything and close the sink (the .rrd is complete afterwards)."""
        self.rec.flush()
        self.rec.disconnect()
