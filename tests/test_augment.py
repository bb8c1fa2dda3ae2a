"""Photometric augmentation in training: one transform per triplet, grey as vo-run sees it, the loss on
the original frames, seeded draws, the config keys."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from tests.conftest import REPO
from training.augment import (
    AugmentConfig,
    TripletAugmentation,
    augment_batch,
    augmentation_rng,
    draw_augmentation,
    to_grey,
)
from training.batch import TripletBatch
from training.config import load_train_config
from training.model import LossConfig, PoseStrategy, compute_losses
from vo.data.images import to_rgb
from vo.data.kitti import KittiOdometrySequence
from vo.data.synth import ensure_sequence
from vo.errors import ConfigError


@pytest.fixture(scope="module")
def colour_triplet(tmp_path_factory: pytest.TempPathFactory) -> tuple[np.ndarray, np.ndarray]:
    """Three consecutive colour frames (3, 64, 208, 3) uint8 of a training world and their K."""
    root = ensure_sequence(tmp_path_factory.mktemp("synth"), "50", frames=3, width=208, height=64, seed=50,
                           progress=False)
    seq = KittiOdometrySequence(root, "50", camera=2)
    return np.stack([seq[i].image for i in range(3)]), seq.K


def _tensor(frames: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(frames).permute(0, 3, 1, 2).float() / 255.0


def test_grey_is_what_vo_run_feeds_for_a_grey_camera(colour_triplet) -> None:
    frames, _ = colour_triplet
    grey = to_grey(_tensor(frames))
    as_vo_run = np.stack([to_rgb(cv2.cvtColor(f, cv2.COLOR_RGB2GRAY)) for f in frames])  # a grey camera's frame
    assert torch.equal(grey[:, 0], grey[:, 1]) and torch.equal(grey[:, 0], grey[:, 2])
    # cv2 rounds to 8 bits: within half a grey level everywhere
    assert (grey * 255.0 - _tensor(as_vo_run) * 255.0).abs().max() <= 0.5 + 1e-3


def test_the_three_frames_get_one_colour_map(colour_triplet) -> None:
    frames, _ = colour_triplet
    x = _tensor(frames)
    aug = TripletAugmentation(brightness=1.15, contrast=0.85, saturation=1.2, hue=0.07)
    out = aug.apply(x)
    assert out.shape == x.shape and not torch.allclose(out, x, atol=0.02)
    assert 0.0 <= out.min() and out.max() <= 1.0
    # one affine colour map for the triplet: a pixel colour that appears in two frames maps to one colour
    same = aug.apply(torch.stack([x[0], x[0], x[2]]))
    assert torch.equal(same[0], same[1])
    # contrast uses the triplet's mean: applying it frame by frame with each frame's own mean differs
    per_frame = torch.cat([TripletAugmentation(contrast=0.5).apply(x[i : i + 1]) for i in range(3)])
    assert not torch.allclose(per_frame, TripletAugmentation(contrast=0.5).apply(x), atol=1e-4)
    # hue rotation keeps grey pixels grey, hue 0 and factors 1 change nothing
    grey = to_grey(x)
    assert torch.allclose(TripletAugmentation(hue=0.3).apply(grey), grey, atol=1e-5)
    assert torch.allclose(TripletAugmentation(brightness=1.0, contrast=1.0, saturation=1.0, hue=0.0).apply(x), x,
                          atol=1e-6)
    assert torch.equal(TripletAugmentation(grey=True).apply(x), to_grey(x))


class _ConstantDepth(torch.nn.Module):
    """A 'network' whose output ignores its input; it records what it was given."""

    def __init__(self) -> None:
        super().__init__()
        self.seen: list[torch.Tensor] = []

    def forward(self, x: torch.Tensor) -> list[torch.Tensor]:
        self.seen.append(x)
        n, _, h, w = x.shape
        ramp = torch.linspace(0.5, 2.0, h).reshape(1, 1, h, 1).expand(n, 1, h, w)
        return [torch.nn.functional.avg_pool2d(ramp, 2**k, ceil_mode=True) if k else ramp for k in range(4)]


class _Forward(PoseStrategy):
    """Pose strategy that moves 0.5 m forward and records the Pose-CNN input it was given."""

    def __init__(self) -> None:
        super().__init__(None)
        self.net_images: list[torch.Tensor | None] = []

    def forward(self, images: torch.Tensor, K: torch.Tensor, inv_depth_ref: torch.Tensor,
                net_images: torch.Tensor | None = None) -> torch.Tensor:
        self.net_images.append(net_images)
        T = torch.eye(4).repeat(images.shape[0], 2, 1, 1)
        T[:, 0, 2, 3], T[:, 1, 2, 3] = 0.5, -0.5
        return T


def test_networks_see_the_augmented_frames_and_the_loss_the_originals(colour_triplet) -> None:
    frames, K = colour_triplet
    images = _tensor(frames)[None]
    batch = TripletBatch(images, torch.from_numpy(K).float()[None])
    augmented = augment_batch(batch, AugmentConfig(enabled=True, jitter_probability=1.0, grey_probability=1.0),
                              augmentation_rng(0, 0))
    assert augmented.net_images is not None and torch.equal(augmented.images, images)
    net, strategy = _ConstantDepth(), _Forward()
    plain = compute_losses(batch, net, strategy, LossConfig())
    aug = compute_losses(augmented, net, strategy, LossConfig())
    # a depth that ignores its input gives the same loss: the loss compared the original frames
    assert float(aug.total) == pytest.approx(float(plain.total), rel=1e-6)
    assert not torch.allclose(net.seen[1], net.seen[0])  # the network was fed the augmented frames
    assert strategy.net_images[0] is None and torch.equal(strategy.net_images[1], augmented.net_images)
    on_augmented = compute_losses(TripletBatch(augmented.net_images, batch.K), net, strategy, LossConfig())
    assert abs(float(on_augmented.total) - float(plain.total)) > 1e-3  # had the loss used them, it would differ
    assert augment_batch(batch, AugmentConfig(enabled=False), augmentation_rng(0, 0)) is batch


def test_draws_are_seeded_and_follow_the_probabilities() -> None:
    cfg = AugmentConfig(enabled=True)
    draws = [draw_augmentation(cfg, augmentation_rng(3, step)) for step in range(4000)]
    again = [draw_augmentation(cfg, augmentation_rng(3, step)) for step in range(4000)]
    assert draws == again  # a pure function of (seed, step, rank): a resumed run augments alike
    assert draws != [draw_augmentation(cfg, augmentation_rng(4, step)) for step in range(4000)]
    jittered = [d for d in draws if d.brightness is not None]
    assert len(jittered) / len(draws) == pytest.approx(0.5, abs=0.03)
    assert np.mean([d.grey for d in draws]) == pytest.approx(0.25, abs=0.03)
    for name, bound in (("brightness", 0.2), ("contrast", 0.2), ("saturation", 0.2)):
        values = np.array([getattr(d, name) for d in jittered])
        assert values.min() >= 1 - bound and values.max() <= 1 + bound and np.ptp(values) > 1.5 * bound
    hues = np.array([d.hue for d in jittered])
    assert hues.min() >= -0.1 and hues.max() <= 0.1


def test_augment_keys_in_the_training_config(tmp_path: Path) -> None:
    cfg = load_train_config(None, ["augment.enabled=true", "augment.grey_probability=0.5"])
    assert cfg.augment.enabled and cfg.augment.grey_probability == 0.5 and cfg.augment.brightness == 0.2
    assert not load_train_config(None, []).augment.enabled  # off unless a config turns it on
    with pytest.raises(ConfigError, match="grey_probability"):
        load_train_config(None, ["augment.grey_probability=1.5"])
    with pytest.raises(ConfigError, match="augment.hue"):
        load_train_config(None, ["augment.hue=0.7"])
    with pytest.raises(ConfigError, match="unknown config key augment.gamma"):
        load_train_config(None, ["augment.gamma=0.1"])


def _grey_colour_gap(net: torch.nn.Module, frames: list[np.ndarray]) -> float:
    """Mean relative difference of the depths of colour frames and their grey conversions (as a grey
    camera gives them to vo-run), each map divided by its mean first (the model's scale is relative)."""
    from training.nets import normalize_input

    gaps = []
    for rgb in frames:
        grey = to_rgb(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        x = torch.from_numpy(np.stack([rgb, grey])).permute(0, 3, 1, 2).float() / 255.0
        with torch.no_grad():
            depth = 1.0 / net(normalize_input(x))[0][:, 0].double().numpy()
        depth /= depth.mean(axis=(1, 2), keepdims=True)
        gaps.append(float(np.mean(np.abs(depth[1] - depth[0]) / depth[0])))
    return float(np.mean(gaps))


@pytest.mark.slow
@pytest.mark.parametrize("grey", [True, False], ids=["grey-conversion", "without"])
def test_grey_and_colour_give_the_same_depth_after_training_with_grey_conversion(tmp_path: Path, grey: bool) -> None:
    """Grey conversion in training, on a tiny clip: the shipped model (trained on colour only) gives
    depths 21.7 % apart for a colour frame and its grey version (mean relative difference, each map
    divided by its mean); 40 steps of fine-tuning on a 16-frame clip with grey conversion (probability
    0.5) bring that to 9.2 %. The same 40 steps without it (what a wrong implementation, e.g. grey
    applied to the loss's frames instead of the networks' input, amounts to) raise it to 29.1 %.
    Tolerance: under 13 % with grey conversion."""
    from export.onnx import load_depth_net, load_depth_net_from_onnx
    from training.checkpoint import save_checkpoint
    from vo.depth import DEFAULT_MODEL_PATH

    root = ensure_sequence(tmp_path / "synth", "50", frames=16, width=208, height=64, seed=50, progress=False)
    seq = KittiOdometrySequence(root, "50", camera=2)
    frames = [seq[i].image for i in range(len(seq))]
    shipped = load_depth_net_from_onnx(DEFAULT_MODEL_PATH)
    before = _grey_colour_gap(shipped.net, frames)
    init = tmp_path / "init.pt"
    save_checkpoint(init, {"depth_net": shipped.net.state_dict(), "pose_net": None, "width": shipped.width,
                           "input_size": list(shipped.input_size), "config": {}, "git_revision": "test", "step": 0})
    overrides = [
        f"data.root={root}", "data.sequences=[50]", "data.synth_frames=16", "data.height=64", "data.width=208",
        "data.cameras=[2]", "data.min_flow_px=0", f"model.init_checkpoint={init}", "model.width=0.25",
        "model.pose=ddvo", "model.ddvo.levels=2", "optim.lr=1e-3", "schedule.batch_size=2", "schedule.steps=40",
        "schedule.threads=2", "schedule.log_every=100", f"augment.enabled={str(grey).lower()}",
        "augment.jitter_probability=0", "augment.grey_probability=0.5",
    ]
    load_train_config(None, overrides)  # a wrong key fails here, with its name
    # Training runs in its own process: trained in-process after open3d rendered the clip, a later
    # test's scipy cKDTree segfaulted (test_synth, in the whole suite only).
    run = tmp_path / "run"
    script = ("import sys; from pathlib import Path; from training.config import load_train_config; "
              "from training.trainer import train; train(load_train_config(None, sys.argv[2:]), Path(sys.argv[1]), "
              "progress=False)")
    subprocess.run([sys.executable, "-c", script, str(run), *overrides], check=True, cwd=REPO, timeout=900)
    checkpoint = json.loads((run / "summary.json").read_text())["checkpoint"]
    after = _grey_colour_gap(load_depth_net(checkpoint).net, frames)
    print(f"grey vs colour depth: {before:.3f} before, {after:.3f} after 40 steps "
          f"{'with' if grey else 'without'} grey conversion")
    assert before == pytest.approx(0.217, abs=0.01)
    if grey:
        assert after < 0.13
    else:
        assert after > 0.2  # the tolerance is one a model trained without grey conversion fails
