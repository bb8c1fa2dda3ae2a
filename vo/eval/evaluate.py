"""One call that gives every trajectory number people cite, each named by alignment and protocol.

``evaluate_trajectory(gt, est)`` matches the frames (by frame id, or by timestamp through evo),
then for each alignment (``none``, ``se3``, ``sim3``, ``scale``; see :mod:`vo.eval.metrics`)
computes ATE (evo APE), RPE (evo, per frame and per 100 m of ground-truth path), the KITTI devkit
t_err/r_err (:mod:`vo.eval.kitti_devkit`), and once the 5-frame snippet ATE
(:mod:`vo.eval.snippet`) and the scale drift over 100 m windows.

Names in :meth:`TrajectoryEvaluation.to_dict`: ``<metric>_<statistic>_<unit>[<alignment>,...]``,
for example ``ate_rmse_m[sim3]``, ``rpe_trans_rmse_m[se3,delta=1frame]``,
``kitti_t_err_pct[scale]``, ``kitti_t_err_pct[none,L=100m]``,
``snippet_ate_mean_m[5-frame,per-snippet-scale]``.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from evo.core.geometry import GeometryException
from evo.core.result import Result
from evo.core.sync import matching_time_indices
from evo.core.trajectory import PosePath3D

from vo.errors import TrajectoryFileError
from vo.eval import metrics
from vo.eval.kitti_devkit import SegmentErrors, segment_errors
from vo.eval.snippet import SnippetAte, snippet_ate
from vo.trajectory_io import Trajectory

log = logging.getLogger(__name__)

#: (delta, unit) of the RPE protocols: consecutive pairs 1 frame apart, and 100 m of ground-truth
#: path apart. Each gives a translation (m) and a rotation (deg) RPE.
RPE_PROTOCOLS = ((1, "frames"), (100.0, "m"))
RPE_STATISTICS = ("rmse", "mean")
SCALE_DRIFT_WINDOW_M = 100.0


def _rpe_key(name: str, statistic: str, alignment: str, delta: float, unit: str) -> str:
    value_unit = "deg" if name == "rpe_rot" else "m"
    delta_text = f"{int(delta)}frame" if unit == "frames" else f"{delta:g}m"
    return f"{name}_{statistic}_{value_unit}[{alignment},delta={delta_text}]"


@dataclass(frozen=True)
class AlignmentEvaluation:
    """Everything computed under one alignment; per-frame arrays are over the M matched frames."""

    alignment: metrics.Alignment
    T_est_aligned: np.ndarray  # (M, 4, 4) origin-aligned then aligned estimate
    ate: dict[str, float]  # evo APE statistics, metres
    ate_errors: np.ndarray  # (M,) position error of each matched frame, metres
    rpe: dict[str, float]  # keyed as in to_dict
    segments: SegmentErrors
    ape_result: Result = field(repr=False)  # evo result, for evo_res


@dataclass(frozen=True)
class TrajectoryEvaluation:
    """Result of :func:`evaluate_trajectory`."""

    matched_by: str  # "frame_id" or "timestamp"
    gt_rows: np.ndarray  # (M,) row of the ground truth matched to each estimated pose
    est_rows: np.ndarray  # (M,) row of the estimate
    T_gt: np.ndarray  # (M, 4, 4) matched ground truth, relative to its first matched pose
    num_gt_poses: int
    num_est_poses: int
    gt_path_length_m: float  # over the matched frames
    alignments: dict[str, AlignmentEvaluation]
    snippet: SnippetAte
    scale_drift_distance_m: np.ndarray  # (W,) centre of each 100 m window along the path
    scale_drift: np.ndarray  # (W,) Sim(3) scale of each window

    def to_dict(self) -> dict[str, float | int | str | None]:
        """Flat ``name -> value`` dict (JSON-ready: NaN becomes ``None``)."""
        out: dict[str, float | int | str | None] = {
            "matched_by": self.matched_by,
            "num_gt_poses": self.num_gt_poses,
            "num_est_poses": self.num_est_poses,
            "num_matched_poses": len(self.gt_rows),
            "gt_path_length_m": self.gt_path_length_m,
        }
        for name, result in self.alignments.items():
            for statistic, value in result.ate.items():
                out[f"ate_{statistic}_m[{name}]"] = value
            out.update(result.rpe)
            out[f"kitti_t_err_pct[{name}]"] = result.segments.t_err_pct()
            out[f"kitti_r_err_deg_per_100m[{name}]"] = result.segments.r_err_deg_per_100m()
            out[f"kitti_segments[{name}]"] = len(result.segments)
            for length, (t_err, r_err, count) in result.segments.per_length().items():
                out[f"kitti_t_err_pct[{name},L={length:g}m]"] = t_err
                out[f"kitti_r_err_deg_per_100m[{name},L={length:g}m]"] = r_err
                out[f"kitti_segments[{name},L={length:g}m]"] = count
            out[f"align_scale[{name}]"] = result.alignment.scale
        protocol = f"{self.snippet.length}-frame,per-snippet-scale"
        out[f"snippet_ate_mean_m[{protocol}]"] = self.snippet.mean
        out[f"snippet_ate_std_m[{protocol}]"] = self.snippet.std
        out[f"snippet_count[{protocol}]"] = len(self.snippet.errors)
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v) for k, v in out.items()}

    def format_table(self) -> str:
        """A plain-text table: one row per alignment, then the per-length devkit errors."""
        header = (
            f"{'alignment':<9} {'t_err%':>8} {'r_err°/100m':>11} {'ATE rmse m':>11} {'ATE mean m':>11} "
            f"{'ATE max m':>10} {'RPE1f m':>9} {'RPE1f °':>8} {'RPE100m m':>10} {'scale':>8}"
        )
        lines = [
            f"{self.num_est_poses} estimated poses, {len(self.gt_rows)} matched by {self.matched_by}, "
            f"ground-truth path {self.gt_path_length_m:.1f} m",
            "t_err/r_err: KITTI devkit (segments 100..800 m, every 10 frames); ATE: evo APE; "
            "RPE: evo, consecutive pairs 1 frame / 100 m apart (rmse)",
            header,
            "-" * len(header),
        ]
        for name, result in self.alignments.items():
            rpe = result.rpe
            lines.append(
                f"{name:<9} {_num(result.segments.t_err_pct(), 8, 4)} {_num(result.segments.r_err_deg_per_100m(), 11, 4)} "
                f"{_num(result.ate['rmse'], 11, 4)} {_num(result.ate['mean'], 11, 4)} {_num(result.ate['max'], 10, 4)} "
                f"{_num(rpe.get(_rpe_key('rpe_trans', 'rmse', name, 1, 'frames')), 9, 4)} "
                f"{_num(rpe.get(_rpe_key('rpe_rot', 'rmse', name, 1, 'frames')), 8, 4)} "
                f"{_num(rpe.get(_rpe_key('rpe_trans', 'rmse', name, 100.0, 'm')), 10, 3)} "
                f"{_num(result.alignment.scale, 8, 4)}"
            )
        lines.append(
            f"snippet ATE ({self.snippet.length}-frame, per-snippet scale, {len(self.snippet.errors)} snippets): "
            f"{_num(self.snippet.mean, 0, 4)} ± {_num(self.snippet.std, 0, 4)} m"
        )
        lengths = sorted({length for r in self.alignments.values() for length in r.segments.per_length()})
        if lengths:
            lines.append("t_err % by segment length:")
            lines.append(f"{'alignment':<9} " + " ".join(f"{f'{length:g}m':>7}" for length in lengths))
            for name, result in self.alignments.items():
                per_length = result.segments.per_length()
                cells = [_num(per_length[length][0], 7, 3) if length in per_length else f"{'-':>7}" for length in lengths]
                lines.append(f"{name:<9} " + " ".join(cells))
        return "\n".join(lines)


def _num(value: float | None, width: int, digits: int) -> str:
    if value is None or not math.isfinite(value):
        return f"{'-':>{width}}"
    return f"{value:>{width}.{digits}f}"


def match_frames(
    gt: Trajectory, est: Trajectory, *, by: str = "frame_id", max_time_diff: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Rows ``(gt_rows, est_rows)`` (M,) of the frames both trajectories have, in order.

    ``by="frame_id"``: equal frame ids; every estimated frame must have ground truth.
    ``by="timestamp"``: evo's nearest-timestamp association within ``max_time_diff`` seconds
    (``evo.core.sync.matching_time_indices``, what ``associate_trajectories`` uses).
    """
    if by == "frame_id":
        missing = np.setdiff1d(est.frame_ids, gt.frame_ids)
        if missing.size:
            raise TrajectoryFileError(
                f"{missing.size} estimated frames have no ground truth (frame ids {missing[0]}..{missing[-1]}; "
                f"the ground truth has ids {gt.frame_ids[0]}..{gt.frame_ids[-1]})"
            )
        _, gt_rows, est_rows = np.intersect1d(gt.frame_ids, est.frame_ids, return_indices=True)
    elif by == "timestamp":
        est_list, gt_list = matching_time_indices(est.timestamps, gt.timestamps, max_diff=max_time_diff)
        gt_rows, first = np.unique(np.asarray(gt_list, dtype=np.int64), return_index=True)
        est_rows = np.asarray(est_list, dtype=np.int64)[first]
    else:
        raise ValueError(f"unknown matching {by!r} (frame_id or timestamp)")
    return np.asarray(gt_rows, dtype=np.int64), np.asarray(est_rows, dtype=np.int64)


def _rpe_stats(path_gt: PosePath3D, path_est: PosePath3D, alignment: str, *, rotation: bool) -> dict[str, float]:
    name = "rpe_rot" if rotation else "rpe_trans"
    out = {}
    for delta, unit in RPE_PROTOCOLS:
        metric = metrics.rpe(path_gt, path_est, delta=delta, unit=unit, rotation=rotation)
        stats = metrics.statistics(metric) if metric is not None else {}
        for statistic in RPE_STATISTICS:
            out[_rpe_key(name, statistic, alignment, delta, unit)] = stats.get(statistic, float("nan"))
    return out


def _evaluate_alignment(
    gt: Trajectory, T_gt: np.ndarray, T_est: np.ndarray, gt_rows: np.ndarray, alignment: str,
    rotation_rpe: dict[str, float],
) -> AlignmentEvaluation:
    path_gt, path_est, applied = metrics.align(T_gt, T_est, alignment)
    ape = metrics.ape_translation(path_gt, path_est)
    rpe = _rpe_stats(path_gt, path_est, alignment, rotation=False)
    rpe.update({key.replace("[none,", f"[{alignment},"): value for key, value in rotation_rpe.items()})
    T_aligned = metrics.poses_of(path_est)
    title = f"APE w.r.t. translation part (m), {alignment} alignment after origin alignment"
    return AlignmentEvaluation(
        alignment=applied,
        T_est_aligned=T_aligned,
        ate=metrics.statistics(ape),
        ate_errors=np.asarray(ape.error, dtype=np.float64),
        rpe=rpe,
        segments=segment_errors(gt.T_world_cam, T_aligned, est_rows=gt_rows),
        ape_result=metrics.ape_result(ape, path_gt, path_est, ref_name="ground truth", est_name="estimate", title=title),
    )


def evaluate_trajectory(
    gt: Trajectory,
    est: Trajectory,
    *,
    alignments: Sequence[str] = metrics.ALIGNMENTS,
    snippet_length: int = 5,
    match: str = "frame_id",
    max_time_diff: float = 0.01,
) -> TrajectoryEvaluation:
    """Evaluate an estimated trajectory against ground truth (both ``T_world_cam``, metres).

    Args:
        gt: ground truth, every frame (the devkit measures segment lengths on it).
        est: estimate; may skip frames.
        alignments: any of ``none``, ``se3``, ``sim3``, ``scale``.
        snippet_length: frames per snippet of the snippet ATE (5 in SfMLearner and the paper).
        match: ``"frame_id"`` (KITTI files) or ``"timestamp"`` (TUM files).
        max_time_diff: seconds, for timestamp matching.
    """
    unknown = [a for a in alignments if a not in metrics.ALIGNMENTS]
    if unknown:
        raise ValueError(f"unknown alignment {unknown[0]!r}; one of {', '.join(metrics.ALIGNMENTS)}")
    gt_rows, est_rows = match_frames(gt, est, by=match, max_time_diff=max_time_diff)
    if len(gt_rows) < 3:
        raise TrajectoryFileError(
            f"only {len(gt_rows)} frames of the estimate match the ground truth (by {match}); at least 3 needed"
        )
    T_gt = metrics.origin_aligned(gt.T_world_cam[gt_rows])
    T_est = metrics.origin_aligned(est.T_world_cam[est_rows])
    # Alignments multiply on the left by a similarity: relative rotations, hence the rotation RPE,
    # are the same under all of them (evo's SO(3) logarithm is slow, so it is computed once).
    path_gt, path_est, _ = metrics.align(T_gt, T_est, "none")
    rotation_rpe = _rpe_stats(path_gt, path_est, "none", rotation=True)
    results = {}
    for name in alignments:
        try:
            results[name] = _evaluate_alignment(gt, T_gt, T_est, gt_rows, name, rotation_rpe)
        except GeometryException as exc:
            log.warning("no %s alignment: %s (are the positions collinear?); its numbers are left out", name, exc)
    centres, scales = metrics.windowed_sim3_scale(T_gt, T_est, window_m=SCALE_DRIFT_WINDOW_M)
    return TrajectoryEvaluation(
        matched_by=match,
        gt_rows=gt_rows,
        est_rows=est_rows,
        T_gt=T_gt,
        num_gt_poses=len(gt),
        num_est_poses=len(est),
        gt_path_length_m=float(np.linalg.norm(np.diff(T_gt[:, :3, 3], axis=0), axis=1).sum()),
        alignments=results,
        snippet=snippet_ate(T_gt, T_est, frame_ids=gt_rows, length=snippet_length),
        scale_drift_distance_m=centres,
        scale_drift=scales,
    )
