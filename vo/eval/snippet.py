"""5-frame snippet ATE: the pose metric of SfMLearner (Zhou et al. 2017) and of the paper's
supplement (its Table 1, KITTI odometry 09 and 10).

For every snippet of ``n`` (= 5) consecutive frames:

1. Both trajectories are expressed relative to the snippet's first frame
   (``T_first^-1 T_k``, k = 0..n-1); ``p_gt``, ``p_est`` are the (n, 3) camera positions.
2. The estimate's positions are offset so that the first positions coincide
   (``p_est += p_gt[0] - p_est[0]``; a no-op after step 1, kept for snippets given as input).
3. One least-squares scale ``s = sum(p_gt * p_est) / sum(p_est^2)`` over the snippet.
4. ``error = sqrt(sum_k |s p_est_k - p_gt_k|^2) / n``: the root of the summed squares divided by
   the count OUTSIDE the root, as those tools do. It is not an RMSE (an RMSE divides inside,
   ``sqrt(sum / n)``, and is ``sqrt(n)`` times larger).

Mean and (population) standard deviation over all snippets are reported.

Why it is not a full-trajectory ATE: each snippet gets its own origin and its own scale, so
drift, scale drift and any error that builds up over more than ``n`` frames are invisible; a
trajectory that is exact up to a different scale in every snippet scores zero. It measures
short-range relative motion (what a pose network predicts), which is why it cannot be compared
with an ATE after a single SE(3)/Sim(3) alignment of a whole sequence.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vo.errors import TrajectoryFileError
from vo.geometry import se3_inverse
from vo.trajectory_io import Trajectory, read_tum

SNIPPET_LENGTH = 5


@dataclass(frozen=True)
class SnippetAte:
    """Per-snippet errors (S,) in metres and the ground-truth frame id each snippet starts at."""

    errors: np.ndarray
    start_frame_ids: np.ndarray
    length: int

    @property
    def mean(self) -> float:
        return float(np.mean(self.errors)) if self.errors.size else float("nan")

    @property
    def std(self) -> float:
        return float(np.std(self.errors)) if self.errors.size else float("nan")


def snippet_error(xyz_gt: np.ndarray, xyz_est: np.ndarray) -> float:
    """Error of one snippet from its (n, 3) positions, each relative to the snippet's first frame."""
    xyz_gt = np.asarray(xyz_gt, dtype=np.float64)
    xyz_est = np.asarray(xyz_est, dtype=np.float64) + (xyz_gt[0] - xyz_est[0])
    denominator = float(np.sum(xyz_est**2))
    scale = float(np.sum(xyz_gt * xyz_est)) / denominator if denominator > 0.0 else 1.0
    return float(np.sqrt(np.sum((scale * xyz_est - xyz_gt) ** 2)) / len(xyz_gt))


def relative_snippet(T_world_cam: np.ndarray) -> np.ndarray:
    """(n, 4, 4) poses re-expressed relative to the first: ``T_0^-1 T_k``."""
    T_world_cam = np.asarray(T_world_cam, dtype=np.float64)
    return se3_inverse(T_world_cam[0]) @ T_world_cam


def snippet_ate(
    T_gt: np.ndarray, T_est: np.ndarray, *, frame_ids: np.ndarray | None = None, length: int = SNIPPET_LENGTH
) -> SnippetAte:
    """Snippet ATE of a whole estimated trajectory, every start frame (stride 1).

    Args:
        T_gt, T_est: (N, 4, 4) matched ``T_world_cam`` (row i of both is the same frame).
        frame_ids: (N,) frame ids; a snippet is used only where its ids are consecutive
            (frames skipped by the estimate break snippets). Default: all rows consecutive.
    """
    T_gt = np.asarray(T_gt, dtype=np.float64)
    T_est = np.asarray(T_est, dtype=np.float64)
    ids = np.arange(len(T_gt)) if frame_ids is None else np.asarray(frame_ids, dtype=np.int64)
    errors, starts = [], []
    for first in range(len(T_gt) - length + 1):
        if ids[first + length - 1] - ids[first] != length - 1:
            continue
        window = slice(first, first + length)
        errors.append(
            snippet_error(relative_snippet(T_gt[window])[:, :3, 3], relative_snippet(T_est[window])[:, :3, 3])
        )
        starts.append(ids[first])
    return SnippetAte(np.array(errors), np.array(starts, dtype=np.int64), length)


def snippet_ate_of_snippets(gt: Trajectory, snippets: Sequence[tuple[int, np.ndarray]]) -> SnippetAte:
    """Snippet ATE of an estimate given as its own short snippets (a pose network's output).

    Args:
        gt: the ground-truth trajectory, matched by frame id.
        snippets: ``(first_frame_id, T (n, 4, 4))`` pairs; ``T`` are the snippet's poses in any
            frame (they are re-expressed relative to their first pose), for frames
            ``first_frame_id .. first_frame_id + n - 1``.
    """
    row_of_id = {int(frame_id): row for row, frame_id in enumerate(gt.frame_ids)}
    errors, starts = [], []
    for first_id, T_snippet in snippets:
        T_snippet = np.asarray(T_snippet, dtype=np.float64)
        rows = [row_of_id.get(int(first_id) + k) for k in range(len(T_snippet))]
        if any(row is None for row in rows):
            raise TrajectoryFileError(
                f"snippet starting at frame {first_id}: frames {first_id}..{first_id + len(T_snippet) - 1} "
                "are not all in the ground truth"
            )
        xyz_gt = relative_snippet(gt.T_world_cam[rows])[:, :3, 3]
        errors.append(snippet_error(xyz_gt, relative_snippet(T_snippet)[:, :3, 3]))
        starts.append(int(first_id))
    lengths = {len(T) for _, T in snippets}
    length = lengths.pop() if len(lengths) == 1 else 0
    return SnippetAte(np.array(errors), np.array(starts, dtype=np.int64), length)


def read_snippet_folder(folder: str | os.PathLike) -> list[tuple[int, np.ndarray]]:
    """Read a folder of TUM snippet files as SfMLearner's ``test_kitti_pose.py`` writes them.

    Each file ``NNNNNN.txt`` holds the n poses of the snippet whose first frame is ``NNNNNN``.
    Returns ``(first_frame_id, T (n, 4, 4))`` sorted by frame id.
    """
    folder = Path(folder)
    files = sorted(folder.glob("*.txt"))
    if not files:
        raise TrajectoryFileError(f"{folder}: no snippet files (*.txt) in the folder")
    snippets = []
    for path in files:
        if not path.stem.isdigit():
            raise TrajectoryFileError(f"{path}: a snippet file must be named by its first frame index (000123.txt)")
        snippets.append((int(path.stem), read_tum(path).T_world_cam))
    return sorted(snippets, key=lambda item: item[0])
