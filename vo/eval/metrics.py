"""ATE and RPE through evo, with the four alignments people cite.

Protocol (the one kitti-odom-eval uses, so its tables are reproduced to print precision):

1. Both trajectories, already matched frame by frame, are re-expressed relative to their first
   matched pose: ``T' = T_0^-1 T`` (the estimate's first pose then coincides with the ground
   truth's, as with evo's ``--align_origin``).
2. The estimate is aligned to the ground truth:

   - ``none``: nothing more.
   - ``se3``: Umeyama rigid alignment of the positions (evo ``align``).
   - ``sim3``: Umeyama similarity alignment (evo ``align(correct_scale=True)``).
   - ``scale``: one scale ``s = sum(p_gt . p_est) / sum(|p_est|^2)`` over the positions of step
     1 (uncentred least squares about the common first position, kitti-odom-eval's
     ``scale_optimization``; NOT evo's ``correct_only_scale``, whose Umeyama scale is taken
     about the centroids after a rotation and gives other numbers). Applied with evo ``scale``.

3. ATE = evo APE of the translation part (metres); RPE = evo RPE of translation (metres) and
   rotation angle (degrees) over consecutive pairs ``delta`` frames apart, or ``delta`` metres
   of ground-truth path apart.

Each alignment multiplies the poses on the left by a similarity, so relative motions change only
by its scale: t_err and RPE are the same under ``none`` and ``se3``, and r_err under all four.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from evo.core import filters, metrics
from evo.core import geometry as evo_geometry
from evo.core.result import Result
from evo.core.trajectory import PosePath3D
from evo.core.units import Unit

from vo.geometry import orthonormalize_poses, se3_inverse

ALIGNMENTS = ("none", "se3", "sim3", "scale")

#: Statistics kept from evo's results (evo also has ``min`` and ``sse``).
STATISTICS = ("rmse", "mean", "median", "std", "max")


@dataclass(frozen=True)
class Alignment:
    """The similarity applied to the origin-aligned estimate: ``p' = s R p + t``."""

    name: str
    rotation: np.ndarray  # (3, 3)
    translation: np.ndarray  # (3,) metres
    scale: float


def to_evo_path(T_world_cam: np.ndarray) -> PosePath3D:
    """evo path of (N, 4, 4) poses."""
    return PosePath3D(poses_se3=list(np.asarray(T_world_cam, dtype=np.float64)))


def poses_of(path: PosePath3D) -> np.ndarray:
    """(N, 4, 4) poses of an evo path."""
    return np.stack(path.poses_se3)


def origin_aligned(T_world_cam: np.ndarray) -> np.ndarray:
    """Poses relative to the first one, ``T_0^-1 T_i`` (N, 4, 4), rotations projected onto SO(3).

    Files printed with 7 to 9 digits (KITTI's ground truth, ORB-SLAM's output) hold rotations off
    by up to ~1e-6: inverting such a first pose by its transpose would move far positions by
    ~1e-4 m, and products of a few of them fail evo's SO(3) check inside RPE. Projecting first
    keeps every position difference exact (idempotent: aligned poses come back unchanged).
    """
    T_world_cam = orthonormalize_poses(T_world_cam)
    return se3_inverse(T_world_cam[0]) @ T_world_cam


def least_squares_scale(xyz_est: np.ndarray, xyz_gt: np.ndarray) -> float:
    """``sum(gt * est) / sum(est^2)`` over (N, 3) positions: the scale minimising ``|s est - gt|``."""
    denominator = float(np.sum(xyz_est**2))
    if denominator == 0.0:
        return 1.0
    return float(np.sum(xyz_est * xyz_gt) / denominator)


def align(T_gt: np.ndarray, T_est: np.ndarray, alignment: str) -> tuple[PosePath3D, PosePath3D, Alignment]:
    """Origin-align both (N, 4, 4) trajectories (idempotent), then align the estimate (module docstring).

    Returns the evo paths (ground truth, aligned estimate) and the alignment applied.
    """
    if alignment not in ALIGNMENTS:
        raise ValueError(f"unknown alignment {alignment!r}; one of {', '.join(ALIGNMENTS)}")
    path_gt = to_evo_path(origin_aligned(T_gt))
    path_est = to_evo_path(origin_aligned(T_est))
    rotation, translation, scale = np.eye(3), np.zeros(3), 1.0
    if alignment == "se3":
        rotation, translation, scale = path_est.align(path_gt)
    elif alignment == "sim3":
        rotation, translation, scale = path_est.align(path_gt, correct_scale=True)
    elif alignment == "scale":
        scale = least_squares_scale(path_est.positions_xyz, path_gt.positions_xyz)
        path_est.scale(scale)
    return path_gt, path_est, Alignment(alignment, np.asarray(rotation), np.asarray(translation), float(scale))


def ape_translation(path_gt: PosePath3D, path_est: PosePath3D) -> metrics.APE:
    """evo APE of positions (metres), processed."""
    ape = metrics.APE(metrics.PoseRelation.translation_part)
    ape.process_data((path_gt, path_est))
    return ape


def rpe(
    path_gt: PosePath3D, path_est: PosePath3D, *, delta: float, unit: str, rotation: bool
) -> metrics.RPE | None:
    """evo RPE over consecutive pairs ``delta`` apart; ``unit`` is ``'frames'`` or ``'m'``.

    Pairs in metres are taken along the ground-truth path (a monocular estimate's own path
    length is in arbitrary units). ``rotation`` selects the rotation angle in degrees instead of
    the translation in metres. Returns ``None`` when no pair fits in the trajectory.
    """
    relation = metrics.PoseRelation.rotation_angle_deg if rotation else metrics.PoseRelation.translation_part
    if unit == "frames":
        metric = metrics.RPE(relation, delta=int(delta), delta_unit=Unit.frames)
    elif unit == "m":
        metric = metrics.RPE(relation, delta=float(delta), delta_unit=Unit.meters, pairs_from_reference=True)
    else:
        raise ValueError(f"unknown RPE delta unit {unit!r} (frames or m)")
    try:
        metric.process_data((path_gt, path_est))
    except (metrics.MetricsException, filters.FilterException):
        return None
    return metric if metric.error.size else None


def statistics(metric: metrics.PE) -> dict[str, float]:
    """The kept statistics of a processed evo metric."""
    return {name: float(metric.get_statistic(metrics.StatisticsType(name))) for name in STATISTICS}


def ape_result(
    ape: metrics.APE, path_gt: PosePath3D, path_est: PosePath3D, *, ref_name: str, est_name: str, title: str
) -> Result:
    """An evo :class:`Result` like ``evo_ape`` saves (readable by ``evo_res``)."""
    result = ape.get_result(ref_name=ref_name, est_name=est_name)
    result.info["title"] = title
    result.add_trajectory(ref_name, path_gt)
    result.add_trajectory(est_name, path_est)
    result.add_np_array("distances_from_start", path_gt.distances)
    return result


def windowed_sim3_scale(
    T_gt: np.ndarray, T_est: np.ndarray, *, window_m: float = 100.0, step_frames: int = 10
) -> tuple[np.ndarray, np.ndarray]:
    """Scale drift: the Sim(3) Umeyama scale (evo) of the estimate over windows of ground-truth path.

    A window starts every ``step_frames`` frames and ends at the first frame more than
    ``window_m`` metres of ground-truth path further. Returns (distance along the path of each
    window's centre in metres (W,), scale (W,)); ``s > 1`` means the estimate is too small there.
    Both empty when the path is shorter than one window; NaN for a window whose positions are
    collinear (evo's Umeyama refuses them).
    """
    xyz_gt = np.asarray(T_gt, dtype=np.float64)[:, :3, 3]
    xyz_est = np.asarray(T_est, dtype=np.float64)[:, :3, 3]
    distances = evo_geometry.accumulated_distances(xyz_gt)
    centres, scales = [], []
    for first in range(0, len(xyz_gt), step_frames):
        beyond = np.flatnonzero(distances > distances[first] + window_m)
        if beyond.size == 0:
            break
        last = int(beyond[0])
        try:
            _, _, scale = evo_geometry.umeyama_alignment(
                xyz_est[first : last + 1].T, xyz_gt[first : last + 1].T, with_scale=True
            )
        except evo_geometry.GeometryException:  # a straight window: rotation about it undetermined
            scale = float("nan")
        centres.append(0.5 * (distances[first] + distances[last]))
        scales.append(scale)
    return np.array(centres), np.array(scales)
