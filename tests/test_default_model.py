"""The shipped default depth model (vo/models/depth.onnx): present, small, self-describing, and
still as good on a held-out synthetic world as its model card says."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest

from tests.conftest import shared_path
from training.config import TrainConfig, load_train_config
from training.depth_eval import evaluate_predictor, odometry_samples
from training.depth_predict import onnx_predictor
from vo.config import config_to_dict
from vo.depth import DEFAULT_MODEL_PATH, make_depth_source
from vo.depth.onnx_model import OnnxDepthSource

REPO = Path(__file__).resolve().parents[1]
CARD = DEFAULT_MODEL_PATH.with_name("MODEL_CARD.md")
#: Held-out world for the quality check (not a training world, 50-99).
WORLD = "05"
#: The card reports abs rel 0.087-0.123 on held-out worlds 01-09 (200 frames, every 10th); these
#: first 100 frames of world 05 gave 0.136 (0.164 before the stage-2 fine-tuning). A regression
#: (wrong normalisation or input size, a mis-exported or much less trained model: stage 1's
#: validation world went 0.245 -> 0.211 -> 0.157 at steps 2000, 4000, 6000 of 18000) fails.
MAX_ABS_REL = 0.2


def _drop_keys_added_later(expected: dict, stored: dict, defaults: dict, prefix: str = "") -> None:
    """Remove from ``expected`` every key the stored config lacks, checking it is at its default."""
    for key in sorted(set(expected) - set(stored)):
        assert expected.pop(key) == defaults[key], f"{prefix}{key} is not at its default"
    for key, value in expected.items():
        if isinstance(value, dict) and isinstance(stored.get(key), dict):
            _drop_keys_added_later(value, stored[key], defaults[key], f"{prefix}{key}.")


#: Each model in vo/models and the two recipe files (stage 1 posecnn, stage 2 hybrid) that made it:
#: the default (synthetic worlds only) and the real + synthetic one (issue 13: the KITTI raw drive
#: mixed in, photometric augmentation, varied synthetic looks).
MODELS = {
    "depth.onnx": ("default_model.yaml", "default_model_finetune.yaml"),
    "depth_real.onnx": ("default_model_real.yaml", "default_model_real_finetune.yaml"),
}


@pytest.mark.parametrize("name", sorted(MODELS))
def test_the_model_is_shipped_small_and_documented(name: str) -> None:
    path = DEFAULT_MODEL_PATH.with_name(name)
    assert path.is_file(), f"{path} missing"
    assert sum(p.stat().st_size for p in path.parent.glob("*.onnx")) < 25 * 2**20
    assert not path.with_suffix(".onnx.data").exists()  # one self-contained file
    meta = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).get_modelmeta()
    props = meta.custom_metadata_map
    config = json.loads(props["ddvo.train_config"])
    sequences = [int(s) for s in config["data"]["sequences"]]
    assert config["data"]["source"] == "synthetic" and all(50 <= s <= 99 for s in sequences)
    assert int(config["data"]["val_sequence"]) >= 50
    assert (int(props["ddvo.input_height"]), int(props["ddvo.input_width"])) == (
        config["data"]["height"], config["data"]["width"])
    assert props["ddvo.git_revision"] and CARD.is_file() and f"`vo/models/{name}`" in CARD.read_text()
    # The recipe in the repository is exactly what trained the model: stage 2 (the hybrid
    # fine-tuning, whose config the model stores) from stage 1's last checkpoint.
    configs = REPO / "training" / "configs"
    stage1 = load_train_config(configs / MODELS[name][0], [])
    stage2 = load_train_config(configs / MODELS[name][1], [])
    expected = json.loads(json.dumps(config_to_dict(stage2)))
    # Sections and keys added to the training config after the model was trained (for the default
    # model: photometric augmentation, the data mix, model.ddvo.differentiable) must be at their
    # defaults in the recipe, and those defaults change nothing.
    _drop_keys_added_later(expected, config, json.loads(json.dumps(config_to_dict(TrainConfig()))))
    if name == "depth.onnx":
        assert not stage2.augment.enabled and not stage2.mix.source
    else:
        assert stage2.augment.enabled and stage2.mix.source == "kitti_raw" and stage2.data.synth_look == "varied"
    init = Path(config["model"].pop("init_checkpoint"))
    assert init.name == Path(expected["model"].pop("init_checkpoint")).name == f"step_{stage1.schedule.steps:08d}.pt"
    assert config == expected
    assert int(props["ddvo.train_step"]) == stage2.schedule.steps
    assert (stage1.model.pose, stage2.model.pose) == ("posecnn", "hybrid")
    assert (stage1.model.width, stage1.model.pose_width) == (stage2.model.width, stage2.model.pose_width)
    assert stage1.data == stage2.data
    assert isinstance(make_depth_source("model"), OnnxDepthSource)


@pytest.mark.slow
def test_the_real_model_beats_a_constant_depth_on_real_lidar() -> None:
    """vo/models/depth_real.onnx on the kitti_object LiDAR frames (never trained on), Eigen
    protocol: 0.229 against a constant depth's 0.359 when it was made (the default model: 0.376,
    worse than the constant). A model that learnt only the synthetic look, or a mis-export, fails."""
    from training.depth_eval import evaluate_with_baseline, kitti_object_samples
    from training.depth_predict import load_predictor

    result = evaluate_with_baseline(kitti_object_samples(shared_path("kitti_object")),
                                    load_predictor(DEFAULT_MODEL_PATH.with_name("depth_real.onnx")), protocol="eigen")
    print(f"depth_real.onnx on kitti_object: abs rel {result.mean.abs_rel:.3f}, constant {result.constant.abs_rel:.3f}")
    assert result.count == 3
    assert result.mean.abs_rel < 0.8 * result.constant.abs_rel and result.mean.abs_rel < 0.26


@pytest.mark.slow
def test_held_out_world_depth_quality(tmp_path: Path) -> None:
    from vo.data.synth import ensure_sequence

    root = ensure_sequence(tmp_path / "synth", WORLD, frames=100, progress=False)
    mean, per_image = evaluate_predictor(odometry_samples(root, WORLD, every=10), onnx_predictor(DEFAULT_MODEL_PATH))
    print(f"default model on held-out world {WORLD}: abs rel {mean.abs_rel:.3f}, a1 {mean.a1:.3f}")
    assert len(per_image) == 10 and all(m is not None for m in per_image)
    assert mean.abs_rel < MAX_ABS_REL and mean.a1 > 0.7
    assert np.isfinite([m.abs_rel for m in per_image]).all()


@pytest.mark.slow
def test_vo_run_on_the_real_clip_uses_it_by_default(tmp_path: Path) -> None:
    """``vo-run`` on real KITTI without ``--depth``: the default model, end to end. Its grey
    frames lose tracking for two frames near the end; the run must go on (a motion-model edge in
    fixed units once made GTSAM refuse the graph as indeterminate)."""
    from vo.cli.run import main

    out = tmp_path / "run"
    assert main(["--root", str(shared_path("kitti")), "--seq", "06", "--camera", "0", "--out", str(out),
                 "--no-progress", "--rerun", "off"]) == 0
    info = json.loads((out / "run.json").read_text())
    assert info["depth"] == "model" and info["num_frames"] == 51
    evaluation = json.loads((out / "eval.json").read_text())
    print(f"real clip, default model: ATE after Sim(3) {evaluation['ate_rmse_m[sim3]']:.3f} m over "
          f"{evaluation['gt_path_length_m']:.1f} m")
    assert evaluation["ate_rmse_m[sim3]"] < 0.06 * evaluation["gt_path_length_m"]
