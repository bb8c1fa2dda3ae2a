"""tools/depth_targets.py: every case of every model is kept, a second run reuses it, and the page puts
a constant depth beside every figure and says whether each target is met."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

from vo.depth import DEFAULT_MODEL_PATH

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

import depth_targets  # noqa: E402


def test_measures_a_world_keeps_it_and_writes_the_page(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("VO_CACHE_DIR", str(tmp_path / "cache"))
    work = tmp_path / "work"
    argv = ["--model", f"shipped={DEFAULT_MODEL_PATH}", "--cases", "worlds", "grey", "--worlds", "01",
            "--world-frames", "12", "--work", str(work)]
    assert depth_targets.main(argv) == 0
    doc = json.loads((work / "shipped__worlds.json").read_text())
    row = doc["result"]["rows"][0]
    assert row["images"] == 2 and row["protocol"] == "eigen" and row["alignment"] == "per-image median scaling"
    # The shipped model learnt these worlds: far better than a constant depth on the same pixels.
    assert row["model"]["abs_rel"] < 0.6 * row["constant"]["abs_rel"]
    grey = json.loads((work / "shipped__grey.json").read_text())["result"]["rows"][0]
    assert grey["grey"] and grey["model"]["abs_rel"] != row["model"]["abs_rel"]
    text = (work / "DEPTH_TARGETS.md").read_text()
    assert "| vo-synth 01 (2 images, eigen) |" in text and "| constant |" in text
    assert "target abs rel <= 0.12" in text and ("met (worst" in text)

    def no_measuring(*_args, **_kwargs):
        raise AssertionError("a kept case was measured again")

    monkeypatch.setattr(depth_targets, "measure", no_measuring)
    assert depth_targets.main(argv) == 0
    with pytest.raises(AssertionError, match="measured again"):
        depth_targets.main([*argv, "--redo"])


def test_refuses_a_model_that_is_not_there(tmp_path: Path) -> None:
    with pytest.raises(SystemExit, match="is not a file"):
        depth_targets.main(["--model", f"x={tmp_path / 'none.onnx'}", "--work", str(tmp_path)])
    with pytest.raises(SystemExit, match="expected NAME=PATH"):
        depth_targets.main(["--model", "model.onnx", "--work", str(tmp_path)])
