"""Console-script entry points: lazy imports, and known errors become one line and exit 1."""

from __future__ import annotations

import importlib
import logging
import sys
from collections.abc import Callable

from vo.errors import VoError


def _launch(module: str, argv: list[str] | None = None) -> int:
    """Import ``module`` and call its ``main(argv)``; report :class:`VoError` without a traceback."""
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    try:
        main: Callable[[list[str] | None], int | None] = importlib.import_module(module).main
        return int(main(argv) or 0)
    except VoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


def run() -> None:
    sys.exit(_launch("vo.cli.run"))


def eval_traj() -> None:
    sys.exit(_launch("vo.cli.eval"))


def report() -> None:
    sys.exit(_launch("vo.cli.report"))


def synth() -> None:
    sys.exit(_launch("vo.cli.synth"))
