"""tools/unit_floor.py: the network's unit per frame and the trajectory that follows it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from tests.conftest import load_tool
from vo.data.frame import Frame
from vo.depth.base import DepthMap
from vo.geometry import se3_exp

FRAMES = 12


@pytest.fixture(scope="module")
def tool():
    return load_tool("unit_floor")


class _UnitSource:
    """Rendered depth divided by ``exp(units[frame])``: a perfect shape at a known unit per frame."""

    def __init__(self, units: np.ndarray) -> None:
        self.units = units

    def predict(self, frame: Frame) -> DepthMap:
        return DepthMap.from_depth(frame.depth * np.float32(np.exp(-self.units[frame.index])), metric=False)


def test_frame_unit_is_the_median_log_ratio_over_the_counted_pixels(tool) -> None:
    true = np.array([[2.0, 4.0, 8.0, 100.0, 0.0]])
    predicted = np.array([[2.0 / 1.1, 4.0 / 1.1, 8.0 / 1.1, 1.0, 3.0]])
    u, abs_rel = tool.frame_unit(predicted, true, max_depth=80.0)  # 100 m and 0 left out
    assert u == pytest.approx(np.log(1.1)) and abs_rel == pytest.approx(0.0, abs=1e-12)
    predicted[0, 0] *= 0.5  # one of three pixels at half its depth: the median keeps the unit
    u, abs_rel = tool.frame_unit(predicted, true, max_depth=80.0)
    assert u == pytest.approx(np.log(1.1)) and abs_rel == pytest.approx(0.5 / 3)
    assert tool.frame_unit(predicted, np.zeros_like(true), max_depth=80.0) is None


def test_the_trajectory_follows_the_unit_and_nothing_else(tool) -> None:
    rng = np.random.default_rng(0)
    T = [np.eye(4)]
    for _ in range(9):
        T.append(T[-1] @ se3_exp(np.r_[rng.normal(0, 0.02, 3), rng.normal(0, 0.1, 2), 1.0]))
    T = np.array(T)
    same = tool.unit_following_trajectory(T, np.full(10, 0.3))
    np.testing.assert_allclose(same, T, atol=1e-9)
    units = np.r_[np.zeros(5), np.full(5, np.log(2.0))]  # the second half's depth half as far as it is
    est = tool.unit_following_trajectory(T, units)
    steps = lambda X: [np.linalg.inv(X[i]) @ X[i + 1] for i in range(len(X) - 1)]  # noqa: E731
    for i, (a, b) in enumerate(zip(steps(T), steps(est), strict=True)):
        np.testing.assert_allclose(b[:3, :3], a[:3, :3], atol=1e-12)
        ratio = np.linalg.norm(b[:3, 3]) / np.linalg.norm(a[:3, 3])
        assert ratio == pytest.approx(np.exp(np.mean(units) - units[i]))
    np.testing.assert_allclose(tool.with_step_lengths(T, est), est, atol=1e-9)  # its steps differ only in length
    doubled = T.copy()
    doubled[:, :3, 3] *= 2.0  # the same path at twice the size: every step twice as long
    np.testing.assert_allclose(tool.with_step_lengths(T, doubled), doubled, atol=1e-9)
    np.testing.assert_array_equal(tool.smooth(np.arange(6.0), 1), np.arange(6.0))
    wobble = 0.1 * np.sin(np.arange(10) / 2.0)
    corr, ratio = tool.follows_unit(T, tool.unit_following_trajectory(T, wobble), wobble, block=2, min_length=0.5)
    assert corr == pytest.approx(1.0, abs=1e-6) and ratio == pytest.approx(1.0, rel=1e-6)
    corr, _ = tool.follows_unit(T, tool.unit_following_trajectory(T, -wobble), wobble, block=2, min_length=0.5)
    assert corr == pytest.approx(-1.0, abs=1e-4)
    np.testing.assert_allclose(tool.smooth(np.r_[0.0, 0, 3, 0, 0], 3), [0, 1, 1, 1, 0])


def test_the_units_of_a_rendered_world_are_read_back(tool, tmp_path: Path) -> None:
    from vo.data.kitti import KittiOdometrySequence
    from vo.data.synth import ensure_sequence

    root = ensure_sequence(tmp_path / "synth", "01", frames=FRAMES, progress=False)
    seq = KittiOdometrySequence(root, "01", camera=2, with_depth=True)
    units = np.linspace(-0.05, 0.05, FRAMES)
    index, measured, abs_rel = tool.sequence_units(seq, _UnitSource(units), every=2, max_depth=80.0)
    np.testing.assert_array_equal(index, np.arange(0, FRAMES, 2))
    np.testing.assert_allclose(measured, units[index], atol=1e-5)
    np.testing.assert_allclose(abs_rel, 0.0, atol=1e-5)
    assert tool.main(["--root", str(tmp_path / "nowhere"), "--seq", "01"]) == 2
