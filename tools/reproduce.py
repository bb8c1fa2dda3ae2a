"""Reproduce the paper's claims at small scale and write ``docs/REPRODUCTION.md``.

    python tools/reproduce.py all                       # every experiment, then the page
    python tools/reproduce.py scale_collapse table1     # some of them (the page is rewritten after each)
    python tools/reproduce.py all --time-limit 60       # stop cleanly after an hour; run again to go on
    python tools/reproduce.py page                      # only rewrite the page from docs/reproduction/*.json

Experiments (each writes ``docs/reproduction/NAME.json`` and its PNG figures):

- ``scale_collapse``: paper Fig. 3, baseline (no eq. 7) against posecnn, scale anchor off and on.
- ``ddvo_vs_dvo``: supplement Fig. 1, overfitting one clip with DDVO and with its pose detached.
- ``table1``: paper Table 1 at one small budget: baseline, posecnn, ddvo, hybrid (and posecnn+,
  the control with the hybrid's extra steps), on held-out worlds and the real clip 06.
- ``snippets``: the supplement's 5-frame snippet pose protocol with ground-truth, stereo and
  learned depth.
- ``moving_object``: the paper's failure mode, a car moving with the camera, in training and in
  ``vo-run``.

Training runs go to ``runs/repro/NAME`` and are resumed from their newest checkpoint, so an
interrupted or time-limited command goes on where it stopped when run again (exit status 3 says
it stopped for the time limit). Every configuration gets the same budget (``tools/repro/recipe.py``,
``Budget``: stated on the page). The real KITTI raw drive (``../shared/data/kitti_raw``) is part of
the training data and the real clip 06 (``../shared/data/kitti``) of the evaluation; without
``../shared`` use ``--no-real`` (synthetic worlds only; the page says so).
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from repro import ddvo_vs_dvo, moving_object, scale_collapse, snippets, table1  # noqa: E402
from repro.page import write_page  # noqa: E402
from repro.recipe import RESULTS, RUNS, SHARED, Budget, Context, TimeUp, Trainer, quick_budget  # noqa: E402

EXPERIMENTS = {"scale_collapse": scale_collapse, "table1": table1, "ddvo_vs_dvo": ddvo_vs_dvo,
               "snippets": snippets, "moving_object": moving_object}
TIME_UP_EXIT = 3


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tools/reproduce.py", description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter, epilog=__doc__)
    p.add_argument("experiments", nargs="+", metavar="NAME", choices=[*EXPERIMENTS, "all", "page"],
                   help=f"{', '.join(EXPERIMENTS)}, all (in that order), or page (only rewrite the page)")
    p.add_argument("--time-limit", type=float, metavar="MIN",
                   help="stop training after this many minutes (with a checkpoint; run again to go on)")
    p.add_argument("--no-real", action="store_true",
                   help="train on synthetic worlds only and leave the real clip out (for a machine without ../shared)")
    p.add_argument("--kitti-root", type=Path, default=SHARED / "kitti",
                   help="KITTI odometry root holding the real clip 06 (default ../shared/data/kitti)")
    p.add_argument("--real-seqs", nargs="+", default=["06"], metavar="NN",
                   help="KITTI odometry sequences under --kitti-root to evaluate on (camera 0 against SGBM stereo; "
                        "default 06, the shared clip; e.g. 09 10 for the supplement's pose table)")
    p.add_argument("--kitti-raw", type=Path, default=SHARED / "kitti_raw",
                   help="KITTI raw root of the real training drive (default ../shared/data/kitti_raw)")
    p.add_argument("--runs", type=Path, default=RUNS, help="training runs (default runs/repro)")
    p.add_argument("--results", type=Path, default=RESULTS, help="JSON and PNG files (default docs/reproduction)")
    p.add_argument("--page", type=Path, default=None, help="the page (default docs/REPRODUCTION.md beside --results)")
    p.add_argument("--cache", type=Path, default=Path.home() / ".cache" / "ddvo-vo" / "repro",
                   help="where evaluation worlds are rendered once (default ~/.cache/ddvo-vo/repro)")
    p.add_argument("--quick", action="store_true",
                   help="a tiny budget and tiny worlds (the test suite's setting): every code path, figures that "
                        "mean little; never write it over the real results")
    p.add_argument("--no-progress", action="store_true", help="no training progress bars")
    return p


def _check_inputs(args: argparse.Namespace) -> tuple[Path | None, Path | None]:
    if args.no_real:
        return None, None
    needed = [(args.kitti_root / "sequences" / seq, f"the real sequence {seq}") for seq in args.real_seqs]
    missing = [f"{path} ({what})" for path, what in (*needed, (args.kitti_raw, "the real training drive"))
               if not path.exists()]
    if missing:
        raise SystemExit(f"error: not found: {'; '.join(missing)}. Point --kitti-root / --kitti-raw at them, or "
                         "pass --no-real to train on synthetic worlds only")
    return args.kitti_root, args.kitti_raw


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    page = args.page or args.results.parent / "REPRODUCTION.md"
    names = list(EXPERIMENTS) if "all" in args.experiments else [n for n in args.experiments if n != "page"]
    if not names:
        write_page(args.results, page)
        print(f"wrote {page}")
        return 0
    kitti_root, kitti_raw = _check_inputs(args)
    budget = Budget()
    if args.no_real:
        budget = Budget(real_share=0.0)
    if args.quick:
        budget = quick_budget(budget, args.cache / "synthetic")
    trainer = Trainer(budget, real_root=kitti_raw, time_limit_s=None if args.time_limit is None else 60 * args.time_limit,
                      runs=args.runs, progress=not args.no_progress)
    ctx = Context(trainer, args.cache, kitti_root, args.results, args.quick, real_seqs=tuple(args.real_seqs))
    for name in names:
        print(f"== {name}", flush=True)
        try:
            EXPERIMENTS[name].run(ctx)
        except TimeUp as exc:
            write_page(args.results, page)
            print(f"time limit: {exc}; run the same command again to go on (finished runs are kept)")
            return TIME_UP_EXIT
        write_page(args.results, page)
        print(f"wrote {args.results / (name + '.json')} and {page}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
