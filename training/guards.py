"""Guards that stop a training run that has gone wrong, saying what went wrong."""

from __future__ import annotations

from collections.abc import Iterable

import torch
from torch import Tensor, nn

from vo.errors import VoError


class TrainingError(VoError):
    """Training cannot go on (non-finite loss or gradient, depth collapse, diverged ranks)."""


class NonFiniteLossError(TrainingError):
    """A loss term or gradient became NaN or Inf."""


class DepthCollapseError(TrainingError):
    """The mean inverse depth stayed near zero: the scene is drifting to infinity (paper Fig. 3)."""


class DepthSaturationError(TrainingError):
    """The Depth-CNN's sigmoid saturated: constant inverse depth maps, no gradient left to learn from."""


def non_finite_terms(terms: dict[str, Tensor]) -> list[str]:
    """Names of the terms whose value is NaN or Inf, in the order given."""
    return [name for name, value in terms.items() if not bool(torch.isfinite(value.detach()).all())]


def nonfinite_message(step: int, terms: dict[str, Tensor], bad: list[str]) -> str:
    values = ", ".join(f"{name} = {float(terms[name].detach().float().mean()):g}" for name in bad)
    return (f"step {step}: non-finite loss term {bad[0]!r} ({values}); training stopped before the update, "
            "the last checkpoint is intact")


def non_finite_gradients(named_parameters: Iterable[tuple[str, nn.Parameter]]) -> list[str]:
    """Names of the parameters whose gradient holds NaN or Inf."""
    return [name for name, p in named_parameters if p.grad is not None and not bool(torch.isfinite(p.grad).all())]


class CollapseDetector:
    """Counts consecutive steps with the mean raw inverse depth below ``threshold``.

    The network's inverse depth is ``10 sigmoid + 0.01``; without normalisation the training can
    push it to its floor (depth to infinity, paper section 2.1 and Fig. 3).
    """

    def __init__(self, threshold: float, patience: int, count: int = 0) -> None:
        self.threshold = threshold
        self.patience = patience
        self.count = count

    def update(self, step: int, mean_inv_depth: float) -> None:
        """Record one step; raises :class:`DepthCollapseError` after ``patience`` low steps in a row."""
        self.count = self.count + 1 if mean_inv_depth < self.threshold else 0
        if self.patience > 0 and self.count >= self.patience:
            raise DepthCollapseError(
                f"step {step}: depth collapse: the mean inverse depth has been below {self.threshold:g} for "
                f"{self.count} consecutive steps (now {mean_inv_depth:.4g}); the predicted scene is drifting to "
                "infinity. Train with the inverse-depth normalisation (loss.normalize=true, the 'posecnn' config) "
                "or stop earlier (the paper reports the baseline at epoch 10)"
            )


class SaturationDetector:
    """Counts consecutive steps on which the Depth-CNN's ``10 sigmoid + 0.01`` output is saturated.

    Saturated means: the mean raw finest inverse depth within ``tolerance`` (relative) of the upper
    bound ``upper`` (the sigmoid at 1 everywhere), or the mean over images of each image's spatial
    standard deviation of the raw finest inverse depth below ``min_std`` (a constant map, at either
    bound). There the sigmoid's derivative vanishes, so the depth cannot learn again (the
    normalised map is constant and the smoothness exactly 0).
    """

    def __init__(self, upper: float, tolerance: float, min_std: float, patience: int, count: int = 0) -> None:
        self.upper = upper
        self.tolerance = tolerance
        self.min_std = min_std
        self.patience = patience
        self.count = count

    def update(self, step: int, mean_inv_depth: float, inv_depth_std: float) -> None:
        """Record one step; raises :class:`DepthSaturationError` after ``patience`` saturated steps in a row."""
        near_upper = mean_inv_depth >= self.upper * (1.0 - self.tolerance)
        flat = inv_depth_std < self.min_std
        self.count = self.count + 1 if (near_upper or flat) else 0
        if self.patience > 0 and self.count >= self.patience:
            what = (f"the mean raw inverse depth has been within {self.tolerance:.0%} of the upper bound "
                    f"{self.upper:g} of 10 sigmoid + 0.01" if near_upper else
                    f"the per-image spatial std of the raw inverse depth has been below {self.min_std:g}")
            raise DepthSaturationError(
                f"step {step}: depth saturation: {what} for {self.count} consecutive steps (mean "
                f"{mean_inv_depth:.4g}, std {inv_depth_std:.3g}): the Depth-CNN's sigmoid is saturated, every "
                "depth map is constant and its gradient has vanished, so the depth will not learn again. Restart "
                "from an earlier checkpoint or from scratch with the scale anchor on (optim.scale_anchor_weight, "
                "default 0.01; raise it, e.g. 0.1) and/or a lower learning rate (optim.lr); see docs/training.md"
            )
