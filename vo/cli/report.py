"""``vo-report``: an HTML and Markdown report of one or several ``vo-run`` output folders."""

from __future__ import annotations

import argparse
from pathlib import Path

from tqdm import tqdm

from vo.eval.report import write_report
from vo.eval.runs import load_run


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vo-report",
        description=(
            "Evaluate vo-run output folders (NN.txt, NN_gt.txt, optional NN_raw.txt, run.json) and write "
            "report.html (self-contained), report.md with figures/*.png, and evo result files evo/*.zip "
            "(compare them with evo_res). Several runs of the same sequence share one table and one plot."
        ),
    )
    parser.add_argument("runs", nargs="+", metavar="RUN_DIR", help="vo-run output folder(s)")
    parser.add_argument(
        "--out",
        metavar="DIR",
        help="folder to write the report into (default: RUN_DIR/report for one run, ./report for several)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Path(args.out) if args.out else (Path(args.runs[0]) / "report" if len(args.runs) == 1 else Path("report"))
    runs = [load_run(folder) for folder in tqdm(args.runs, desc="evaluating runs", unit="run")]
    files = write_report(runs, out)
    print(f"wrote {files.html}")
    print(f"wrote {files.markdown} ({len(files.figures)} figures)")
    print(f"wrote {len(files.evo_results)} evo result files in {out / 'evo'}")
    return 0
