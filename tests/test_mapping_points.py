"""tools/mapping_points.py: the shape errors it reports, and the window's retired points it reads."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
from dvo_scene import K_416, PlaneWorld, forward_trajectory

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))

import mapping_points  # noqa: E402

from vo.mapping import BAConfig, LocalMapper, RetiredKeyframe  # noqa: E402


def _retired(prior: np.ndarray, refined: np.ndarray, observed: np.ndarray, u: np.ndarray, v: np.ndarray,
             depth: np.ndarray, front: np.ndarray) -> RetiredKeyframe:
    return RetiredKeyframe(index=0, u=u.astype(np.float32), v=v.astype(np.float32), prior_depth=prior,
                           refined_depth=refined, observed=observed, active=np.ones(len(u), bool), depth=depth,
                           front_depth=front)


def test_errors_ignore_the_unit_and_count_only_shape() -> None:
    rng = np.random.default_rng(0)
    reference = rng.uniform(5.0, 40.0, (20, 30)).astype(np.float32)
    reference[0, :] = 0.0  # no true depth on the first row
    v, u = np.divmod(np.arange(600), 30)
    ref = reference[v, u].astype(np.float64)
    noise = np.where(rng.random(600) < 0.5, 0.02, 0.10) * rng.choice([-1.0, 1.0], 600)
    prior = 3.0 * ref * np.exp(noise)  # another unit and 2 % or 10 % shape errors
    refined = 0.5 * ref  # exact shape in yet another unit
    observed = (np.arange(600) % 2).astype(np.int32)
    dense = (7.0 * reference * np.exp(0.2 * (rng.random(reference.shape) < 0.5))).astype(np.float32)
    e = mapping_points.keyframe_errors(_retired(prior, refined, observed, u, v, dense, 2.0 * reference), reference)
    assert len(e["prior"]) == 570  # the 30 points without true depth are left out
    np.testing.assert_allclose(e["refined"], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.sort(np.abs(e["prior"]))[[0, -1]], [0.0, 0.12], atol=0.03)
    s = mapping_points.summarise([e, e])
    assert s["keyframes"] == 2 and s["points"] == 1140 and abs(s["observed_share"] - 0.5) < 0.01
    assert s["refined_median_observed"] < 1e-12 and s["refined_within_all"] == 1.0
    assert 0.3 < s["prior_within_all"] < 0.7  # the 2 % half within 5 %, the 10 % half not
    # a constant depth over 5-40 m: its shape error is the spread of log depth, far beyond either
    assert s["constant_median_all"] > 0.3
    # dense: half the pixels 20 % off in log, the rest exact (median error 0 or 0.2 by the split); front: exact
    assert s["dense_front_median"] < 1e-6 and 0.4 < s["dense_given_within"] < 0.6
    assert mapping_points.keyframe_errors(_retired(prior[:10], refined[:10], observed[:10], u[:10], v[:10], dense,
                                                   dense), reference) is None  # too few points


def test_retired_keyframes_carry_what_the_window_was_given_and_gave_back() -> None:
    """The records the tool measures: the prior at the points is the depth the keyframe came with,
    the dense depth it came with is kept, and ``front_depth`` is what the front end got back."""
    world = PlaneWorld(seed=1)
    gt = forward_trajectory(9, seed=1)
    retired: list[RetiredKeyframe] = []
    mapper = LocalMapper(K_416, BAConfig(window=2, iterations=2), metric=False, on_retire=retired.append)
    given, returned = {}, {}
    for i in range(0, 9, 4):
        image, depth = world.render(gt[i])
        given[i] = (depth * 1.1).astype(np.float32)
        update = mapper.add_keyframe(i, image, given[i], gt[i], hold_poses=True)
        returned[i] = update.depth
    assert [r.index for r in retired] == [0]
    first, second = retired[0], mapper.keyframes[0]
    np.testing.assert_array_equal(first.depth, given[0])
    np.testing.assert_array_equal(first.front_depth, given[0])  # the first keyframe has no window to refine it
    u, v = first.u.astype(int), first.v.astype(int)
    np.testing.assert_allclose(first.prior_depth, given[0][v, u], rtol=1e-6)
    assert returned[4] is not None and second.front_depth is returned[4]
    np.testing.assert_allclose(second.T_world_cam, gt[4], atol=1e-12)  # held
