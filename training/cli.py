"""Console scripts of the training package: ``vo-train``, ``vo-prepare``, ``vo-eval-depth``, ``vo-adapt``.

Each imports its command module lazily through ``vo.cli.entry_points._launch``, which turns the
project's errors into one line and exit status 1.

On some AVX-512 CPUs torch dispatches ELU (the Depth-CNN's activation) to a much slower kernel;
``tools/bench_elu_dispatch.py`` measures both dispatches on the machine at hand, and where AVX2
wins, ``export ATEN_CPU_CAPABILITY=avx2`` before training. It is not forced: on the machine this
was developed on, AVX-512 was the faster one (DepthNet step 0.107 s vs 0.153 s, ELU x1.8).
"""

from __future__ import annotations

import sys

from vo.cli.entry_points import _launch


def main(argv: list[str] | None = None) -> None:
    """``vo-train``."""
    sys.exit(_launch("training.cli_train", argv))


def prepare(argv: list[str] | None = None) -> None:
    """``vo-prepare``."""
    sys.exit(_launch("training.cli_prepare", argv))


def eval_depth(argv: list[str] | None = None) -> None:
    """``vo-eval-depth``."""
    sys.exit(_launch("training.cli_eval_depth", argv))


def adapt(argv: list[str] | None = None) -> None:
    """``vo-adapt``."""
    sys.exit(_launch("training.cli_adapt", argv))
