"""Time windows for truncated-rollout losses, as views (no copies)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
from numpy.typing import NDArray

__all__ = ["chunk_bounds", "sliding_windows"]


def chunk_bounds(n_steps: int, length: int) -> Iterator[tuple[int, int]]:
    """Consecutive ``[start, stop)`` step ranges of at most ``length`` covering ``n_steps``.

    Truncated back-propagation through time rolls a batch of episodes forward
    chunk by chunk, carrying the (detached) state from one chunk to the next,
    so latent states always start from the model's own estimate of them.

    Examples
    --------
    >>> list(chunk_bounds(5, 2))
    [(0, 2), (2, 4), (4, 5)]
    """
    if n_steps < 0 or length < 1:
        raise ValueError(f"need n_steps >= 0 and length >= 1, got {n_steps}, {length}")
    for start in range(0, n_steps, length):
        yield start, min(start + length, n_steps)


def sliding_windows(a: NDArray[np.float64], length: int, stride: int = 1) -> NDArray[np.float64]:
    """Read-only windows over the time axis (axis 1) of ``a (E, K, ...)``.

    Returns a view of shape ``(E, n_windows, length, ...)``; nothing is copied.
    """
    if a.ndim < 2 or not 1 <= length <= a.shape[1]:
        raise ValueError(f"need a (E, K, ...) with 1 <= length <= K, got {a.shape}, {length}")
    w = np.lib.stride_tricks.sliding_window_view(a, length, axis=1)[:, ::stride]
    return np.moveaxis(w, -1, 2)
