"""The real + synthetic training recipe (training/configs/default_model_real*.yaml): what it trains
on, what it keeps out (the real evaluation clips), and that its mix runs through vo-train's trainer."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import pytest

from tests.conftest import REPO, shared_path
from training.config import load_train_config
from training.data import kitti_raw_clips
from training.data.build import mix_data_config

CONFIGS = REPO / "training" / "configs"
STAGE1, STAGE2 = CONFIGS / "default_model_real.yaml", CONFIGS / "default_model_real_finetune.yaml"


def test_the_recipe_trains_on_synthetic_worlds_and_the_raw_drive_only(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(REPO)  # the mix's paths are relative to the repository root
    stage1, stage2 = load_train_config(STAGE1, []), load_train_config(STAGE2, [])
    for cfg in (stage1, stage2):
        assert cfg.data.source == "synthetic" and all(50 <= int(s) <= 99 for s in cfg.data.sequences)
        assert cfg.data.val_sequence not in cfg.data.sequences
        assert cfg.mix.source == "kitti_raw" and cfg.mix.share == 0.3 and cfg.augment.enabled
        root = Path(cfg.mix.root).resolve()
        assert root == shared_path("kitti_raw").resolve()
        held_out = [shared_path("kitti"), shared_path("kitti_object"), shared_path("video")]
        assert not any(root == p.resolve() or p.resolve() in root.parents for p in held_out)
    assert (stage1.data, stage1.mix, stage1.augment) == (stage2.data, stage2.mix, stage2.augment)
    assert (stage1.model.pose, stage2.model.pose) == ("posecnn", "hybrid")
    assert Path(stage2.model.init_checkpoint).name == f"step_{stage1.schedule.steps:08d}.pt"
    mixed = mix_data_config(stage1.data, stage1.mix)
    clips = kitti_raw_clips(mixed.root, mixed.eigen_test_split, cameras=mixed.cameras)
    assert [c.name for c in clips] == ["kitti_raw/2011_09_26_drive_0095_sync/image_02"]


def test_the_recipe_mix_runs_through_the_trainer(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                  caplog: pytest.LogCaptureFixture) -> None:
    """Two steps of stage 1 at a tiny size on one short synthetic world beside the real drive."""
    from training.trainer import train

    monkeypatch.chdir(REPO)
    monkeypatch.setenv("VO_CACHE_DIR", str(tmp_path / "cache"))
    cfg = load_train_config(STAGE1, [
        f"data.root={tmp_path / 'synth'}", "data.sequences=[50]", "data.synth_frames=8", "data.height=32",
        "data.width=104", "data.val_sequence=", "model.width=0.125", "model.pose_width=0.25",
        "schedule.batch_size=2", "schedule.steps=2", "schedule.threads=1", "schedule.validate_every=0",
    ])
    with caplog.at_level(logging.INFO, logger="training.trainer"):
        summary = train(cfg, tmp_path / "run", progress=False)
    assert summary.steps == 2 and summary.checkpoint is not None
    # 12 synthetic triplets (8 frames, 2 cameras) beside about 266 real ones (at 104x32 one frame of the
    # 268 counts as static): here the real ones are the majority and are not repeated
    found = re.search(r"mix: (\d+) kitti_raw triplets x 1 beside 12 synthetic triplets", caplog.text)
    assert found and 260 <= int(found[1]) <= 266
    assert 0.0 < summary.last["photometric"] < 5.0
