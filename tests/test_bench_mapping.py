"""tools/bench_mapping.py: the poor-prior depth sources, a small run with resume, and the targets."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

from tests.conftest import load_tool
from vo.data.frame import Frame

REPO = Path(__file__).resolve().parents[1]
K = np.array([[245.0, 0.0, 208.0], [0.0, 245.0, 64.0], [0.0, 0.0, 1.0]])


def _tool() -> ModuleType:
    return load_tool("bench_mapping")


def _frame(index: int, depth: np.ndarray | None = None) -> Frame:
    return Frame(index=index, timestamp=0.1 * index, image=np.zeros((128, 416), np.uint8), K=K, depth=depth)


def test_the_plane_prior_is_a_ground_plane_with_a_constant_inverse_depth_slope() -> None:
    tool = _tool()
    d = tool.PlaneDepthSource().predict(_frame(0)).depth
    assert d.shape == (128, 416) and np.all(d > 0) and np.all(d == d[:, :1])  # one value per row
    rows = np.arange(80, 128)  # well below the horizon (cy = 64), above the 80 m cap
    inv = 1.0 / d[rows, 0]
    slope = np.diff(inv)
    assert slope == pytest.approx(np.full_like(slope, 1.0 / (tool.CAMERA_HEIGHT_M * K[1, 1])), rel=1e-4)
    assert d[:64, 0].max() == pytest.approx(tool.PLANE_FAR_M)  # the horizon and above: far


def test_the_perfect_network_is_the_rendered_depth_as_relative_unit_depth() -> None:
    tool = _tool()
    g = np.full((128, 416), 10.0, np.float32)
    g[:5] = 0.0
    source = tool._depth_source("relative-gt", 0.3, 1, False)
    d = source.predict(_frame(3, g))
    assert source.name == "relative-gt" and not d.metric
    np.testing.assert_array_equal(d.depth, g)  # no noise, whatever --noise says


def test_the_noisy_prior_has_the_asked_noise_and_is_the_same_for_a_frame() -> None:
    tool = _tool()
    g = np.full((128, 416), 10.0, np.float32)
    g[:5] = 0.0  # no depth stays no depth
    source = tool.NoisyGtDepthSource(0.3)
    a, b = source.predict(_frame(7, g)), source.predict(_frame(7, g))
    c = source.predict(_frame(8, g))
    assert not a.metric and np.array_equal(a.depth, b.depth) and not np.array_equal(a.depth, c.depth)
    assert np.all(a.depth[:5] == 0)
    log_ratio = np.log(a.depth[5:] / 10.0)
    assert log_ratio.std() == pytest.approx(0.3, rel=0.03) and abs(log_ratio.mean()) < 0.01


def test_targets_are_judged_from_the_figures() -> None:
    tool = _tool()

    def row(ate: float, fps: float = 30.0) -> dict:
        return {"ate_sim3_m": ate, "fps": fps}

    results = {"01/gt/off": row(0.01), "01/gt/ba": row(0.0105), "01/model/off": row(0.5), "01/model/ba": row(0.025, 21.0),
               "real/model/ba": row(0.09, 19.0), "real/model/off": row(1.0), "real/stereo/off": row(0.04),
               "real/stereo/ba": row(0.05)}
    text = "\n".join(tool.targets(results, ["01"], True, ["off", "ba"]))
    assert "within 3x of `--depth gt` without: **met** (ratio per world: 01 2.5x)" in text
    assert "under 0.1 m: **met** (0.090 m" in text
    assert "within 1.1x): **not met**" in text and "real stereo 1.25x" in text
    assert "20 frames/s end to end with BA and the shipped model: **not met**" in text
    del results["01/gt/off"]
    assert "without: not measured" in "\n".join(tool.targets(results, ["01"], True, ["off", "ba"]))


@pytest.mark.slow
def test_a_small_run_writes_the_page_and_resumes(tmp_path: Path) -> None:
    page, doc, work = tmp_path / "M.md", tmp_path / "m.json", tmp_path / "work"
    cmd = [sys.executable, str(REPO / "tools" / "bench_mapping.py"), "--worlds", "01", "--noise-worlds", "01", "--perfect-worlds", "01",
           "--frames", "12", "--no-real", "--threads", "1", "--cache", str(tmp_path / "cache"), "--work", str(work),
           "--page", str(page), "--json", str(doc)]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads(doc.read_text())["results"]
    assert set(results) == {f"01/{d}/{v}" for d in ("model", "gt", "relative-gt", "noisy-gt") for v in ("off", "ba")}
    assert all(r["frames"] == 12 and np.isfinite(r["ate_sim3_m"]) for r in results.values())
    assert results["01/gt/ba"]["ba_keyframes"] > 0 and results["01/gt/off"]["ba_keyframes"] is None
    assert "## Targets" in page.read_text() and "| 01 | noisy-gt | ba |" in page.read_text()
    (work / "01__gt__ba.json").unlink()  # resume: only the missing run is done again
    stamp = {p.name: p.stat().st_mtime_ns for p in work.iterdir()}
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, check=False)
    assert done.returncode == 0, done.stderr[-2000:]
    assert {p.name: p.stat().st_mtime_ns for p in work.iterdir() if p.name in stamp} == stamp
    assert (work / "01__gt__ba.json").is_file()


def test_findings_summarise_each_depth_and_marginalisation() -> None:
    tool = _tool()

    def row(ate: float, snippet: float) -> dict:
        return {"ate_sim3_m": ate, "snippet_ate_m": snippet}

    results = {"01/model/off": row(0.4, 0.02), "01/model/ba": row(0.2, 0.01), "01/model/marg": row(0.1, 0.01),
               "02/model/off": row(1.0, 0.02), "02/model/ba": row(2.0, 0.01), "02/model/marg": row(2.0, 0.01)}
    text = "\n".join(tool.findings(results, ["off", "ba", "marg"]))
    assert "`--depth model`, BA against the front end alone: ATE geometric mean x1.00 (01 x0.50, 02 x2.00)" in text
    assert "snippet ATE geometric mean x0.50" in text
    assert "Marginalisation (`marg` against `ba`), `--depth model`: ATE geometric mean x0.71 (01 x0.50, 02 x1.00)" in text
