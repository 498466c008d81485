"""Gaussian temporal smoothing of FAP tracks with a bounded kernel (paper section 5).

The kernel has a finite radius so that a stream can apply exactly the same filter with a
delay of ``radius`` frames; edges repeat the first/last frame.
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import InputError

DEFAULT_TRUNCATE = 2.5


def kernel_radius(sigma: float, truncate: float = DEFAULT_TRUNCATE) -> int:
    """Half-width in frames of the Gaussian kernel for ``sigma`` (0 for no smoothing)."""
    if sigma < 0 or not math.isfinite(sigma):
        raise InputError(f"smoothing sigma must be >= 0 frames, got {sigma}")
    return int(math.ceil(truncate * sigma)) if sigma > 0 else 0


def gaussian_kernel(sigma: float, truncate: float = DEFAULT_TRUNCATE) -> np.ndarray:
    """Normalised Gaussian weights, shape ``(2 * radius + 1,)``."""
    radius = kernel_radius(sigma, truncate)
    if radius == 0:
        return np.ones(1)
    x = np.arange(-radius, radius + 1)
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def smooth(values: np.ndarray, sigma: float, truncate: float = DEFAULT_TRUNCATE) -> np.ndarray:
    """Smooth each column of ``values`` (n_frames, n) over time; edges held."""
    values = np.asarray(values, dtype=float)
    kernel = gaussian_kernel(sigma, truncate)
    radius = len(kernel) // 2
    if radius == 0 or len(values) == 0:
        return values.copy()
    padded = np.pad(values, ((radius, radius), (0, 0)), mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, len(kernel), axis=0)  # (T, n, K)
    return windows @ kernel
