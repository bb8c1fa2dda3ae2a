"""The marginalisation prior: what a keyframe that left the window still says about the others.

When the oldest keyframe leaves, its points (and their depth priors) are eliminated from the
normal equations by the Schur complement, and the keyframe itself, the window's fixed anchor, is
conditioned on (a fixed variable drops out). What remains is a quadratic prior on the camera
blocks of the keyframes still in the window,

    E(delta) = g^T delta + 1/2 delta^T H delta,

with ``delta`` each keyframe's offset from where it was when the prior was made (pose:
``log(T0^-1 T)``, right-perturbed like the solver's step; brightness and prior scale:
differences). A later marginalisation relinearises it at the current estimate
(``g <- g + H delta``) before adding the next keyframe's points. DSO keeps the linearisation
point of such variables fixed for every residual that touches them (first-estimate Jacobians) so
that no spurious information enters along the unobservable directions; here the photometric
residuals are always relinearised and only the prior is fixed. The window's anchor still fixes
the gauge (pose) and, with fixed prior scales, the depth prior the scale, so the directions that
first-estimate Jacobians protect are held anyway (docs/mapping.md).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from vo.geometry import se3_inverse, se3_log
from vo.mapping.solver import BLOCK, SCALE, NormalEquations


@dataclass
class MarginalPrior:
    """``E = g^T delta + 1/2 delta^T H delta`` over the keyframes ``indices`` (frame numbers).

    Attributes:
        indices: frame indices of the keyframes it constrains, in window order.
        H: (9m, 9m) information.  g: (9m,) gradient at ``T0, affine0, scale0``.
        T0: (m, 4, 4), affine0: (m, 2), scale0: (m,): the linearisation point.
    """

    indices: list[int]
    H: np.ndarray
    g: np.ndarray
    T0: np.ndarray
    affine0: np.ndarray
    scale0: np.ndarray

    def _slots(self, window: list[int]) -> tuple[np.ndarray, np.ndarray]:
        """(positions in the prior, slots in the window) of the keyframes in both."""
        where = {index: s for s, index in enumerate(window)}
        mine = np.array([i for i, index in enumerate(self.indices) if index in where], dtype=np.int64)
        slots = np.array([where[self.indices[i]] for i in mine], dtype=np.int64)
        return mine, slots

    def _delta(self, mine: np.ndarray, slots: np.ndarray, T: np.ndarray, affine: np.ndarray,
               scale: np.ndarray) -> np.ndarray:
        delta = np.zeros(BLOCK * len(self.indices))
        for i, s in zip(mine, slots, strict=True):
            block = delta[BLOCK * i : BLOCK * (i + 1)]
            block[:6] = se3_log(se3_inverse(self.T0[i]) @ T[s])
            block[6:8] = affine[s] - self.affine0[i]
            block[SCALE] = scale[s] - self.scale0[i]
        return delta

    @staticmethod
    def _rows(mine: np.ndarray, slots: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        cols = np.arange(BLOCK)
        return ((BLOCK * mine)[:, None] + cols).ravel(), ((BLOCK * slots)[:, None] + cols).ravel()

    def energy(self, window: list[int], T: np.ndarray, affine: np.ndarray, scale: np.ndarray) -> float:
        """``E`` at the window's estimates."""
        mine, slots = self._slots(window)
        delta = self._delta(mine, slots, T, affine, scale)
        return float(self.g @ delta + 0.5 * delta @ self.H @ delta)

    def add_to(self, ne: NormalEquations, window: list[int], T: np.ndarray, affine: np.ndarray,
               scale: np.ndarray) -> None:
        """Add ``H`` and the gradient ``g + H delta`` at the window's estimates to ``ne``."""
        mine, slots = self._slots(window)
        if not len(mine):
            return
        delta = self._delta(mine, slots, T, affine, scale)
        grad = self.g + self.H @ delta
        src, dst = self._rows(mine, slots)
        ne.Hcc[np.ix_(dst, dst)] += self.H[np.ix_(src, src)]
        ne.bc[dst] += grad[src]


def marginalize_oldest(ne: NormalEquations, leaving: np.ndarray, window: list[int], T: np.ndarray,
                       affine: np.ndarray, scale: np.ndarray) -> MarginalPrior | None:
    """The prior that slot 0 and the points ``leaving`` (a mask) leave on slots 1.. of ``window``.

    ``ne`` holds the residuals to eliminate (those of the leaving points, their depth priors, the
    old prior) at the current estimates ``T, affine, scale``. The points are eliminated by the
    Schur complement; slot 0, held fixed as the anchor, is conditioned on (its rows dropped).
    Returns None when nothing is left to constrain.
    """
    if len(window) < 2:
        return None
    keep = leaving & (ne.Hpp > 0)
    Hcp = ne.Hcp[:, keep]
    S = ne.Hcc - (Hcp / ne.Hpp[keep]) @ Hcp.T
    gS = ne.bc - Hcp @ (ne.bp[keep] / ne.Hpp[keep])
    rest = slice(BLOCK, None)
    H = 0.5 * (S[rest, rest] + S[rest, rest].T)
    w, V = np.linalg.eigh(H)  # rounding can leave tiny negative eigenvalues
    H = (V * np.maximum(w, 0.0)) @ V.T
    if not np.any(w > 0):
        return None
    return MarginalPrior(indices=list(window[1:]), H=H, g=gS[rest].copy(), T0=T[1:].copy(),
                         affine0=affine[1:].copy(), scale0=scale[1:].copy())
