"""tools/reproduce.py: every experiment runs end to end at the tiny ``--quick`` budget, writes its
JSON, figures and page section, resumes instead of retraining, stops cleanly at a time limit, and
keeps a run the guards stop as a result. Everything trains in child processes (trained in the test
process, a later test's scipy cKDTree segfaulted, see test_adapt.py)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
EXPERIMENTS = ("scale_collapse", "table1", "ddvo_vs_dvo", "snippets", "moving_object")


def _reproduce(work: Path, *args: str, timeout: int = 1500) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO), "VO_CACHE_DIR": str(work / "vo_cache")}
    cmd = [sys.executable, str(REPO / "tools" / "reproduce.py"), *args, "--quick", "--no-real", "--no-progress",
           "--runs", str(work / "runs"), "--results", str(work / "docs" / "reproduction"),
           "--cache", str(work / "cache")]
    return subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    work = tmp_path_factory.mktemp("repro")
    proc = _reproduce(work, "all")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-3000:]
    return work


def test_every_experiment_writes_its_numbers_figures_and_section(quick_run: Path) -> None:
    results = quick_run / "docs" / "reproduction"
    for name in EXPERIMENTS:
        doc = json.loads((results / f"{name}.json").read_text())
        assert doc["experiment"] == name and doc["quick"] is True
        for figure in [doc.get("figure"), *doc.get("figures", [])]:
            if figure:
                assert (results / figure).stat().st_size > 5000, figure
    page = (quick_run / "docs" / "REPRODUCTION.md").read_text()
    for heading in ("## 1. Scale collapse", "## 2. Differentiable against", "## 3. The four configurations",
                    "## 4. The supplement's pose protocol", "## 5. The named failure mode", "## Summary",
                    "What this machine cannot test"):
        assert heading in page, heading
    assert "Not run yet" not in page and "written with `--quick`" in page


def test_table1_measures_every_configuration_against_a_constant_depth(quick_run: Path) -> None:
    doc = json.loads((quick_run / "docs" / "reproduction" / "table1.json").read_text())
    assert set(doc["rows"]) == {"baseline", "posecnn", "ddvo", "hybrid", "posecnn+"}
    for name, row in doc["rows"].items():
        assert row["run"]["finished"], name
        for depth in row["depth"]:
            assert 0 < depth["model"]["abs_rel"] < 2 and 0 < depth["constant"]["abs_rel"] < 2
        assert all(r["ate_sim3_m"] is not None and r["frames"] > 0 for r in row["vo_run"])
        assert all(s["snippets"] > 0 and s["mean_m"] >= 0 for s in row["snippets"])
    # the hybrid and its control start from the posecnn run's last checkpoint
    hybrid_cfg = (quick_run / "runs" / "hybrid" / "config.yaml").read_text()
    assert str(quick_run / "runs" / "posecnn" / "checkpoints") in hybrid_cfg


def test_the_detached_dvo_run_differs_only_in_differentiability(quick_run: Path) -> None:
    import yaml

    cfgs = [yaml.safe_load((quick_run / "runs" / name / "config.yaml").read_text())["config"]
            for name in ("overfit_ddvo", "overfit_dvo")]
    assert cfgs[0]["model"]["ddvo"]["differentiable"] is True and cfgs[1]["model"]["ddvo"]["differentiable"] is False
    cfgs[1]["model"]["ddvo"]["differentiable"] = True
    assert cfgs[0] == cfgs[1]


def test_snippets_with_ground_truth_depth_beat_an_untrained_network(quick_run: Path) -> None:
    rows = json.loads((quick_run / "docs" / "reproduction" / "snippets.json").read_text())["rows"]
    by = {r["label"]: r for r in rows}
    assert by["ground truth"]["mean_m"] < 0.01  # exact depth: millimetres over 5 frames
    assert by["ground truth"]["mean_m"] < by["table 1: baseline"]["mean_m"]


def test_a_second_invocation_resumes_instead_of_retraining(quick_run: Path) -> None:
    before = {p: p.stat().st_mtime for p in (quick_run / "runs").glob("*/checkpoints/*.pt")}
    proc = _reproduce(quick_run, "table1")
    assert proc.returncode == 0, proc.stderr[-2000:]
    after = {p: p.stat().st_mtime for p in (quick_run / "runs").glob("*/checkpoints/*.pt")}
    assert before == after


def test_a_time_limit_stops_the_command_with_exit_3_and_says_how_to_go_on(tmp_path: Path) -> None:
    proc = _reproduce(tmp_path, "scale_collapse", "--time-limit", "0.0001")
    assert proc.returncode == 3, proc.stdout[-1000:] + proc.stderr[-2000:]
    assert "run the same command again" in proc.stdout
    assert (tmp_path / "docs" / "REPRODUCTION.md").is_file()  # the page is written with what there is


def _in_child(tmp_path: Path, body: str) -> list[str]:
    """Run ``body`` with a quick budget's ``Trainer`` factory in a child process; its printed words."""
    script = textwrap.dedent(f"""
        import sys
        sys.path.insert(0, {str(REPO / 'tools')!r})
        from pathlib import Path
        import training.trainer  # imported before any deadline starts
        from repro.recipe import Budget, RunSpec, TimeUp, Trainer, quick_budget
        budget = quick_budget(Budget(real_share=0.0), Path({str(tmp_path / 'synth')!r}))
        def trainer(limit):
            return Trainer(budget, real_root=None, time_limit_s=limit, runs=Path({str(tmp_path / 'runs')!r}),
                           progress=False)
    """) + textwrap.dedent(body)
    env = {**os.environ, "PYTHONPATH": str(REPO), "VO_CACHE_DIR": str(tmp_path / "vo_cache")}
    proc = subprocess.run([sys.executable, "-c", script], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout.split()


def test_a_time_limited_run_keeps_a_checkpoint_and_resumes_to_the_end(tmp_path: Path) -> None:
    words = _in_child(tmp_path, """
        spec = RunSpec("limited", "posecnn.yaml", ("schedule.checkpoint_every=100",), steps=40)
        try:
            trainer(1.0).ensure(spec)
            print("not-stopped")
        except TimeUp:
            from repro.recipe import run_state
            print("stopped", run_state(spec, budget, trainer(None).runs).done_steps)
        final = trainer(None).ensure(spec)
        print(final.done_steps, final.finished)
    """)
    assert words[0] == "stopped" and 0 < int(words[1]) < 40, words
    assert words[2:] == ["40", "True"]


def test_a_run_stopped_by_the_collapse_guard_is_kept_as_a_result(tmp_path: Path) -> None:
    words = _in_child(tmp_path, """
        spec = RunSpec("collapse", "baseline.yaml", ("guards.collapse_inv_depth=100", "guards.collapse_patience=2"))
        first = trainer(None).ensure(spec)
        second = trainer(None).ensure(spec)
        print(first.stopped["error"], first.stopped["step"], second.done_steps == first.done_steps)
    """)
    assert words[-3:] == ["DepthCollapseError", "2", "True"], words
