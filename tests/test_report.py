"""vo-report on run folders written here (the contract's "Run outputs" layout), rendered in Chromium."""

from __future__ import annotations

import base64
import html
import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from vo.cli import report as report_cli
from vo.errors import DataError
from vo.eval import evaluate_trajectory
from vo.geometry import make_pose, se3_exp
from vo.trajectory_io import read_kitti, write_kitti

FRAMES = 320


def _rot_y(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def synthetic_gt(frames: int = FRAMES) -> np.ndarray:
    """A car-like path in the x-z plane, about 1 m a frame, turning left then right (T_world_cam)."""
    headings = np.cumsum(0.02 * np.sin(np.linspace(0.0, 2.0 * np.pi, frames)))
    positions = np.zeros((frames, 3))
    for k in range(1, frames):
        positions[k] = positions[k - 1] + np.array([np.sin(headings[k]), 0.0, np.cos(headings[k])])
    return np.stack([make_pose(_rot_y(h), p) for h, p in zip(headings, positions, strict=True)])


def noisy_estimate(T_gt: np.ndarray, rng: np.random.Generator, sigma: float, scale: float) -> np.ndarray:
    """Chain the ground truth's relative motions with twist noise ``sigma``; translations scaled."""
    T_est = [np.eye(4)]
    for k in range(1, len(T_gt)):
        delta = np.linalg.inv(T_gt[k - 1]) @ T_gt[k] @ se3_exp(rng.normal(0.0, sigma, 6))
        delta[:3, 3] *= scale
        T_est.append(T_est[-1] @ delta)
    return np.stack(T_est)


def write_run(folder: Path, T_gt: np.ndarray, T_est: np.ndarray, *, depth: str, failed: set[int]) -> None:
    """A vo-run output folder: 07.txt, 07_gt.txt, 07_raw.txt, run.json (contract schema)."""
    folder.mkdir(parents=True)
    write_kitti(folder / "07_gt.txt", T_gt)
    write_kitti(folder / "07.txt", T_est)
    write_kitti(folder / "07_raw.txt", T_est)
    frames = [
        {"index": k, "timestamp": 0.1 * k, "keyframe": k % 5 == 0, "dvo_ok": k not in failed, "scale": None,
         "in_view": 0.9, "photometric_error": 4.0}
        for k in range(len(T_est))
    ]
    info = {
        "sequence": "07", "dataset": "synthetic", "camera": 2, "depth": depth,
        "config": {"tracking": {"dvo": {"levels": 5}}, "graph": {"enabled": True}},
        "git_revision": "0123abc", "environment": {"python": "3.11"},
        "timings_s": {"read": 1.0, "depth": 2.0, "tracking": 3.0, "graph": 0.5, "output": 0.1, "total": 6.6},
        "fps": 48.5, "num_frames": len(T_est), "frames": frames, "interrupted": False, "evaluation": None,
    }
    (folder / "run.json").write_text(json.dumps(info))


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory) -> tuple[Path, list[Path]]:
    root = tmp_path_factory.mktemp("runs")
    rng = np.random.default_rng(7)
    T_gt = synthetic_gt()
    runs = [root / "run_gt", root / "run_model"]
    write_run(runs[0], T_gt, noisy_estimate(T_gt, rng, 0.002, 1.0), depth="gt", failed={40, 41, 200})
    write_run(runs[1], T_gt, noisy_estimate(T_gt, rng, 0.004, 0.35), depth="model", failed={100})
    out = root / "report"
    assert report_cli.main([str(runs[0]), str(runs[1]), "--out", str(out)]) == 0
    return out, runs


def test_report_files_and_numbers(report_dir):
    out, runs = report_dir
    html_text = (out / "report.html").read_text()
    md_text = (out / "report.md").read_text()
    # Self-contained: every image is a decodable PNG data URI; nothing is fetched from elsewhere.
    sources = re.findall(r"<img src='([^']+)'", html_text)
    assert len(sources) == 5  # trajectories, segment errors, scale drift, one error plot per run
    for source in sources:
        assert source.startswith("data:image/png;base64,")
        assert base64.b64decode(source.split(",", 1)[1])[:8] == b"\x89PNG\r\n\x1a\n"
    assert "http://" not in html_text and "https://" not in html_text
    # The Markdown's figures lie beside it.
    figures = re.findall(r"\]\((figures/[^)]+\.png)\)", md_text)
    assert len(figures) == 5 and all((out / f).stat().st_size > 1000 for f in figures)
    # The numbers in the report are the evaluation's.
    gt = read_kitti(runs[1] / "07_gt.txt")
    ev = evaluate_trajectory(gt, read_kitti(runs[1] / "07.txt")).to_dict()
    row = next(line for line in md_text.splitlines() if line.startswith("| run_model (depth=model) |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[1] == f"{ev['kitti_t_err_pct[se3]']:.4f}"
    assert cells[5] == f"{ev['ate_rmse_m[sim3]']:.4f}"
    assert cells[9] == "1"  # DVO failures
    # The scale-0.35 run is far worse without scale, and Sim(3) recovers its scale.
    assert ev["kitti_t_err_pct[se3]"] > 30.0 > ev["kitti_t_err_pct[sim3]"]
    assert ev["align_scale[sim3]"] == pytest.approx(1 / 0.35, rel=0.05)
    for text in ("DVO failures: 3 of 320 frames (frames 40, 41, 200)", "tracking", '"levels": 5', "48.50"):
        assert text in md_text
        assert html.escape(text) in html_text


def test_evo_result_files_load(report_dir):
    from evo.tools.file_interface import load_res_file

    out, runs = report_dir
    zips = sorted((out / "evo").glob("*.zip"))
    assert len(zips) == 2 * 2 * 4  # runs x (final, raw) x alignments
    result = load_res_file(out / "evo" / "07_run_gt_depth_gt_ape_se3.zip")
    ev = evaluate_trajectory(read_kitti(runs[0] / "07_gt.txt"), read_kitti(runs[0] / "07.txt"), alignments=("se3",))
    assert result.stats["rmse"] == pytest.approx(ev.alignments["se3"].ate["rmse"], rel=1e-12)
    assert result.info["est_name"] == "run_gt (depth=gt) [se3]"


def _chromium(*args: str, tmp: Path) -> subprocess.CompletedProcess:
    command = [
        "chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={tmp / 'profile'}",
        "--virtual-time-budget=5000", *args,
    ]
    return subprocess.run(command, capture_output=True, text=True, timeout=60, check=False)


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium not on PATH (apt-get install -y chromium)")
def test_report_renders_in_headless_chromium(report_dir, tmp_path):
    out, _ = report_dir
    # A copy with a probe script: after load, the title says how many images decoded.
    probe = (
        "<script>window.addEventListener('load', () => { const imgs = Array.from(document.images);"
        " document.title = 'IMAGES ' + imgs.length + ' DECODED ' +"
        " imgs.filter(i => i.complete && i.naturalWidth > 0).length; });</script>"
    )
    probed = out / "probe.html"
    probed.write_text((out / "report.html").read_text().replace("</body>", probe + "</body>"))
    dom = _chromium("--dump-dom", probed.as_uri(), tmp=tmp_path)
    probed.unlink()
    match = re.search(r"<title>IMAGES (\d+) DECODED (\d+)</title>", dom.stdout)
    assert match, f"chromium did not run the probe: rc={dom.returncode} {dom.stderr[-2000:]}"
    assert match.group(1) == match.group(2) == "5"
    shot = tmp_path / "report.png"
    _chromium(f"--screenshot={shot}", "--window-size=1400,2400", (out / "report.html").as_uri(), tmp=tmp_path)
    assert shot.exists() and shot.stat().st_size > 20000
    from matplotlib.image import imread

    pixels = imread(shot)
    assert pixels.std() > 0.05  # not a blank page
    shutil.copy(shot, out / "screenshot.png")


def test_single_run_without_raw_goes_to_run_report_folder(tmp_path):
    T_gt = synthetic_gt(120)
    run = tmp_path / "only"
    write_run(run, T_gt, noisy_estimate(T_gt, np.random.default_rng(3), 0.002, 1.0), depth="stereo", failed=set())
    (run / "07_raw.txt").unlink()
    assert report_cli.main([str(run)]) == 0
    md_text = (run / "report" / "report.md").read_text()
    assert "raw, before pose graph" not in md_text and "DVO failures: 0 of 120 frames." in md_text
    assert len(list((run / "report" / "evo").glob("*.zip"))) == 4


def test_folder_without_run_json_is_a_clear_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataError, match=r"empty: no run.json"):
        report_cli.main([str(tmp_path / "empty")])
