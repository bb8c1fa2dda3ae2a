"""Console script ``vo-export`` (lazy import through ``vo.cli.entry_points._launch``).

``ATEN_CPU_CAPABILITY`` is set to ``avx2`` (unless the user set it) before torch is imported:
torch reads it once at load time, and on AVX-512 CPUs some torch builds dispatch ELU (the
Depth-CNN's activation) to a much slower kernel (see ``training/cli.py``).
"""

from __future__ import annotations

import os
import sys

os.environ.setdefault("ATEN_CPU_CAPABILITY", "avx2")

from vo.cli.entry_points import _launch  # noqa: E402  (after the environment variable, before torch)


def main(argv: list[str] | None = None) -> None:
    """``vo-export``."""
    sys.exit(_launch("export.cli_export", argv))
