"""A new keyframe's points checked against the previous keyframe along their epipolar lines.

A single-image network's depth is wrong in shape in places (docs/mapping.md: on real KITTI 06 only
its pixels within 5 % of stereo give stereo-like poses), and a prior held at a wrong depth keeps
the window from correcting it. Before a new keyframe's points enter the window, each one's
photometric energy over its pattern is evaluated in the previous keyframe (at the front end's
pose) for inverse depths ``d_prior * c``, ``c`` spaced evenly in ``log`` over
``[1 / range, range]`` (DSO's immature points search the same segment of the epipolar line, in
every frame until the point is activated; here it is one search, against one keyframe).

A point is *contradicted* when the search has a clear answer that is not the prior: the best
candidate's energy is under ``ratio`` times that at the prior, and every candidate more than two
steps away from the best has at least twice its energy (a single, distinct minimum, as DSO's
quality test asks of a traced point). A contradicted point starts at the best candidate and its
prior is weakened (``ba.depth_check_weight``); any other point keeps its prior. Along the line the
pattern moves by under a pixel where the parallax is small (near the focus of expansion, far
points), so the energies there are flat and the prior stands.
"""

from __future__ import annotations

import numpy as np

from vo.mapping.photometric import Observations, evaluate, huber_cost

#: The best candidate must beat the prior's energy by this factor to contradict it.
RATIO = 0.5


def epipolar_check(
    rays: np.ndarray,
    prior_inv_depth: np.ndarray,
    host_intensity: np.ndarray,
    gradient_weight: np.ndarray,
    T_world: np.ndarray,
    affine: np.ndarray,
    images: list[np.ndarray],
    K: np.ndarray,
    huber_delta: float,
    *,
    search_range: float = 2.0,
    steps: int = 25,
    min_scale: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """The inverse depth the search found for each point and whether it contradicts the prior.

    Args:
        rays: (P, 8, 3) each point's pattern rays in the host (slot 0).
        prior_inv_depth: (P,) inverse depths the depth source gives (the window's unit).
        host_intensity: (P, 8) the pattern's intensities in the host.
        gradient_weight: (P, 8) DSO's gradient weights of the pattern.
        T_world: (2, 4, 4) ``T_world_cam`` of the host (slot 0) and the keyframe searched in (slot 1).
        affine: (2, 2) their affine brightness parameters.
        images: their (H, W, 3) intensity, gx, gy stacks.
        K: 3x3 intrinsics.
        huber_delta: Huber threshold (intensity levels).
        search_range: candidates span ``prior / range`` to ``prior * range`` in inverse depth.
        steps: candidates (odd, so that the prior itself is one).
        min_scale: as :func:`vo.mapping.photometric.evaluate`.

    Returns:
        (best inverse depth (P,), contradicted (P,) bool).
    """
    if steps < 5 or steps % 2 == 0:
        raise ValueError(f"steps must be odd and at least 5, got {steps}")
    P = len(prior_inv_depth)
    factors = np.exp(np.linspace(-np.log(search_range), np.log(search_range), steps))
    candidates = (prior_inv_depth[:, None] * factors[None, :]).reshape(-1)
    point = np.repeat(np.arange(P), steps)
    obs = Observations(point=np.arange(P * steps), host=np.zeros(P * steps, np.int64), target=np.ones(P * steps, np.int64))
    ev = evaluate(obs, rays[point], candidates, host_intensity[point], gradient_weight[point], T_world, affine, images,
                  K, huber_delta, jacobians=False, min_scale=min_scale)
    seen = ev.in_view.all(axis=1)
    cost = (gradient_weight[point] * huber_cost(ev.residual, huber_delta)).sum(axis=1)
    energy = np.where(seen, cost, np.inf).reshape(P, steps)
    best = energy.argmin(axis=1)
    e_best = energy[np.arange(P), best]
    e_prior = energy[:, steps // 2]
    far = np.abs(np.arange(steps)[None, :] - best[:, None]) > 2
    e_other = np.where(far, energy, np.inf).min(axis=1)
    enough = np.isfinite(energy).sum(axis=1) > steps // 2  # most of the segment in view
    contradicted = (enough & np.isfinite(e_prior) & (e_best < RATIO * e_prior) & (e_other >= 2.0 * e_best)
                    & (np.abs(best - steps // 2) > 1))
    return candidates.reshape(P, steps)[np.arange(P), best], contradicted
