"""Point selection for the bundle adjustment: strong gradients, spread over the image.

A point is a pixel of its host keyframe with an inverse depth; its photometric error is taken
over DSO's 8-pixel pattern around it (a spread pattern: one pixel's neighbourhood without
redundant neighbours).
"""

from __future__ import annotations

import numpy as np

#: DSO's residual pattern (offsets in pixels): the centre and 7 pixels around it.
PATTERN = np.array([[0, 0], [-1, 1], [1, -1], [-2, 0], [0, -2], [2, 0], [-1, -1], [0, 2]], dtype=np.float32)
#: Pixels a point keeps from the image border (the pattern reaches 2, the gradient 1 more).
BORDER = 4


def image_gradients(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Central-difference gradients (gx, gy) of a float32 image, 0 on the border."""
    g = np.asarray(gray, dtype=np.float32)
    gx = np.zeros_like(g)
    gy = np.zeros_like(g)
    gx[:, 1:-1] = 0.5 * (g[:, 2:] - g[:, :-2])
    gy[1:-1, :] = 0.5 * (g[2:, :] - g[:-2, :])
    return gx, gy


def select_points(gx: np.ndarray, gy: np.ndarray, valid: np.ndarray, count: int, *, block: int = 16,
                  min_gradient: float = 6.0) -> tuple[np.ndarray, np.ndarray]:
    """About ``count`` pixels (u, v) int arrays with strong gradients, spread over the image.

    The strongest valid pixel of each ``block`` x ``block`` cell whose gradient beats the cell's
    median by ``min_gradient`` is taken (DSO's region-adaptive threshold), then cells of half the
    size, and so on, until ``count`` is reached. Of more candidates, those of the larger cells are
    kept first and the last cell size's strongest fill the rest: trimming by strength alone would
    let the strongest edges take every place once the first cells are not enough (at 416x128, 214
    points then sat in about 72 of the 208 first cells, against one per cell for 150).

    Args:
        gx, gy: (H, W) image gradients.
        valid: (H, W) bool, where the point may be (valid depth, away from depth edges).
        count: points wanted.
        block: the first cell size in pixels.
        min_gradient: gradient magnitude a point must exceed its cell's median by.
    """
    H, W = gx.shape
    mag = np.hypot(gx, gy)
    usable = np.asarray(valid, dtype=bool).copy()
    usable[:BORDER] = usable[-BORDER:] = False
    usable[:, :BORDER] = usable[:, -BORDER:] = False
    chosen = np.zeros((H, W), dtype=bool)
    rank = np.zeros((H, W), dtype=np.int32)  # the pass that chose a pixel (0: the largest cells)
    size, level = block, 0
    while size >= 2 and chosen.sum() < count:
        rows, cols = H // size, W // size
        m = mag[: rows * size, : cols * size].reshape(rows, size, cols, size).transpose(0, 2, 1, 3)
        ok = (usable & ~chosen)[: rows * size, : cols * size].reshape(rows, size, cols, size).transpose(0, 2, 1, 3)
        m = m.reshape(rows, cols, -1)
        ok = ok.reshape(rows, cols, -1)
        median = np.median(m, axis=2, keepdims=True)
        score = np.where(ok & (m > median + min_gradient), m, -1.0)
        best = score.argmax(axis=2)
        strength = np.take_along_axis(score, best[..., None], axis=2)[..., 0]
        r, c = np.nonzero(strength > 0)
        v = r * size + best[r, c] // size
        u = c * size + best[r, c] % size
        chosen[v, u] = True
        rank[v, u] = level
        size //= 2
        level += 1
    v, u = np.nonzero(chosen)
    if len(u) > count:
        keep = np.lexsort((-mag[v, u], rank[v, u]))[:count]
        keep.sort()
        u, v = u[keep], v[keep]
    return u.astype(np.int32), v.astype(np.int32)
