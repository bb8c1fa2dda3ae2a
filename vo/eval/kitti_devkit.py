"""The KITTI odometry devkit metric (t_err, r_err), after ``evaluate_odometry.cpp``.

For every first frame ``f`` = 0, 10, 20, ... of the ground truth and every length
``L`` = 100, 200, ..., 800 m, the last frame ``l`` is the first whose ground-truth path distance
from ``f`` exceeds ``L``. The segment error is ``E = (T_est_f^-1 T_est_l)^-1 (T_gt_f^-1 T_gt_l)``;
``t_err = |t(E)| / L`` and ``r_err = angle(R(E)) / L``. Sequence errors are plain means over all
segments (the devkit weights nothing by length). Reported as t_err in % and r_err in deg/100 m,
as kitti-odom-eval prints them (the devkit's own files hold fractions and rad/m).

Frames missing from the estimate (index-prefixed files) drop the segments that start or end on
them; path distances are always measured on the full ground truth, so segments are the
devkit's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vo.geometry import rotation_angle_deg

SEGMENT_LENGTHS_M = (100.0, 200.0, 300.0, 400.0, 500.0, 600.0, 700.0, 800.0)
STEP_FRAMES = 10


@dataclass(frozen=True)
class SegmentErrors:
    """One row per evaluated segment (K,): first ground-truth row, length (m), errors per metre."""

    first_row: np.ndarray
    length_m: np.ndarray
    t_err_per_m: np.ndarray  # translation error / length (fraction)
    r_err_deg_per_m: np.ndarray  # rotation error / length (degrees per metre)

    def __len__(self) -> int:
        return len(self.first_row)

    def t_err_pct(self) -> float:
        """Mean translation error in percent (NaN without segments)."""
        return float(np.mean(self.t_err_per_m) * 100.0) if len(self) else float("nan")

    def r_err_deg_per_100m(self) -> float:
        """Mean rotation error in degrees per 100 m (NaN without segments)."""
        return float(np.mean(self.r_err_deg_per_m) * 100.0) if len(self) else float("nan")

    def per_length(self) -> dict[float, tuple[float, float, int]]:
        """``{length_m: (t_err %, r_err deg/100 m, segment count)}`` for lengths with segments."""
        out = {}
        for length in np.unique(self.length_m):
            mask = self.length_m == length
            out[float(length)] = (
                float(np.mean(self.t_err_per_m[mask]) * 100.0),
                float(np.mean(self.r_err_deg_per_m[mask]) * 100.0),
                int(mask.sum()),
            )
        return out


def path_distances(T_world_cam: np.ndarray) -> np.ndarray:
    """Distance travelled from the first pose, (N,) metres (the devkit's ``trajectoryDistances``)."""
    xyz = np.asarray(T_world_cam, dtype=np.float64)[:, :3, 3]
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xyz, axis=0), axis=1))])


def segment_errors(
    T_gt: np.ndarray,
    T_est: np.ndarray,
    *,
    est_rows: np.ndarray | None = None,
    lengths_m: tuple[float, ...] = SEGMENT_LENGTHS_M,
    step_frames: int = STEP_FRAMES,
) -> SegmentErrors:
    """Devkit segment errors of an estimate against the full ground truth.

    Args:
        T_gt: (N, 4, 4) ground-truth ``T_world_cam`` of every frame.
        T_est: (M, 4, 4) estimated ``T_world_cam`` (any world frame and alignment).
        est_rows: (M,) ground-truth row of each estimated pose, increasing; default all rows
            (M == N).
    """
    T_gt = np.asarray(T_gt, dtype=np.float64)
    T_est = np.asarray(T_est, dtype=np.float64)
    rows = np.arange(len(T_gt)) if est_rows is None else np.asarray(est_rows, dtype=np.int64)
    if len(rows) != len(T_est):
        raise ValueError(f"{len(T_est)} estimated poses but {len(rows)} ground-truth rows")
    est_of_row = np.full(len(T_gt), -1, dtype=np.int64)
    est_of_row[rows] = np.arange(len(rows))
    distances = path_distances(T_gt)
    first_rows, seg_lengths, t_errs, r_errs = [], [], [], []
    for first in range(0, len(T_gt), step_frames):
        if est_of_row[first] < 0:
            continue
        for length in lengths_m:
            beyond = np.flatnonzero(distances[first:] > distances[first] + length)
            if beyond.size == 0:
                break
            last = first + int(beyond[0])
            if est_of_row[last] < 0:
                continue
            # General inverses, as the devkit: KITTI's 6-digit rotations are not exactly
            # orthonormal, and r_err (an arccos near 1) is sensitive to the difference.
            delta_gt = np.linalg.inv(T_gt[first]) @ T_gt[last]
            delta_est = np.linalg.inv(T_est[est_of_row[first]]) @ T_est[est_of_row[last]]
            error = np.linalg.inv(delta_est) @ delta_gt
            first_rows.append(first)
            seg_lengths.append(length)
            t_errs.append(np.linalg.norm(error[:3, 3]) / length)
            r_errs.append(rotation_angle_deg(error) / length)
    return SegmentErrors(
        np.array(first_rows, dtype=np.int64), np.array(seg_lengths), np.array(t_errs), np.array(r_errs)
    )
