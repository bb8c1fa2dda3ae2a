"""Trajectory evaluation: evo ATE/RPE under four alignments, KITTI devkit t_err/r_err, snippet ATE.

See ``docs/evaluation.md`` for the protocols and how they relate to published numbers.
"""

from vo.eval.evaluate import AlignmentEvaluation, TrajectoryEvaluation, evaluate_trajectory, match_frames
from vo.eval.inputs import read_pair
from vo.eval.metrics import ALIGNMENTS

__all__ = [
    "ALIGNMENTS",
    "AlignmentEvaluation",
    "TrajectoryEvaluation",
    "evaluate_trajectory",
    "match_frames",
    "read_pair",
]
