"""Triplets from a prepared cache (or a weighted mix of two), horizontal flips and the seeded data order.

The data order of epoch ``e`` is a pure function of ``(seed, e)``: a permutation of the triplets
and one flip decision per triplet. A trainer that saves ``(epoch, position)`` therefore resumes
with exactly the batches an uninterrupted run would have seen, and ranks of a distributed run
take disjoint slices of the same order (:func:`shard`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import numpy as np
import torch

from training.batch import TripletBatch
from training.data.prepare import load_prepared_frame, read_cache
from vo.geometry import flip_intrinsics_horizontal


def flip_triplet(images: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mirror (3, H, W, C) frames left-right; the principal point becomes ``W - 1 - cx``."""
    width = images.shape[2]
    return np.ascontiguousarray(images[:, :, ::-1]), flip_intrinsics_horizontal(K, width)


def epoch_order(num_items: int, seed: int, epoch: int, *, flip: bool) -> tuple[np.ndarray, np.ndarray]:
    """The permutation of ``num_items`` triplets for ``epoch`` and a flip flag per position."""
    rng = np.random.default_rng([seed, epoch])
    order = rng.permutation(num_items)
    flips = rng.random(num_items) < 0.5 if flip else np.zeros(num_items, dtype=bool)
    return order, flips


def shard(position: int, batch_size: int, rank: int) -> slice:
    """Rank ``rank``'s slice of the epoch order for the global batch starting at ``position``."""
    start = position + rank * batch_size
    return slice(start, start + batch_size)


class TripletDataset:
    """All triplets ``(I1, I2, I3)`` (I2 the reference) of a cache written by ``prepare_cache``."""

    def __init__(self, cache_dir: str | os.PathLike) -> None:
        self.size_hw, self.clips = read_cache(cache_dir)
        self.triplets = [(c, j) for c, clip in enumerate(self.clips) for j in range(1, len(clip.frame_paths) - 1)]

    def __len__(self) -> int:
        return len(self.triplets)

    def load(self, index: int, *, flip: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Frames uint8 (3, H, W, 3) RGB and K (3, 3) float64 pixels of triplet ``index``."""
        c, j = self.triplets[index]
        clip = self.clips[c]
        images = np.stack([load_prepared_frame(clip.frame_paths[k], self.size_hw) for k in (j - 1, j, j + 1)])
        return flip_triplet(images, clip.K) if flip else (images, clip.K.copy())

    def batch(self, indices: Sequence[int], flips: Sequence[bool]) -> TripletBatch:
        """A ``TripletBatch`` (images (B, 3, 3, H, W) float32 in [0, 1], K (B, 3, 3) float32)."""
        loaded = [self.load(int(i), flip=bool(f)) for i, f in zip(indices, flips, strict=True)]
        return _stack(loaded)


def _stack(loaded: list[tuple[np.ndarray, np.ndarray]]) -> TripletBatch:
    images = np.stack([im for im, _ in loaded]).transpose(0, 1, 4, 2, 3)
    K = np.stack([k for _, k in loaded])
    return TripletBatch(
        images=torch.from_numpy(images.astype(np.float32) / 255.0),
        K=torch.from_numpy(K.astype(np.float32)),
    )


class MixedTripletDataset:
    """Two triplet sets as one, the second repeated so that it makes about ``share`` of the samples.

    Index ``i < len(primary)`` is the primary's triplet ``i``; the rest are the secondary's triplets,
    each ``repeats`` times. The data order stays a pure function of ``(seed, epoch)`` over this
    virtual length, so resumes and distributed shards work as with one set; each repeat of a
    secondary triplet gets its own flip draw.
    """

    def __init__(self, primary: TripletDataset, secondary: TripletDataset, share: float) -> None:
        if primary.size_hw != secondary.size_hw:
            raise ValueError(f"mixed triplet sets must have one size, got {primary.size_hw} and {secondary.size_hw}")
        if not 0.0 < share < 1.0:
            raise ValueError(f"share must be in (0, 1), got {share}")
        self.primary, self.secondary = primary, secondary
        self.size_hw = primary.size_hw
        self.repeats = max(1, round(share * len(primary) / ((1.0 - share) * len(secondary))))

    @property
    def share(self) -> float:
        """The fraction of samples that come from the secondary set (``share`` after rounding the repeats)."""
        return self.repeats * len(self.secondary) / len(self)

    def __len__(self) -> int:
        return len(self.primary) + self.repeats * len(self.secondary)

    def _locate(self, index: int) -> tuple[TripletDataset, int]:
        if not 0 <= index < len(self):
            raise IndexError(f"triplet {index} of {len(self)}")
        if index < len(self.primary):
            return self.primary, index
        return self.secondary, (index - len(self.primary)) % len(self.secondary)

    def load(self, index: int, *, flip: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """Frames (3, H, W, 3) uint8 and K (3, 3) of virtual triplet ``index``."""
        dataset, i = self._locate(index)
        return dataset.load(i, flip=flip)

    def batch(self, indices: Sequence[int], flips: Sequence[bool]) -> TripletBatch:
        """A ``TripletBatch`` of virtual triplets, as :meth:`TripletDataset.batch`."""
        loaded = [self.load(int(i), flip=bool(f)) for i, f in zip(indices, flips, strict=True)]
        return _stack(loaded)
