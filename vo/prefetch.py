"""One call ahead in a worker thread: the next frame is read and its depth predicted while the
current one is tracked.

Reading, resizing and the depth network take a fifth to a third of a frame's time (with and
without the bundle adjustment) and depend on nothing the tracker computes, so on two cores they
can overlap with tracking and the bundle adjustment (onnxruntime, OpenCV, numpy and the numba
kernels release the GIL). The calls still run one at
a time and in order, on the same inputs, so the run's numbers are the same as without it.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Generic, TypeVar

T = TypeVar("T")


class OneAhead(Generic[T]):
    """``take()`` returns the next result of ``produce()``; with ``enabled`` the call after it is
    already started in a worker thread while the caller works on this one.

    ``produce`` is only ever called once at a time, in order and in the one worker thread (in
    the caller's without ``enabled``), so it may read a generator or keep state. An exception it raised is raised again by the ``take()`` that
    asks for its result. Use as a context manager: leaving it waits for a call in flight and
    drops its result (a stop or a frame limit never reads further than one call ahead).
    """

    def __init__(self, produce: Callable[[], T], *, enabled: bool = True) -> None:
        self._produce = produce
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="prefetch") if enabled else None
        self._pending: Future[T] | None = None

    def take(self, *, ahead: bool = True) -> T:
        """The next result (waits for the worker if it is still on it); ``ahead=False`` starts
        no further call (the caller knows this is the last one it needs)."""
        if self._pool is None:
            return self._produce()
        pending, self._pending = self._pending, None
        result = (pending or self._pool.submit(self._produce)).result()
        if ahead:
            self._pending = self._pool.submit(self._produce)
        return result

    def close(self) -> None:
        """Wait for the call in flight, if any, drop its result and stop the worker."""
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
        self._pending = None

    def __enter__(self) -> OneAhead[T]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
