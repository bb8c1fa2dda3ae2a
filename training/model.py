"""How a triplet becomes a loss: Depth-CNN, normalisation, a pose strategy, the losses (paper eq. 15).

A pose strategy maps (images, intrinsics, reference inverse depth) to ``T_src_ref`` for the two
sources I1 and I3 (reference I2):

- :class:`PoseCnnStrategy`: the Pose-CNN, trained jointly with the Depth-CNN (configurations
  "baseline" and "posecnn" of section 5.1);
- :class:`DdvoStrategy`: DDVO from the identity, coarse to fine (configuration "ddvo");
- :class:`HybridStrategy`: a frozen, pretrained Pose-CNN gives DDVO its initial pose; DDVO runs
  with the levels of its config (1 = finest scale only, configuration "Pose-CNN + DDVO").
"""

from __future__ import annotations

from dataclasses import dataclass, field

import torch
from torch import Tensor, nn

from training.batch import TripletBatch
from training.ddvo import DdvoTorchConfig, ddvo_track
from training.geometry import (
    intrinsics_pyramid,
    inverse_warp,
    project_with_inverse_depth,
    pyramid,
    sample_image,
    se3_exp,
    se3_inverse,
)
from training.losses import (
    NORMALIZATIONS,
    depth_consistency_loss,
    normalize_inverse_depth,
    photometric_loss,
    scale_anchor_loss,
    smoothness_loss,
)
from training.nets.depth import normalize_input
from training.nets.pose import PoseNet

__all__ = [
    "DdvoStrategy", "DdvoTorchConfig", "HybridStrategy", "LossConfig", "LossOutput", "PoseCnnStrategy",
    "PoseStrategy", "STRATEGIES", "build_strategy", "compute_losses",
]

REFERENCE = 1  # index of I2 in the triplet
SOURCES = (0, 2)  # I1, I3: order of the two poses
STRATEGIES = ("posecnn", "ddvo", "hybrid")


@dataclass(frozen=True)
class LossConfig:
    """Loss settings (paper section 4 and eq. 7)."""

    num_scales: int = 4  # scales of the appearance loss, finest first (the Depth-CNN's outputs)
    ssim_weight: float = 0.85  # SSIM share at the finest scale (0.85 SSIM + 0.15 L1); L1 only on the coarser ones
    smoothness_weight: float = 0.01  # lambda of eq. 15
    smoothness_scales: tuple[int, ...] = (2, 3)  # the finest inverse depth downsampled by 2^s (two coarsest of three)
    edge_aware: bool = True  # exp(-|laplacian I|) weight of eq. 16 (the official code computes it, never applies it)
    normalize: bool = True  # inverse-depth normalisation eta of eq. 7 (off in the "baseline" configuration)
    normalization: str = "image"  # "image": per image and scale, mean 1 (paper eq. 7); "triplet": one scalar per triplet, mean 10 (official code)
    consistency_weight: float = 0.0  # weight of the geometric consistency of the frames' raw inverse depths (not in the paper; 0 = off)

    def __post_init__(self) -> None:
        if self.normalization not in NORMALIZATIONS:
            raise ValueError(f"normalization must be one of {NORMALIZATIONS}, got {self.normalization!r}")
        if self.consistency_weight < 0:
            raise ValueError(f"consistency_weight must be >= 0, got {self.consistency_weight}")
        if not 1 <= self.num_scales <= 4:
            raise ValueError(f"num_scales must be 1..4 (the Depth-CNN has 4 outputs), got {self.num_scales}")


@dataclass(frozen=True)
class LossOutput:
    """Losses of one batch (all scalars; ``terms`` holds every named part, for logging and NaN checks)."""

    total: Tensor
    photometric: Tensor
    smoothness: Tensor
    mean_inv_depth: Tensor  # mean raw (un-normalised) finest inverse depth, detached: the scale curve of Fig. 3
    inv_depth_std: Tensor | None = None  # mean over images of the spatial std of the raw finest inverse depth, detached
    scale_anchor: Tensor | None = None  # scale_anchor_loss of the raw pyramid, mean over the batch (not in total)
    terms: dict[str, Tensor] = field(default_factory=dict)
    T_src_ref: Tensor | None = None  # (B, 2, 4, 4) poses used, detached


class PoseStrategy(nn.Module):
    """Base class: ``forward(images, K, inv_depth_ref) -> T_src_ref`` (B, 2, 4, 4).

    ``images`` (B, 3, 3, H, W) RGB in [0, 1], ``K`` (B, 3, 3) at (H, W), ``inv_depth_ref``
    (B, 1, H, W) the (normalised) finest inverse depth of I2; ``net_images`` (optional keyword) the
    Pose-CNN's input when it is augmented (DDVO always aligns ``images``, the frames the loss
    compares). ``pose_net`` is the Pose-CNN or None; :meth:`trainable_parameters` are what the
    optimiser updates besides the Depth-CNN.
    """

    name = ""

    def __init__(self, pose_net: PoseNet | None = None) -> None:
        super().__init__()
        self.pose_net = pose_net

    def trainable_parameters(self) -> list[nn.Parameter]:
        return [p for p in self.parameters() if p.requires_grad]


def _pose_cnn_poses(pose_net: PoseNet, images: Tensor) -> Tensor:
    B, _, _, H, W = images.shape
    twists = pose_net(normalize_input(images).reshape(B, 9, H, W))
    return se3_exp(twists)


class PoseCnnStrategy(PoseStrategy):
    """Poses from the Pose-CNN, trained with the Depth-CNN (the gradient does not pass through depth)."""

    name = "posecnn"

    def __init__(self, pose_net: PoseNet) -> None:
        super().__init__(pose_net)

    def forward(self, images: Tensor, K: Tensor, inv_depth_ref: Tensor, net_images: Tensor | None = None) -> Tensor:
        return _pose_cnn_poses(self.pose_net, images if net_images is None else net_images)


def _ddvo_pairs(images: Tensor, K: Tensor, inv_depth_ref: Tensor, config: DdvoTorchConfig,
                T_init: Tensor | None) -> Tensor:
    """DDVO of both sources against I2 in one batched call of size 2B; returns (B, 2, 4, 4).

    With ``config.differentiable`` off it runs without autograd, so the pose is a constant of the
    loss (the supplement's non-differentiable "DVO").
    """
    B = images.shape[0]
    ref = images[:, REFERENCE]
    src = torch.cat([images[:, s] for s in SOURCES], dim=0)
    init = None if T_init is None else T_init.transpose(0, 1).reshape(2 * B, 4, 4)
    with torch.set_grad_enabled(torch.is_grad_enabled() and config.differentiable):
        out = ddvo_track(torch.cat([ref, ref]), torch.cat([inv_depth_ref, inv_depth_ref]), src,
                         torch.cat([K, K]), config, init)
    return out.T_src_ref.reshape(2, B, 4, 4).transpose(0, 1)


class DdvoStrategy(PoseStrategy):
    """Poses by DDVO from the identity (nothing to learn; gradients reach the depth through it)."""

    name = "ddvo"

    def __init__(self, config: DdvoTorchConfig | None = None) -> None:
        super().__init__(None)
        self.config = DdvoTorchConfig() if config is None else config

    def forward(self, images: Tensor, K: Tensor, inv_depth_ref: Tensor, net_images: Tensor | None = None) -> Tensor:
        return _ddvo_pairs(images, K, inv_depth_ref, self.config, None)


class HybridStrategy(PoseStrategy):
    """A frozen Pose-CNN initialises DDVO (paper section 5.1, "Pose-CNN + DDVO"); by default DDVO
    runs on the finest level only."""

    name = "hybrid"

    def __init__(self, pose_net: PoseNet, config: DdvoTorchConfig | None = None) -> None:
        super().__init__(pose_net.requires_grad_(False).eval())
        self.config = DdvoTorchConfig(levels=1) if config is None else config

    def train(self, mode: bool = True) -> HybridStrategy:
        super().train(mode)
        self.pose_net.eval()
        return self

    def forward(self, images: Tensor, K: Tensor, inv_depth_ref: Tensor, net_images: Tensor | None = None) -> Tensor:
        with torch.no_grad():
            T_init = _pose_cnn_poses(self.pose_net, images if net_images is None else net_images)
        return _ddvo_pairs(images, K, inv_depth_ref, self.config, T_init)


def build_strategy(name: str, *, pose_net: PoseNet | None = None, ddvo: DdvoTorchConfig | None = None) -> PoseStrategy:
    """The strategy called ``name`` ("posecnn", "ddvo" or "hybrid"); the first and last need ``pose_net``.

    ``ddvo`` defaults to 5 levels for "ddvo" and to the finest level only for "hybrid" (section 5.1).
    """
    if name not in STRATEGIES:
        raise ValueError(f"unknown pose strategy {name!r}; expected one of {STRATEGIES}")
    if name == "ddvo":
        return DdvoStrategy(ddvo)
    if pose_net is None:
        raise ValueError(f"pose strategy {name!r} needs a Pose-CNN")
    return PoseCnnStrategy(pose_net) if name == "posecnn" else HybridStrategy(pose_net, ddvo)


def predict_triplet_inverse_depth(depth_net: nn.Module, images: Tensor, num_scales: int = 4) -> list[Tensor]:
    """Raw Depth-CNN outputs of the three frames: ``num_scales`` tensors (B, 3, 1, h, w), finest first."""
    B, F, C, H, W = images.shape
    outputs = depth_net(normalize_input(images.reshape(B * F, C, H, W)))[:num_scales]
    return [d.reshape(B, F, 1, d.shape[-2], d.shape[-1]) for d in outputs]


def _appearance_term(images: Tensor, inv_depth: Tensor, T_src_ref: Tensor, T_ref_src: Tensor, K: Tensor,
                     ssim_weight: float) -> Tensor:
    """Bidirectional appearance loss of one scale, summed over the 4 directed pairs, mean over the batch.

    I1 and I3 warped into I2 (depth D2, ``T_src_ref``), I2 warped into I1 and I3 (depths D1, D3,
    ``T_ref_src``); the four warps run as one batch of size 4B.
    """
    B = images.shape[0]
    ref, d_ref = images[:, REFERENCE], inv_depth[:, REFERENCE]
    src = [images[:, s] for s in SOURCES]
    d_src = [inv_depth[:, s] for s in SOURCES]
    warped, mask = inverse_warp(
        torch.cat([src[0], src[1], ref, ref]),
        torch.cat([d_ref, d_ref, d_src[0], d_src[1]]),
        torch.cat([T_src_ref[:, 0], T_src_ref[:, 1], T_ref_src[:, 0], T_ref_src[:, 1]]),
        K.repeat(4, 1, 1),
    )
    target = torch.cat([ref, ref, src[0], src[1]])
    per_pair = photometric_loss(warped, target, mask, ssim_weight).reshape(4, B)
    return per_pair.sum(0).mean()


def _consistency_term(raw: Tensor, inv_depth: Tensor, T_src_ref: Tensor, K: Tensor) -> Tensor:
    """Geometric consistency of the finest scale, summed over I1 and I3, mean over the batch.

    I2's inverse depth (the one the pose was fitted to, so in the pose's unit) is moved into each
    source camera and compared with the source's raw inverse depth, put in I2's unit by I2's own
    factor (normalised / raw). The appearance loss sees every frame normalised and so cannot tell
    whether the network gives neighbouring frames one unit; this term can: a source predicted at
    another unit than I2 costs ``|c - 1| / (c + 1)`` at every pixel. Both sides keep their gradient.
    """
    B = raw.shape[0]
    d_ref = inv_depth[:, REFERENCE]
    unit = d_ref.flatten(1).mean(1) / raw[:, REFERENCE].flatten(1).mean(1)
    u, v, inv_in_src, in_front = project_with_inverse_depth(
        torch.cat([d_ref, d_ref]), torch.cat([T_src_ref[:, 0], T_src_ref[:, 1]]), K.repeat(2, 1, 1))
    src = torch.cat([raw[:, s] for s in SOURCES]) * unit.repeat(2)[:, None, None, None]
    sampled, inside = sample_image(src, u, v)
    mask = inside * (in_front[:, None] & (sampled > 0)).to(src.dtype)
    return depth_consistency_loss(inv_in_src[:, None], sampled, mask).reshape(2, B).sum(0).mean()


def compute_losses(batch: TripletBatch, depth_net: nn.Module, strategy: PoseStrategy, cfg: LossConfig) -> LossOutput:
    """Training loss of a batch of triplets (paper eq. 15 summed over scales).

    ``depth_net`` is a :class:`~training.nets.depth.DepthNet` (or any module with its interface:
    normalised (N, 3, H, W) in, a list of inverse-depth scales out); ``strategy`` gives the poses
    from the normalised (when ``cfg.normalize``) finest inverse depth of I2. The networks see
    ``batch.network_images`` (augmented, when the trainer augments), the losses ``batch.images``.

    ``total = sum_k appearance_k + smoothness_weight * sum_s smoothness_s`` (+ ``consistency_weight``
    times the geometric consistency, when on); terms are named ``photometric/s{k}`` (k = 0 finest),
    ``smoothness/s{s}`` and ``consistency/s0``. ``scale_anchor`` (not in the
    paper, not in ``total``) is the trainer's regulariser of the raw scale, ``optim.scale_anchor_weight``.
    """
    images, K = batch.images, batch.K
    B, F, C, H, W = images.shape
    raw = predict_triplet_inverse_depth(depth_net, batch.network_images, cfg.num_scales)
    inv_depth = normalize_inverse_depth(raw, cfg.normalization) if cfg.normalize else raw
    augmented = {} if batch.net_images is None else {"net_images": batch.net_images}
    T_src_ref = strategy(images, K, inv_depth[0][:, REFERENCE], **augmented)
    T_ref_src = se3_inverse(T_src_ref)

    flat = images.reshape(B * F, C, H, W)
    levels = max(cfg.num_scales, max(cfg.smoothness_scales, default=0) + 1)
    image_pyr = [x.reshape(B, F, C, x.shape[-2], x.shape[-1]) for x in pyramid(flat, levels)]
    K_pyr = intrinsics_pyramid(K, cfg.num_scales)
    terms: dict[str, Tensor] = {}
    for k in range(cfg.num_scales):
        ssim_weight = cfg.ssim_weight if k == 0 else 0.0
        terms[f"photometric/s{k}"] = _appearance_term(image_pyr[k], inv_depth[k], T_src_ref, T_ref_src, K_pyr[k], ssim_weight)
    photometric = torch.stack([terms[f"photometric/s{k}"] for k in range(cfg.num_scales)]).sum()

    depth_pyr = pyramid(inv_depth[0].reshape(B * F, 1, H, W), levels)
    smooth_parts = []
    for s in cfg.smoothness_scales:
        weight_image = image_pyr[s].reshape(B * F, C, *image_pyr[s].shape[-2:]) if cfg.edge_aware else None
        term = smoothness_loss(depth_pyr[s], weight_image).reshape(B, F).sum(1).mean()
        terms[f"smoothness/s{s}"] = term
        smooth_parts.append(term)
    smoothness = torch.stack(smooth_parts).sum() if smooth_parts else photometric.new_zeros(())
    total = photometric + cfg.smoothness_weight * smoothness
    if cfg.consistency_weight > 0:
        terms["consistency/s0"] = _consistency_term(raw[0], inv_depth[0], T_src_ref, K)
        total = total + cfg.consistency_weight * terms["consistency/s0"]
    return LossOutput(
        total=total, photometric=photometric, smoothness=smoothness,
        mean_inv_depth=raw[0].detach().mean(), inv_depth_std=raw[0].detach().flatten(2).std(2).mean(),
        scale_anchor=scale_anchor_loss(raw).mean(), terms=terms, T_src_ref=T_src_ref.detach(),
    )
