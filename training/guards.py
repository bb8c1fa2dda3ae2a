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
