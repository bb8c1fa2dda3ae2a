"""The training commands end to end on one tiny synthetic world: vo-prepare (cache, reuse, resume),
vo-train from the prepared cache with the 5-frame snippet-ATE validation, vo-eval-depth on a
checkpoint and on its ONNX export, and the error a config without its dataset gives."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from tests.conftest import shared_path
from training.cli import eval_depth as vo_eval_depth
from training.cli import main as vo_train
from training.cli import prepare as vo_prepare
from training.config import load_train_config
from training.data import TripletDataset
from training.data.build import SYNTHETIC_OVERRIDES, check_data_config
from training.data.prepare import INDEX_NAME, load_prepared_frame
from training.model import LossConfig, PoseStrategy
from training.nets import DepthNet
from training.trainer import train
from training.validation import chain_snippets, load_validation_set, validate
from vo.data.kitti import KittiOdometrySequence
from vo.eval.snippet import snippet_ate, snippet_ate_of_snippets
from vo.geometry import se3_inverse

REPO = Path(__file__).resolve().parents[1]
POSECNN = REPO / "training" / "configs" / "posecnn.yaml"
HW = (64, 208)
FRAMES = 8  # training world 50: 2 cameras x 6 triplets
VAL_SEQ, VAL_FRAMES = "98", 9  # held-out world: 5 five-frame snippets
STEPS = 4


def _cli(command, argv: list[str]) -> int:
    with pytest.raises(SystemExit) as exit_info:
        command(argv)
    return exit_info.value.code


@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("pipeline")


def _prepare_args(work: Path) -> list[str]:
    return ["--config", str(POSECNN), "--no-progress", "data.source=synthetic", f"data.root={work / 'synth'}",
            "data.sequences=[50]", f"data.synth_frames={FRAMES}", f"data.height={HW[0]}", f"data.width={HW[1]}",
            "--cache", str(work / "cache")]


@pytest.fixture(scope="module")
def prepared(work: Path) -> Path:
    """``vo-prepare`` of the posecnn config on synthetic world 50 (cameras 2 and 3)."""
    assert _cli(vo_prepare, _prepare_args(work)) == 0
    return work / "cache"


def _stamps(folder: Path) -> dict[str, int]:
    return {str(p.relative_to(folder)): p.stat().st_mtime_ns for p in sorted(folder.rglob("*")) if p.is_file()}


def test_vo_prepare_writes_a_cache_and_reuses_it(prepared: Path, work: Path, capsys) -> None:
    index = json.loads((prepared / INDEX_NAME).read_text())
    assert index["size_hw"] == list(HW) and index["min_flow_px"] == 1.0
    assert [c["name"] for c in index["clips"]] == ["synthetic/50/image_2", "synthetic/50/image_3"]
    for camera, entry in zip((2, 3), index["clips"], strict=True):
        reader = KittiOdometrySequence(work / "synth", "50", camera=camera)
        assert len(entry["frames"]) == FRAMES  # the camera always moves: no frame removed as static
        np.testing.assert_allclose(entry["K"], reader.K)  # rendered at the training size: K unchanged
        first = load_prepared_frame(prepared / "frames" / entry["key"] / entry["frames"][0], HW)
        np.testing.assert_array_equal(first, reader[0].image)
    assert index["num_triplets"] == len(TripletDataset(prepared)) == 2 * (FRAMES - 2)

    cache_before, world_before = _stamps(prepared / "frames"), _stamps(work / "synth")
    assert _cli(vo_prepare, _prepare_args(work)) == 0
    assert f"2 clips, {2 * (FRAMES - 2)} triplets of {HW[1]}x{HW[0]}" in capsys.readouterr().out
    assert _stamps(prepared / "frames") == cache_before and _stamps(work / "synth") == world_before  # nothing redone

    # An interrupted run: camera 3 was not finished (no clip.json) and no index was written.
    (prepared / "frames" / "synthetic__50__image_3" / "clip.json").unlink()
    (prepared / INDEX_NAME).unlink()
    assert _cli(vo_prepare, _prepare_args(work)) == 0
    after = _stamps(prepared / "frames")
    redone = {k for k in after if after[k] != cache_before.get(k)}
    assert redone and all(k.startswith("synthetic__50__image_3/") for k in redone)
    assert json.loads((prepared / INDEX_NAME).read_text()) == index


def _train_overrides(work: Path, prepared: Path) -> list[str]:
    """Train from the cache only: ``data.sequences`` names a world that is never rendered."""
    return ["data.source=prepared", f"data.cache_dir={prepared}", f"data.root={work / 'synth'}", "data.sequences=[51]",
            f"data.height={HW[0]}", f"data.width={HW[1]}", f"data.val_sequence={VAL_SEQ}", f"data.val_frames={VAL_FRAMES}",
            "model.width=0.125", "model.pose_width=0.25", "optim.lr=1e-3", "schedule.batch_size=2",
            f"schedule.steps={STEPS}", "schedule.threads=1", "schedule.device=cpu"]


@pytest.fixture(scope="module")
def run(work: Path, prepared: Path):
    cfg = load_train_config(POSECNN, _train_overrides(work, prepared))
    return cfg, train(cfg, work / "run", progress=False)


def test_training_reads_the_prepared_cache_and_validates(run, work: Path, prepared: Path) -> None:
    _, summary = run
    assert summary.steps == STEPS and not (work / "synth" / "sequences" / "51").exists()
    ckpt = torch.load(summary.checkpoint, weights_only=True)
    assert ckpt["num_triplets"] == json.loads((prepared / INDEX_NAME).read_text())["num_triplets"]
    assert ckpt["config"]["data"]["source"] == "prepared"
    with open(work / "run" / "val_log.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert [int(r["step"]) for r in rows] == [STEPS]
    mean, std = float(rows[0]["snippet_ate_5frame"]), float(rows[0]["snippet_ate_5frame_std"])
    assert (mean, std) == pytest.approx((summary.validation["snippet_ate_5frame"],
                                         summary.validation["snippet_ate_5frame_std"]), rel=1e-6)
    assert 0.0 < mean < 10.0 and 0.0 <= std < mean and "pose/snippet_ate" not in rows[0]


def _gt_triplet_poses(T_wc: np.ndarray) -> np.ndarray:
    """Ground-truth ``T_src_ref`` (N-2, 2, 4, 4) of the triplets centred at frames 1..N-2."""
    return np.stack([[se3_inverse(T_wc[c - 1]) @ T_wc[c], se3_inverse(T_wc[c + 1]) @ T_wc[c]]
                     for c in range(1, len(T_wc) - 1)])


def test_five_frame_snippets_chain_the_triplet_poses(run, work: Path) -> None:
    vset = load_validation_set(work / "synth", VAL_SEQ, frames=VAL_FRAMES, width=HW[1], height=HW[0])
    T_wc = vset.gt.T_world_cam
    snippets = chain_snippets(_gt_triplet_poses(T_wc), vset.gt.frame_ids)
    assert [s for s, _ in snippets] == list(range(VAL_FRAMES - 4))
    for first, poses in snippets:  # poses in the middle camera: T_middle_k
        np.testing.assert_allclose(poses, se3_inverse(T_wc[first + 2]) @ T_wc[first : first + 5], atol=1e-9)
    assert snippet_ate_of_snippets(vset.gt, snippets).errors.max() < 1e-9

    # The identity per triplet is a standing camera: the snippet ATE of a constant trajectory.
    still = chain_snippets(np.tile(np.eye(4), (VAL_FRAMES - 2, 2, 1, 1)), vset.gt.frame_ids)
    expected = snippet_ate(T_wc, np.tile(np.eye(4), (VAL_FRAMES, 1, 1)))
    np.testing.assert_allclose(snippet_ate_of_snippets(vset.gt, still).errors, expected.errors, rtol=1e-12)
    assert expected.mean > 0.5  # metres: the camera moves about a metre per frame

    # Each triplet in its own translation unit (per-image depth normalisation): the chain pays for it.
    scaled = _gt_triplet_poses(T_wc)
    scaled[..., :3, 3] *= np.linspace(0.5, 1.5, VAL_FRAMES - 2)[:, None, None]
    assert snippet_ate_of_snippets(vset.gt, chain_snippets(scaled, vset.gt.frame_ids)).mean > 1e-3


class _GroundTruthPoses(PoseStrategy):
    """Returns the ground-truth poses of the triplets in the order validation asks for them."""

    def __init__(self, T_src_ref: np.ndarray) -> None:
        super().__init__(None)
        self.queue = torch.from_numpy(T_src_ref).float()

    def forward(self, images, K, inv_depth_ref):
        out, self.queue = self.queue[: len(images)], self.queue[len(images) :]
        return out


def test_validate_scores_ground_truth_poses_zero(run, work: Path) -> None:
    vset = load_validation_set(work / "synth", VAL_SEQ, frames=VAL_FRAMES, width=HW[1], height=HW[0])
    torch.manual_seed(0)
    strategy = _GroundTruthPoses(_gt_triplet_poses(vset.gt.T_world_cam))
    metrics = validate(DepthNet(width=0.125), strategy, vset, LossConfig(), torch.device("cpu"))
    assert metrics["snippet_ate_5frame"] < 1e-5 and len(strategy.queue) == 0
    assert 0.0 < metrics["depth/abs_rel"] < 5.0


def _eval(model: Path, source: list[str], out: Path) -> dict:
    assert _cli(vo_eval_depth, ["--model", str(model), *source, "--out", str(out)]) == 0
    return json.loads(out.read_text())


def test_vo_eval_depth_gives_the_same_metrics_for_the_onnx_export(run, work: Path) -> None:
    from export.onnx import export_depth_onnx, load_depth_net

    _, summary = run
    onnx_path = work / "depth.onnx"
    export_depth_onnx(load_depth_net(summary.checkpoint), onnx_path)
    seq = work / "synth" / "sequences" / VAL_SEQ
    pairs = seq / "pairs.txt"
    pairs.write_text("".join(f"image_2/{i:06d}.png depth_2/{i:06d}.png\n" for i in (0, 4, 8)))
    for name, source in (("synthetic", ["--list", str(pairs)]), ("kitti_object", ["--kitti-object", str(shared_path("kitti_object"))])):
        ckpt_doc = _eval(summary.checkpoint, source, work / f"{name}_pt.json")
        onnx_doc = _eval(onnx_path, source, work / f"{name}_onnx.json")
        assert len(onnx_doc["per_image"]) == 3 and all(m is not None for m in onnx_doc["per_image"])
        # Measured: 7e-8 relative apart. Feeding the ONNX model BGR instead of RGB moves abs_rel by 4e-4
        # relative on this barely trained network, so a wrong normalisation or channel order fails here.
        for a, b in zip([ckpt_doc["mean"], *ckpt_doc["per_image"]], [onnx_doc["mean"], *onnx_doc["per_image"]], strict=True):
            assert a.keys() == b.keys()
            for key in a:
                assert b[key] == pytest.approx(a[key], rel=1e-5, abs=1e-6), (name, key)
        abs_rel = [m["abs_rel"] for m in ckpt_doc["per_image"]]
        assert max(abs_rel) - min(abs_rel) > 1e-2, abs_rel  # the metrics do depend on the prediction


def test_a_config_without_its_dataset_says_what_to_set(tmp_path: Path, capsys) -> None:
    assert _cli(vo_train, ["--config", str(POSECNN), "--out", str(tmp_path / "run"), "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "data.source=kitti_raw needs data.root" in err and "and data.eigen_test_split" in err
    assert f"vo-train --config {POSECNN} data.root=/path/to/kitti_raw data.eigen_test_split=" in err
    assert f"--out runs/synthetic_posecnn {SYNTHETIC_OVERRIDES}" in err
    assert not (tmp_path / "run").exists()  # refused before anything was written
    assert _cli(vo_prepare, ["--config", str(POSECNN), "data.root=/data/kitti_raw"]) == 1
    err = capsys.readouterr().err
    assert "needs data.eigen_test_split" in err and "data.root=/path" not in err and "vo-prepare --config" in err
    assert err.rstrip().endswith(f"{SYNTHETIC_OVERRIDES} data.root=")  # so the worlds do not land in the KITTI root
    check_data_config(load_train_config(POSECNN, SYNTHETIC_OVERRIDES.split()).data)  # the suggestion is complete
    for command in (vo_train, vo_prepare, vo_eval_depth):
        assert _cli(command, ["--help"]) == 0
    assert "data.root" in capsys.readouterr().out
