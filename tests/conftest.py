"""Shared fixtures: the real data in ../shared/data, an isolated $HOME, fixed seeds."""

from __future__ import annotations

import importlib.util
import os
import sys
import tempfile
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

# Libraries that write into $HOME on first use (matplotlib, evo, rerun, onnxruntime) get a
# throwaway one, so tests never touch the user's home.
_HOME = tempfile.mkdtemp(prefix="vo-tests-home-")
os.environ["HOME"] = _HOME
os.environ["MPLCONFIGDIR"] = os.path.join(_HOME, "mpl")
os.environ.setdefault("MPLBACKEND", "Agg")

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"


def load_tool(name: str) -> ModuleType:
    """``tools/<name>.py`` (the tools are scripts, not a package) imported as module ``name``. It
    is registered in ``sys.modules``, where dataclasses look their module up, and ``tools/`` is
    put on the path for the tools that import each other."""
    if str(REPO / "tools") not in sys.path:
        sys.path.insert(0, str(REPO / "tools"))
    spec = importlib.util.spec_from_file_location(name, REPO / "tools" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    spec.loader.exec_module(module)
    return module


def shared_path(*parts: str) -> Path:
    """A path inside ../shared/data; skips the test when it is missing (fails under CI)."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        message = f"real test data not found: {path} (the project expects ../shared beside the checkout)"
        if os.environ.get("CI"):
            pytest.fail(message)
        pytest.skip(message)
    return path


@pytest.fixture
def kitti_root() -> Path:
    """The real KITTI odometry excerpt (sequence 06, cameras 0 and 1, 51 frames)."""
    return shared_path("kitti")


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)
