"""Reading a ground-truth / estimate pair of trajectory files and choosing how to match them."""

from __future__ import annotations

import os
from pathlib import Path

from vo.errors import TrajectoryFileError
from vo.trajectory_io import Trajectory, detect_format, has_frame_index, read_trajectory


def read_pair(
    gt_path: str | os.PathLike, est_path: str | os.PathLike, *, fmt: str = "auto"
) -> tuple[Trajectory, Trajectory, str]:
    """Read both files; returns ``(gt, est, match)`` with ``match`` for :func:`evaluate_trajectory`.

    Two KITTI files are matched by frame id (the row number, or the estimate's leading index
    column); plain 12-column files must then have the same number of rows. If either file is
    TUM, frames are matched by timestamp. ``fmt`` (``auto``, ``kitti``, ``tum``) applies to both.
    """
    gt_path, est_path = Path(gt_path), Path(est_path)
    gt_fmt = detect_format(gt_path) if fmt == "auto" else fmt
    est_fmt = detect_format(est_path) if fmt == "auto" else fmt
    gt = read_trajectory(gt_path, gt_fmt)
    est = read_trajectory(est_path, est_fmt)
    if gt_fmt == "tum" or est_fmt == "tum":
        return gt, est, "timestamp"
    if has_frame_index(gt_path) and not has_frame_index(est_path):
        raise TrajectoryFileError(
            f"{est_path}: the ground truth {gt_path} has a frame-index column, so the estimate needs one too"
        )
    if not has_frame_index(est_path) and len(gt) != len(est):
        raise TrajectoryFileError(
            f"{est_path}: {len(est)} poses but the ground truth {gt_path} has {len(gt)}; without a leading "
            "frame-index column the rows must correspond one to one"
        )
    missing = sorted(set(est.frame_ids.tolist()) - set(gt.frame_ids.tolist()))
    if missing:
        raise TrajectoryFileError(
            f"{est_path}: frame ids {missing[0]}..{missing[-1]} ({len(missing)} frames) are not in the ground "
            f"truth {gt_path} ({len(gt)} poses)"
        )
    return gt, est, "frame_id"
