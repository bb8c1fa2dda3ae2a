"""tools/bench_long.py on a short trajectory: renders once, runs, writes the table, resumes."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

from tests.conftest import load_tool
from vo.data.synth.writer import make_params, sequence_trajectory
from vo.trajectory_io import write_kitti

REPO = Path(__file__).resolve().parents[1]


def _bench():
    return load_tool("bench_long")


def test_an_override_after_seq_is_refused_with_the_fix(capsys: pytest.CaptureFixture[str]) -> None:
    """``--seq 07 ba.enabled=true`` would run a sequence named ``ba.enabled=true`` and drop the
    override; the parser says so instead. Before ``--seq`` or after ``--`` the override is kept."""
    parser = _bench()._parser()
    with pytest.raises(SystemExit):
        parser.parse_args(["--seq", "07", "ba.enabled=true"])
    assert "'ba.enabled=true' is a config override, not a sequence" in capsys.readouterr().err
    assert parser.parse_args(["ba.enabled=true", "--seq", "07"]).extra == ["ba.enabled=true"]
    args = parser.parse_args(["--seq", "07", "--", "ba.enabled=true"])
    assert args.seq == ["07"] and args.extra == ["ba.enabled=true"]


@pytest.mark.slow
def test_bench_long_runs_resumes_and_writes_its_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    poses = tmp_path / "poses"
    poses.mkdir()
    write_kitti(poses / "04.txt", sequence_trajectory(make_params("04", frames=40)))
    args = ["--seq", "04", "--depth", "gt", "--poses", str(poses), "--cache", str(tmp_path / "cache"),
            "--out", str(tmp_path / "out"), "--table", str(tmp_path / "LONG.md")]
    bench = _bench()
    gone = subprocess.Popen(["true"])
    gone.wait()
    (tmp_path / "out" / "claims").mkdir(parents=True)
    (tmp_path / "out" / "claims" / "04").write_text(f"{gone.pid}\n")  # a stale claim: taken over
    assert bench.main(args) == 0
    first = capsys.readouterr().out
    assert "AVX2" in first and "1 runs to do, 0 done before" in first
    doc = json.loads((tmp_path / "LONG.json").read_text())
    (run,) = doc["runs"]
    assert run["seq"] == "04" and run["depth"] == "gt" and run["exit_code"] == 0 and run["frames"] == 40
    assert run["ate_sim3_m"] < 0.01 * run["path_m"] and run["graph_fallbacks"] == 0
    assert run["rss_source"] == "VmHWM" and 50 < run["peak_rss_mb"] < 4000
    assert 0.0 <= run["other_cores"] <= (os.cpu_count() or 1)  # the machine's other load is recorded
    table = (tmp_path / "LONG.md").read_text()
    assert "| 04 | gt | 40 |" in table and "| other cores |" in table and "No crash on any run: met" in table
    assert bench.main(args) == 0  # resumed: nothing is run again
    assert "0 runs to do, 1 done before" in capsys.readouterr().out
    assert json.loads((tmp_path / "LONG.json").read_text())["runs"] == doc["runs"]
    assert not (tmp_path / "out" / "claims" / "04").exists()  # released when done
    (tmp_path / "out" / "claims" / "04").write_text(f"{os.getppid()}\n")  # another live process has it
    assert bench.main([*args, "--redo"]) == 0
    assert "04: another bench_long process has it; skipped" in capsys.readouterr().out
    (tmp_path / "out" / "claims" / "04").unlink()
    assert bench.main([*args, "ba.enabled=false"]) == 0  # another config: its result is not reused
    out = capsys.readouterr().out
    assert "done before with the overrides '', not 'ba.enabled=false': run again" in out
    assert "1 runs to do, 1 done before" in out
    (run,) = json.loads((tmp_path / "LONG.json").read_text())["runs"]
    assert run["overrides"] == "ba.enabled=false" and run["exit_code"] == 0
    # Another process sharing --out ran the sequence while this one waited for it: not run again.
    results_path = tmp_path / "out" / "results.json"
    real_claim = bench.claim

    def claim_after_another_process(out: Path, seq: str) -> bool:
        results = json.loads(results_path.read_text())
        results["04_gt"]["wall_s"] += 1.0  # its result, written meanwhile
        results_path.write_text(json.dumps(results))
        return real_claim(out, seq)

    bench.claim = claim_after_another_process
    assert bench.main([*args, "--redo", "ba.enabled=false"]) == 0
    assert "04: done meanwhile by another bench_long process; skipped" in capsys.readouterr().out
    assert json.loads(results_path.read_text())["04_gt"]["wall_s"] == run["wall_s"] + 1.0
    assert not (tmp_path / "out" / "claims" / "04").exists()
