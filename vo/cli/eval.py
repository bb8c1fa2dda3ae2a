"""``vo-eval``: every trajectory metric of an estimate against ground truth, printed and as JSON."""

from __future__ import annotations

import argparse
import json

from vo.eval import ALIGNMENTS, evaluate_trajectory, read_pair
from vo.trajectory_io import atomic_write_text


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vo-eval",
        description=(
            "Evaluate an estimated trajectory: ATE and RPE (evo), KITTI devkit t_err/r_err and the "
            "5-frame snippet ATE, each under the chosen alignments. See docs/evaluation.md."
        ),
    )
    parser.add_argument("--gt", required=True, help="ground-truth trajectory file (KITTI or TUM)")
    parser.add_argument(
        "--est",
        required=True,
        help="estimated trajectory file: KITTI (12 numbers a row, or 13 with a leading frame index when "
        "frames are skipped) or TUM (matched to the ground truth by timestamp)",
    )
    parser.add_argument(
        "--align",
        choices=(*ALIGNMENTS, "all"),
        default="all",
        help="alignment of the estimate after its first pose is put on the ground truth's: none, se3 "
        "(Umeyama), sim3 (Umeyama with scale), scale (least-squares scale only, as kitti-odom-eval), "
        "or all four (default)",
    )
    parser.add_argument(
        "--format",
        choices=("auto", "kitti", "tum"),
        default="auto",
        help="file format of both files; auto (default) decides per file from the number of values a row",
    )
    parser.add_argument(
        "--max-time-diff",
        type=float,
        default=0.01,
        help="largest timestamp difference in seconds when matching TUM files (default 0.01)",
    )
    parser.add_argument("--json", metavar="OUT", help="also write every number, named by protocol, to this JSON file")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    gt, est, match = read_pair(args.gt, args.est, fmt=args.format)
    alignments = ALIGNMENTS if args.align == "all" else (args.align,)
    evaluation = evaluate_trajectory(gt, est, alignments=alignments, match=match, max_time_diff=args.max_time_diff)
    print(evaluation.format_table())
    if args.json:
        result = {"gt": args.gt, "est": args.est, **evaluation.to_dict()}
        atomic_write_text(args.json, json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0
