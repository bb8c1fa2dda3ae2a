"""A compact, growing store of 4x4 poses keyed by increasing frame index.

Per-frame records of a long run live here instead of in dicts or lists of small arrays: two
contiguous numpy arrays (indices and poses) that double their capacity when full, so appending
is amortised O(1), lookups are a binary search and the memory is 136 bytes per pose.
"""

from __future__ import annotations

import numpy as np


class PoseBuffer:
    """Poses ``T`` (4x4 float64) appended in increasing order of an integer key (frame index).

    Args:
        capacity: initial number of rows allocated.
    """

    def __init__(self, capacity: int = 256) -> None:
        self._indices = np.zeros(max(1, capacity), np.int64)
        self._poses = np.zeros((max(1, capacity), 4, 4))
        self._n = 0

    def __len__(self) -> int:
        return self._n

    def append(self, index: int, T: np.ndarray) -> None:
        """Add the pose of ``index``, which must be larger than every index already stored."""
        if self._n and index <= self._indices[self._n - 1]:
            raise ValueError(f"index {index} is not after the last one ({int(self._indices[self._n - 1])})")
        if self._n == len(self._indices):
            self._indices = np.concatenate([self._indices, np.zeros_like(self._indices)])
            self._poses = np.concatenate([self._poses, np.zeros_like(self._poses)])
        self._indices[self._n] = index
        self._poses[self._n] = T
        self._n += 1

    def _row(self, index: int) -> int | None:
        row = int(np.searchsorted(self._indices[: self._n], index))
        return row if row < self._n and self._indices[row] == index else None

    def __contains__(self, index: object) -> bool:
        return isinstance(index, int | np.integer) and self._row(int(index)) is not None

    def __getitem__(self, index: int) -> np.ndarray:
        """A copy of the pose of ``index`` (KeyError if absent)."""
        row = self._row(index)
        if row is None:
            raise KeyError(index)
        return self._poses[row].copy()

    def get(self, index: int, default: np.ndarray | None = None) -> np.ndarray | None:
        """The pose of ``index``, or ``default``."""
        row = self._row(index)
        return default if row is None else self._poses[row].copy()

    @property
    def indices(self) -> np.ndarray:
        """(N,) int64 keys in order (a read-only view)."""
        view = self._indices[: self._n]
        view.flags.writeable = False
        return view

    @property
    def poses(self) -> np.ndarray:
        """(N, 4, 4) float64 poses in key order (a read-only view)."""
        view = self._poses[: self._n]
        view.flags.writeable = False
        return view

    def to_dict(self) -> dict[int, np.ndarray]:
        """``{index: pose copy}`` (O(N): for the end of a run, not per frame)."""
        return {int(i): T.copy() for i, T in zip(self.indices, self.poses, strict=True)}
