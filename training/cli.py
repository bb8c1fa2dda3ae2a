"""Console scripts of the training package: ``vo-train``, ``vo-prepare``, ``vo-eval-depth``.

Each imports its command module lazily through ``vo.cli.entry_points._launch``, which turns the
project's errors into one line and exit status 1.

``ATEN_CPU_CAPABILITY`` is set to ``avx2`` (unless the user set it) before torch is imported:
torch reads it once at load time, and on AVX-512 CPUs some torch builds dispatch ELU (the
Depth-CNN's activation) to a much slower AVX-512 kernel. ``tools/bench_elu_dispatch.py``
measures both settings on the machine at hand.
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("ATEN_CPU_CAPABILITY", "avx2")

from vo.cli.entry_points import _launch  # noqa: E402  (after the environment variable, before torch)


def main(argv: list[str] | None = None) -> None:
    """``vo-train``."""
    sys.exit(_launch("training.cli_train", argv))


def prepare(argv: list[str] | None = None) -> None:
    """``vo-prepare``."""
    sys.exit(_launch("training.cli_prepare", argv))


def eval_depth(argv: list[str] | None = None) -> None:
    """``vo-eval-depth``."""
    sys.exit(_launch("training.cli_eval_depth", argv))
