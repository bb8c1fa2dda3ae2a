"""The next frame is read and its depth predicted in a worker thread: same numbers, in order,
errors where they belong, and never more than one frame read ahead."""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from vo.data.kitti import KittiOdometrySequence
from vo.depth import make_depth_source
from vo.pipeline import run_pipeline
from vo.prefetch import OneAhead
from vo.run_config import RunConfig

FRAMES = 30


@pytest.fixture(scope="module")
def clip_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from vo.data.synth import ensure_sequence

    return ensure_sequence(tmp_path_factory.mktemp("prefetch"), "03", frames=FRAMES, progress=False)


def test_one_ahead_returns_every_result_in_order_and_starts_the_next_in_the_background() -> None:
    calls: list[str] = []
    second_started = threading.Event()

    def produce() -> int:
        calls.append(threading.current_thread().name)
        if len(calls) == 2:
            second_started.set()
        return len(calls)

    with OneAhead(produce) as reader:
        assert reader.take() == 1
        # The second call runs while the caller is still busy with the first result.
        assert second_started.wait(timeout=10)
        assert [reader.take() for _ in range(3)] == [2, 3, 4]
        assert reader.take(ahead=False) == 5
    assert len(calls) == 5  # nothing started after ahead=False
    assert all(name.startswith("prefetch") for name in calls)


def test_one_ahead_disabled_calls_in_the_caller_only_when_asked() -> None:
    calls: list[str] = []

    def produce() -> int:
        calls.append(threading.current_thread().name)
        return len(calls)

    with OneAhead(produce, enabled=False) as reader:
        assert [reader.take() for _ in range(3)] == [1, 2, 3]
        assert len(calls) == 3
    assert set(calls) == {threading.current_thread().name}


def test_one_ahead_raises_a_failure_at_the_take_that_asks_for_it() -> None:
    def produce(state: list[int] = []) -> int:  # noqa: B006 - the call counter
        state.append(1)
        if len(state) == 3:
            raise RuntimeError("third call failed")
        return len(state)

    with OneAhead(produce) as reader:
        assert reader.take() == 1
        assert reader.take() == 2  # the third call has already failed in the worker by now, or soon
        with pytest.raises(RuntimeError, match="third call failed"):
            reader.take()


class _CountingSource:
    """A frame source that counts the frames read from it."""

    def __init__(self, source: KittiOdometrySequence) -> None:
        self.source = source
        self.native_size, self.gt, self.K = source.native_size, source.gt, source.K
        self.read = 0

    def __len__(self) -> int:
        return len(self.source)

    def stream(self):
        for frame in self.source.stream():
            self.read += 1
            yield frame


@pytest.mark.parametrize("ba", [False, True])
def test_prefetch_gives_the_same_trajectory_and_reads_no_frame_past_the_limit(clip_root: Path, ba: bool) -> None:
    runs = {}
    for prefetch in (False, True):
        source = _CountingSource(KittiOdometrySequence(clip_root, "03", camera=2, with_depth=True))
        config = RunConfig(max_frames=FRAMES - 5)
        config = replace(config, depth=replace(config.depth, prefetch=prefetch), ba=replace(config.ba, enabled=ba))
        result = run_pipeline(source, make_depth_source("gt"), config, progress=False)
        assert result.failure is None and len(result.frames) == FRAMES - 5
        assert source.read == FRAMES - 5
        runs[prefetch] = result
    np.testing.assert_array_equal(runs[True].est.T_world_cam, runs[False].est.T_world_cam)
    np.testing.assert_array_equal(runs[True].raw.T_world_cam, runs[False].raw.T_world_cam)
    assert runs[False].timings_s["wait"] == 0.0 and runs[True].timings_s["depth"] > 0.0
