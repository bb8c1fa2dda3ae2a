"""Periodic validation on a held-out synthetic world: depth metrics and snippet ATE.

Depth: every frame's raw inverse depth at the training size against the world's ground-truth
``depth_2`` with the Eigen protocol (:mod:`training.depth_eval`, median scaling). Pose: the pose
strategy's two poses of each triplet (I1, I2, I3) form a 3-frame snippet, scored by
:func:`vo.eval.snippet.snippet_ate_of_snippets` (SfMLearner-style snippet ATE, one scale per
snippet). Both need no training data: the world is rendered for validation only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from training.depth_eval import DepthMetrics, evaluate_image
from training.losses import normalize_inverse_depth
from training.model import LossConfig, PoseStrategy, predict_triplet_inverse_depth
from training.nets.depth import DepthNet, normalize_input
from vo.data.images import to_rgb
from vo.data.kitti import KittiOdometrySequence
from vo.eval.snippet import snippet_ate_of_snippets
from vo.trajectory_io import Trajectory


@dataclass(frozen=True)
class ValidationSet:
    """Frames uint8 (N, H, W, 3), ground-truth depth (N, H, W) metres, K (3, 3), poses, frame ids."""

    images: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    gt: Trajectory


def load_validation_set(root, seq: str, *, frames: int, width: int, height: int) -> ValidationSet:
    """Render (once) and read the held-out synthetic world ``seq`` at the training size."""
    from vo.data.synth import ensure_sequence

    ensure_sequence(root, seq, frames=frames, width=width, height=height, seed=int(seq))
    reader = KittiOdometrySequence(root, seq, camera=2, size=(width, height), with_depth=True)
    items = list(reader)
    return ValidationSet(
        images=np.stack([to_rgb(f.image) for f in items]),
        depth=np.stack([f.depth for f in items]),
        K=reader.K,
        gt=reader.gt,
    )


@torch.no_grad()
def validate(depth_net: DepthNet, strategy: PoseStrategy, vset: ValidationSet, loss: LossConfig,
             device: torch.device) -> dict[str, float]:
    """``depth/<metric>`` (mean over frames) and ``pose/snippet_ate`` (mean over 3-frame snippets, metres)."""
    was_training = depth_net.training
    depth_net.eval()
    strategy.eval()
    try:
        images = torch.from_numpy(vset.images).permute(0, 3, 1, 2).float().div(255.0).to(device)
        inv = torch.cat([depth_net(normalize_input(images[i : i + 8]))[0] for i in range(0, len(images), 8)])
        per_frame = [evaluate_image(gt, 1.0 / d, protocol="eigen")
                     for gt, d in zip(vset.depth, inv[:, 0].cpu().double().numpy(), strict=True)]
        metrics = {f"depth/{k}": v for k, v in DepthMetrics.mean(m for m in per_frame if m is not None).to_dict().items()}
        triplets = torch.stack([images[i - 1 : i + 2] for i in range(1, len(images) - 1)])
        K = torch.from_numpy(vset.K).float().to(device).expand(len(triplets), 3, 3)
        snippets = []
        for start in range(0, len(triplets), 8):
            chunk = triplets[start : start + 8]
            raw = predict_triplet_inverse_depth(depth_net, chunk, 1)
            ref = (normalize_inverse_depth(raw, loss.normalization) if loss.normalize else raw)[0][:, 1]
            T_src_ref = strategy(chunk, K[: len(chunk)], ref).double().cpu()
            T_ref_src = torch.linalg.inv(T_src_ref).numpy()
            for b in range(len(chunk)):
                poses = np.stack([T_ref_src[b, 0], np.eye(4), T_ref_src[b, 1]])
                snippets.append((int(vset.gt.frame_ids[start + b]), poses))
        metrics["pose/snippet_ate"] = snippet_ate_of_snippets(vset.gt, snippets).mean
        return metrics
    finally:
        depth_net.train(was_training)
        strategy.train(was_training)
