"""tools/vo_error_budget.py: its oracle depth maps isolate what they claim to (shape, scale, pixels)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.conftest import load_tool
from vo.data.frame import Frame
from vo.depth.base import DepthMap


class _Fixed:
    """A depth source that gives the same relative-unit depth for every frame."""

    def __init__(self, depth: np.ndarray) -> None:
        self.depth = depth

    def predict(self, frame: Frame) -> DepthMap:
        return DepthMap.from_depth(self.depth, metric=False)


@pytest.fixture(scope="module")
def budget():
    return load_tool("vo_error_budget")


@pytest.fixture
def depths() -> tuple[np.ndarray, np.ndarray]:
    """Rendered depth g and a prediction p with a wrong unit (x0.02), a compressed range and noise."""
    rng = np.random.default_rng(0)
    g = rng.uniform(2.0, 60.0, (32, 48)).astype(np.float32)
    g[0, :5] = 0.0  # unknown
    p = (0.02 * np.where(g > 0, g, 1.0) ** 0.9 * rng.lognormal(0.0, 0.05, g.shape)).astype(np.float32)
    return p, g


def _variant(budget, name: str, p: np.ndarray, g: np.ndarray) -> np.ndarray:
    return budget.VARIANTS[name](p, g, budget.frame_scale(p, g))


def test_frame_scale_is_the_median_ratio_over_known_pixels(budget, depths):
    p, g = depths
    assert budget.frame_scale(p, g) == pytest.approx(float(np.median(g[g > 0] / p[g > 0])), rel=1e-6)
    assert budget.frame_scale(p, g) == pytest.approx(50.0, rel=0.5)  # undoes the fixture's x0.02


def test_model_shape_has_the_frames_exact_scale(budget, depths):
    p, g = depths
    out = _variant(budget, "model-shape", p, g)
    known = g > 0
    assert np.median(g[known] / out[known]) == pytest.approx(1.0, abs=1e-5)
    np.testing.assert_allclose(out / p, (out / p).flat[0], rtol=1e-5)  # p's shape, rescaled only


def test_model_scale_has_exact_shape_and_the_models_unit(budget, depths):
    p, g = depths
    out = _variant(budget, "model-scale", p, g)
    known = g > 0
    ratio = out[known] / g[known]
    np.testing.assert_allclose(ratio, ratio[0], rtol=1e-5)  # g's shape
    assert ratio[0] == pytest.approx(1.0 / np.median(g[known] / p[known]), rel=1e-5)  # in the model's unit


def test_within_5_percent_keeps_exactly_the_close_pixels(budget, depths):
    p, g = depths
    out = _variant(budget, "model-within-5%", p, g)
    s = np.median(g[g > 0] / p[g > 0])
    close = (g > 0) & (np.abs(s * p - g) <= 0.05 * g)
    assert 0.1 < close.mean() < 0.9  # the fixture leaves both kinds
    np.testing.assert_array_equal(out > 0, close)
    np.testing.assert_allclose(out[close], s * p[close], rtol=1e-5)


def test_oracle_source_combines_the_models_prediction_with_the_frames_depth(budget, depths):
    p, g = depths

    frame = Frame(index=0, timestamp=0.0, image=np.zeros(g.shape, np.uint8), K=np.eye(3), depth=g)
    source = budget.OracleDepthSource(_Fixed(p), "model-shape")
    out = source.predict(frame)
    assert source.needs_gt_depth and not out.metric
    np.testing.assert_allclose(out.depth, _variant(budget, "model-shape", p, g), rtol=1e-6)
    assert source.scales == [pytest.approx(float(np.median(g[g > 0] / p[g > 0])), rel=1e-5)]


def test_oracle_source_takes_a_reference_source_in_the_place_of_rendered_depth(budget, depths):
    p, g = depths

    reference = np.where(g > 0, g, np.inf).astype(np.float32)  # stereo marks unknown pixels inf, not 0
    frame = Frame(index=0, timestamp=0.0, image=np.zeros(g.shape, np.uint8), K=np.eye(3), depth=None)
    source = budget.OracleDepthSource(_Fixed(p), "model-scale", reference=_Fixed(reference))
    assert source.needs_stereo and not source.needs_gt_depth  # vo-run's reader then loads the right image
    np.testing.assert_allclose(source.predict(frame).depth, _variant(budget, "model-scale", p, g), rtol=1e-6)


@pytest.mark.parametrize("with_reference", [False, True])
def test_the_gt_variant_is_handed_over_as_depth_gt_or_stereo_hands_it(budget, depths, with_reference):
    """``gt`` stands for ``--depth gt`` (metric and exact) or, with a reference source,
    ``--depth stereo`` (metric, not exact): the tracker and the mapper treat metric depth
    differently from a network's, so the ratios against it would otherwise be against another
    run. Every other variant stays relative-unit depth."""
    p, g = depths

    frame = Frame(index=0, timestamp=0.0, image=np.zeros(g.shape, np.uint8), K=np.eye(3),
                  depth=None if with_reference else g)
    reference = _Fixed(g) if with_reference else None
    out = budget.OracleDepthSource(_Fixed(p), "gt", reference=reference).predict(frame)
    assert out.metric and out.exact == (not with_reference)
    np.testing.assert_allclose(out.depth, g, rtol=1e-6)
    for variant in ("model", "model-shape", "model-scale", "model-within-5%"):
        other = budget.OracleDepthSource(_Fixed(p), variant, reference=reference).predict(frame)
        assert not other.metric and not other.exact
