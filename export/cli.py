"""Console script ``vo-export`` (lazy import through ``vo.cli.entry_points._launch``)."""

from __future__ import annotations

import sys

from vo.cli.entry_points import _launch


def main(argv: list[str] | None = None) -> None:
    """``vo-export``."""
    sys.exit(_launch("export.cli_export", argv))
