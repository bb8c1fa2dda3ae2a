"""tools/bench.py: a --tiny run writes every section and its figures; resume, failures, targets, page."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import pytest
from conftest import load_tool, shared_path

REPO = Path(__file__).resolve().parents[1]


def _bench() -> ModuleType:
    return load_tool("bench")


def _has_pycolmap() -> bool:
    return importlib.util.find_spec("pycolmap") is not None


@pytest.mark.slow
@pytest.mark.shared
def test_tiny_run_writes_every_section_and_resumes(tmp_path: Path) -> None:
    shared_path("kitti")
    shared_path("kitti_gt_poses")
    page, doc_path = tmp_path / "BENCH.md", tmp_path / "bench.json"
    cmd = [sys.executable, str(REPO / "tools" / "bench.py"), "--tiny", "--threads", "1", "--out", str(page),
           "--json", str(doc_path), "--cache", str(tmp_path / "cache")]
    done = subprocess.run(cmd, capture_output=True, text=True, cwd=REPO, check=False)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    bench = _bench()
    doc = json.loads(doc_path.read_text())
    text = page.read_text()
    assert doc["settings"]["name"] == "tiny" and "This is a --tiny run" in text
    assert doc["machine"]["cpu"]["cores"] >= 1 and "AVX2" in text and doc["machine"]["git_revision"] in text
    for name in bench.SECTIONS:
        assert doc["sections"][name]["status"] == "ok", doc["sections"][name].get("error")
        assert f"## {bench.TITLES[name]}" in text
    fig = {name: doc["sections"][name]["figures"] for name in bench.SECTIONS}

    real, *synthetic = fig["colmap"]["datasets"]
    assert real["kind"] == "real" and real["frames"] == 17 and len(synthetic) == 1
    for dataset in fig["colmap"]["datasets"]:
        rows = {(r["depth"], r["ba"]) for r in dataset["vo_run"]}
        depths = {"model", "stereo"} | ({"gt"} if dataset["kind"] == "synthetic" else set())
        assert rows == {(d, ba) for d in depths for ba in (False, True)}
        assert all(r["ate_sim3_m"] is not None and r["fps_wall"] > 0 for r in dataset["vo_run"])
    if _has_pycolmap():
        colmap = real["colmap"]
        assert colmap["images"] == 3 and colmap["registered"] + len(colmap["unregistered_ids"]) == 3
        assert colmap["wall_s"] > 0 and "COLMAP, every 8th frame" in text
    else:
        assert real["colmap"] is None and "pycolmap is not installed: COLMAP was not run" in text

    sets = {s["name"]: s for s in fig["dvo"]["sets"]}
    synth = sets["synthetic world 00 (ground-truth depth)"]
    assert synth["pairs"] == 2 and synth["ratios"][bench.O3D_DEFAULT]["wall"] > 0
    assert {r["size"] for r in fig["depth"]["rows"]} == {"416x128", "1242x375"}
    assert all(r["torch_ms"] > 0 and r["int8_ms"] > 0 for r in fig["depth"]["rows"])
    assert [v["name"] for v in fig["depth"]["shipped"]][0] == "fp32"
    runs = fig["run"]["runs"]
    assert [r["frames"] for r in runs] == [10, 20]
    assert all(50 < r["peak_rss_mb"] < 4000 and r["fps_per_stage"]["depth"] > 0 for r in runs)
    assert {(r["config"], r["batch"]) for r in fig["train"]["rows"]} == {(c, 1) for c in ("posecnn", "ddvo", "hybrid")}
    for row in fig["train"]["rows"]:
        assert row["samples_per_s"] > 0 and row["depth_net_ms"] > 0
        assert (row["ddvo_ms"] > 0) == (row["pose"] != "posecnn")
    assert [r["frames"] for r in fig["graph"]["rows"]] == [100, 200]
    assert all(r["final_batch_ms"] > 0 for r in fig["graph"]["rows"])

    statuses = {t["target"]: t["status"] for t in doc["targets"]}
    assert len(statuses) == 4 and set(statuses.values()) <= {"met", "not met", "not measured"}
    assert f"**{doc['targets'][0]['status']}**: {doc['targets'][0]['target']}" in text

    again = subprocess.run([*cmd, "--resume"], capture_output=True, text=True, cwd=REPO, check=False)
    assert again.returncode == 0 and "resuming: 6 sections kept" in again.stdout and ", 0 to run" in again.stdout
    assert json.loads(doc_path.read_text())["sections"] == doc["sections"]


def test_a_failed_section_is_recorded_and_the_run_goes_on(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    bench = _bench()

    def broken(ctx: object) -> dict:
        raise ValueError("no such sequence")

    monkeypatch.setitem(bench.SECTION_FUNCTIONS, "dvo", broken)
    monkeypatch.setitem(bench.SECTION_FUNCTIONS, "graph", lambda ctx: {"rows": [], "window": 1, "trajectory": "x"})
    page, doc_path = tmp_path / "B.md", tmp_path / "B.json"
    args = ["--tiny", "--sections", "dvo", "graph", "--out", str(page), "--json", str(doc_path)]
    assert bench.main(args) == 1
    doc = json.loads(doc_path.read_text())
    assert doc["sections"]["dvo"]["status"] == "failed"
    assert doc["sections"]["dvo"]["error"] == "ValueError: no such sequence"
    assert doc["sections"]["graph"]["status"] == "ok" and "colmap" not in doc["sections"]
    text = page.read_text()
    assert "**Failed**: `ValueError: no such sequence`" in text and "Not run (not among `--sections`" in text
    monkeypatch.setitem(bench.SECTION_FUNCTIONS, "dvo", lambda ctx: {"sets": [], "repeats": 1, "config": {}})
    assert bench.main([*args[:1], "--resume", *args[1:]]) == 0  # only the failed section runs again
    assert json.loads(doc_path.read_text())["sections"]["graph"] == doc["sections"]["graph"]


def _doc(bench: ModuleType, **figures: dict) -> dict:
    return {"sections": {name: {"status": "ok", "figures": fig} for name, fig in figures.items()}}


def _run_row(frames: int, fps: float, rss: float) -> dict:
    ms = {"read": 5.0, "depth": 20.0, "tracking": 1e3 / fps - 25.0}
    return {"frames": frames, "fps_loop": fps, "peak_rss_mb": rss, "ms_per_frame": ms}


def test_targets_come_from_the_figures() -> None:
    bench = _bench()
    met = bench.evaluate_targets(_doc(bench, run={"runs": [_run_row(100, 25.0, 300.0), _run_row(4541, 24.0, 380.0)]}))
    assert [t["status"] for t in met] == ["met", "not measured", "not measured", "met"]
    missed = bench.evaluate_targets(_doc(bench, run={"runs": [_run_row(100, 10.0, 300.0), _run_row(4541, 12.0, 500.0)]}))
    fps, _, _, memory = missed
    assert fps["status"] == "not met" and "tracking 75.0 ms/frame" in fps["where_time_goes"]
    assert "needs 50 ms/frame and takes 100.0: 50.0 ms/frame less" in fps["would_close"]
    assert memory["status"] == "not met" and "+200 MB" in memory["figures"]
    prefetched = _run_row(100, 10.0, 300.0)
    prefetched["ms_per_frame"]["wait"] = 2.0  # read and depth ran in the worker thread beside the loop
    fps = bench.evaluate_targets(_doc(bench, run={"runs": [prefetched]}))[0]
    assert "needs 50 ms/frame and takes 77.0" in fps["would_close"]
    assert "worker thread: depth 20.0 ms/frame, read 5.0 ms/frame" in fps["where_time_goes"]

    real = {"kind": "real", "frames": 51, "colmap": {"ate_sim3_m": 0.02, "fps": 0.5}, "vo_run": [
        {"depth": "stereo", "ba": False, "ate_sim3_m": 0.03, "fps_wall": 30.0, "wall_s": 1.7, "frames": 51,
         "timings_s": {"depth": 0.5, "tracking": 1.0, "total": 1.6}},
        {"depth": "model", "ba": False, "ate_sim3_m": 0.5, "fps_wall": 40.0, "wall_s": 1.3, "frames": 51,
         "timings_s": {"depth": 0.3, "tracking": 0.9, "total": 1.2}}]}
    colmap = bench.target_colmap(_doc(bench, colmap={"pycolmap": "4.2.1", "datasets": [real]}))
    assert colmap["status"] == "met" and "met by stereo BA off" in colmap["figures"]
    real["vo_run"][0] |= {"fps_wall": 20.0, "wall_s": 2.55}
    colmap = bench.target_colmap(_doc(bench, colmap={"pycolmap": "4.2.1", "datasets": [real]}))
    assert colmap["status"] == "not met" and "wall time must fall to 2.04 s" in colmap["would_close"]
    absent = bench.target_colmap(_doc(bench, colmap={"pycolmap": None, "datasets": [real | {"colmap": None}]}))
    assert absent["status"] == "not measured" and "pycolmap is not installed" in absent["figures"]


def test_page_says_when_pycolmap_is_not_installed() -> None:
    bench = _bench()
    real = {"name": "KITTI 06", "kind": "real", "frames": 51, "path_m": 59.9, "stride": 1, "colmap": None,
            "vo_run": [{"depth": "stereo", "ba": False, "ate_sim3_m": 0.038, "tracked": 51, "frames": 51,
                        "wall_s": 2.0, "fps_wall": 25.5, "fps_loop": 30.0, "timings_s": {"depth": 0.5, "total": 1.8}}]}
    lines = bench.page_colmap({"pycolmap": None, "datasets": [real], "reference": bench.COLMAP_REFERENCE,
                               "threads": 2})
    text = "\n".join(lines)
    assert "**pycolmap is not installed: COLMAP was not run.**" in text and "pip install" in text
    assert "| KITTI 06 | vo-run stereo, BA off | 0.0380 | 51/51 tracked |" in text
