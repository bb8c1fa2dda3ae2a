"""tools/resolution_study.py: every variant trains at its own size and width on the same budget, is exported
and measured, and the page picks the best trade-off by its stated rule (a slow variant cannot win)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tools"))

import resolution_study  # noqa: E402


def test_budget_changes_only_the_size_and_the_width() -> None:
    args = resolution_study.build_parser().parse_args(["--steps", "700"])
    small = resolution_study.budget_of(resolution_study.VARIANTS["208x64-w0.25"], args)
    large = resolution_study.budget_of(resolution_study.VARIANTS["416x128-w0.5"], args)
    assert (large.width, large.height, large.depth_width, large.steps) == (416, 128, 0.5, 700)
    differ = {k for k, v in vars(small).items() if vars(large)[k] != v}
    assert differ == {"width", "height", "depth_width"}
    overrides = large.overrides(Path("/data/kitti_raw"))
    assert "data.width=416" in overrides and "data.height=128" in overrides and "model.width=0.5" in overrides
    assert "mix.share=0.3" in overrides


@pytest.mark.slow
def test_quick_study_trains_each_size_exports_measures_and_writes_the_page(tmp_path: Path) -> None:
    out = tmp_path / "RESOLUTION.md"
    argv = ["--quick", "--variants", "208x64-w0.25", "416x128-w0.25", "--cases", "worlds", "--no-progress",
            "--runs", str(tmp_path / "runs"), "--results", str(tmp_path / "results"), "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(REPO), "VO_CACHE_DIR": str(tmp_path / "cache")}
    proc = subprocess.run([sys.executable, str(REPO / "tools" / "resolution_study.py"), *argv], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-1500:] + proc.stderr[-2500:]
    from vo.depth.onnx_model import OnnxDepthSource

    for name, size in (("208x64-w0.25", (208, 64)), ("416x128-w0.25", (416, 128))):
        model = OnnxDepthSource(tmp_path / "runs" / name / "model.onnx")
        assert model.input_size == size, name  # trained (and exported) at its own size
        doc = json.loads((tmp_path / "results" / f"{name}__worlds.json").read_text())
        row = doc["result"]["rows"][0]
        assert row["images"] >= 1 and row["constant"]["abs_rel"] > 0 and doc["extra"]["steps"] == 6
    text = out.read_text()
    assert "| 208x64-w0.25 |" in text
    assert "| 416x128-w0.25 |" in text and "Quick setting" in text
    # A second run reuses the kept training and measurements: nothing is trained or measured again.
    again = subprocess.run([sys.executable, str(REPO / "tools" / "resolution_study.py"), *argv], cwd=REPO, env=env,
                           capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and ": worlds ..." not in again.stdout, again.stdout[-1500:]


def _doc(name: str, case: str, result: dict, steps: int = 100) -> dict:
    return {"model": name, "model_path": f"/m/{name}.onnx", "case": case, "result": result,
            "extra": {"steps": steps, "train_s": 50.0, "params_m": 2.0}}


def _depth(model: float, constant: float) -> dict:
    return {"model": {"abs_rel": model}, "constant": {"abs_rel": constant}}


def test_the_verdict_takes_the_best_score_among_the_fast_variants(tmp_path: Path) -> None:
    results = tmp_path / "results"
    results.mkdir()
    figures = {  # name: (real06, object, loop frames/s)
        "208x64-w0.25": (0.50, 0.30, 30.0),
        "416x128-w0.25": (0.30, 0.20, 12.0),  # the best depth, but too slow: it must not win
        "208x64-w0.5": (0.45, 0.28, 22.0),
    }
    for name, (r06, obj, fps) in figures.items():
        docs = {"real06": _depth(r06, 0.56), "object": _depth(obj, 0.36),
                "worlds": {"rows": [_depth(0.15, 0.4), _depth(0.17, 0.45)]},
                "run06": {"rows": [{"ba": False, "ate_sim3_m": 1.0, "frames_per_s": fps - 2, "loop_fps": fps,
                                    "depth_ms": 7.0}, {"ba": True, "ate_sim3_m": 0.9, "frames_per_s": 5.0,
                                                       "loop_fps": 6.0, "depth_ms": 7.0}]}}
        for case, result in docs.items():
            (results / f"{name}__{case}.json").write_text(json.dumps(_doc(name, case, result)))
    out = tmp_path / "page.md"
    args = resolution_study.build_parser().parse_args(
        ["page", "--results", str(results), "--runs", str(tmp_path / "runs"), "--out", str(out)])
    resolution_study.page([resolution_study.VARIANTS[n] for n in figures], args)
    text = out.read_text()
    assert "Best trade-off at this budget: **208x64-w0.5**." in text
    assert "| 416x128-w0.25 | 2.00 M | 0.50 | 0.300 (0.560) | 0.200 (0.360) | 0.160 / 0.170 (0.425) | 1.000 / 0.900 | 12.0 / 6.0 | 7.0 |" in text
    assert "- 416x128-w0.25: score 0.546 (1 = a constant depth), misses 20 frames/s" in text


def test_page_without_measurements_says_what_to_run(tmp_path: Path) -> None:
    args = resolution_study.build_parser().parse_args(
        ["page", "--results", str(tmp_path), "--runs", str(tmp_path), "--out", str(tmp_path / "p.md")])
    with pytest.raises(SystemExit, match="run `measure` first"):
        resolution_study.page([resolution_study.VARIANTS["208x64-w0.25"]], args)
