"""Periodic validation on a held-out synthetic world: depth metrics and 5-frame snippet ATE.

Depth: every frame's raw inverse depth at the training size against the world's ground-truth
``depth_2`` with the Eigen protocol (:mod:`training.depth_eval`, median scaling).

Pose: the 5-frame snippet ATE of the paper's supplement (Table 1, after SfMLearner;
:func:`vo.eval.snippet.snippet_ate_of_snippets`, one scale per snippet). The poses are the run's
own pose strategy (Pose-CNN, DDVO on the predicted depth, or both), applied to every triplet
(t-1, t, t+1) of the world as in training; a snippet t-2 .. t+2 is chained outwards from its
middle frame t from the triplets centred at t-1, t and t+1:
``T_t_(t-2) = T_t_(t-1) T_(t-1)_(t-2)`` with ``T_t_(t-1) = T_(t-1)_t^-1`` from the triplet at t
and ``T_(t-1)_(t-2)`` from the triplet at t-1 (likewise forwards). Every pose comes from adjacent
frames, the motion the Pose-CNN was trained on. The world is rendered for validation only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from training.depth_eval import DepthMetrics, evaluate_image_with_baseline
from training.losses import normalize_inverse_depth
from training.model import LossConfig, PoseStrategy
from training.nets.depth import DepthNet, normalize_input
from vo.data.images import to_rgb
from vo.data.kitti import KittiOdometrySequence
from vo.eval.snippet import SNIPPET_LENGTH, snippet_ate_of_snippets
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


def chain_snippets(T_src_ref: np.ndarray, frame_ids: np.ndarray,
                   length: int = SNIPPET_LENGTH) -> list[tuple[int, np.ndarray]]:
    """Snippets of ``length`` (odd) consecutive frames chained from per-triplet poses.

    Args:
        T_src_ref: (N-2, 2, 4, 4) for the triplets centred at frames 1..N-2 of an N-frame
            sequence: ``[c-1, 0]`` is ``T_(c-1)_c`` and ``[c-1, 1]`` is ``T_(c+1)_c`` (the strategy's
            output: the sources I1, I3 against the reference I2 = frame c).
        frame_ids: (N,) frame ids of the sequence.

    Returns:
        ``(first_frame_id, T (length, 4, 4))`` per window (stride 1), the poses in the middle
        frame's camera (``T_middle_k``), for :func:`vo.eval.snippet.snippet_ate_of_snippets`.
    """
    if length < 3 or length % 2 == 0:
        raise ValueError(f"snippet length must be odd and at least 3, got {length}")
    T = np.asarray(T_src_ref, dtype=np.float64)
    T_ref_src = np.linalg.inv(T)
    half = length // 2
    snippets = []
    for middle in range(half, len(T) + 2 - half):
        poses = np.empty((length, 4, 4))
        poses[half] = np.eye(4)
        for k in range(1, half + 1):
            poses[half - k] = poses[half - k + 1] @ T_ref_src[middle - k, 0]
            poses[half + k] = poses[half + k - 1] @ T_ref_src[middle + k - 2, 1]
        snippets.append((int(frame_ids[middle - half]), poses))
    return snippets


@torch.no_grad()
def triplet_poses(strategy: PoseStrategy, images: torch.Tensor, inv_depth: torch.Tensor, K: np.ndarray,
                  loss: LossConfig, chunk: int = 8) -> np.ndarray:
    """The strategy's ``T_src_ref`` (N-2, 2, 4, 4) for every triplet (c-1, c, c+1) of a sequence.

    Args:
        images: (N, 3, H, W) RGB in [0, 1].
        inv_depth: (N, 1, H, W) the Depth-CNN's raw finest inverse depth of every frame (computed
            once; normalised per triplet here as in training).
        K: (3, 3) intrinsics at (H, W).
    """
    centres = range(1, len(images) - 1)
    triplets = torch.stack([images[c - 1 : c + 2] for c in centres])
    raw = torch.stack([inv_depth[c - 1 : c + 2] for c in centres])
    K_t = torch.from_numpy(np.asarray(K)).float().to(images.device).expand(len(triplets), 3, 3)
    poses = []
    for start in range(0, len(triplets), chunk):
        part = slice(start, start + chunk)
        ref = (normalize_inverse_depth([raw[part]], loss.normalization) if loss.normalize else [raw[part]])[0][:, 1]
        poses.append(strategy(triplets[part], K_t[part], ref).double().cpu().numpy())
    return np.concatenate(poses)


@torch.no_grad()
def validate(depth_net: DepthNet, strategy: PoseStrategy, vset: ValidationSet, loss: LossConfig,
             device: torch.device) -> dict[str, float]:
    """``depth/<metric>`` (mean over frames), ``depth_constant/<metric>`` (a constant depth on the same
    pixels, the baseline the depth must beat), ``snippet_ate_5frame`` and ``snippet_ate_5frame_std``
    (mean and population std over the 5-frame snippets, metres after per-snippet scaling)."""
    was_training = depth_net.training
    depth_net.eval()
    strategy.eval()
    try:
        images = torch.from_numpy(vset.images).permute(0, 3, 1, 2).float().div(255.0).to(device)
        inv = torch.cat([depth_net(normalize_input(images[i : i + 8]))[0] for i in range(0, len(images), 8)])
        per_frame = [p for gt, d in zip(vset.depth, inv[:, 0].cpu().double().numpy(), strict=True)
                     if (p := evaluate_image_with_baseline(gt, 1.0 / d, protocol="eigen")) is not None]
        metrics = {f"depth/{k}": v for k, v in DepthMetrics.mean(m for m, _ in per_frame).to_dict().items()}
        metrics.update({f"depth_constant/{k}": v for k, v in DepthMetrics.mean(c for _, c in per_frame).to_dict().items()})
        snippets = chain_snippets(triplet_poses(strategy, images, inv, vset.K, loss), vset.gt.frame_ids)
        ate = snippet_ate_of_snippets(vset.gt, snippets)
        metrics["snippet_ate_5frame"] = ate.mean
        metrics["snippet_ate_5frame_std"] = ate.std
        return metrics
    finally:
        depth_net.train(was_training)
        strategy.train(was_training)
