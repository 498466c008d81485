"""Gaussian temporal smoothing of FAP tracks with a bounded kernel (paper section 5), offline
and streaming with identical results.

The kernel has a finite radius so that a stream applies exactly the same filter with a delay
of ``radius`` frames; edges repeat the first / last frame.  When the output rate is lower than
the feature rate, the same Gaussian (widened to at least half the decimation step) is also the
anti-aliasing filter.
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
    return apply_kernel(values, gaussian_kernel(sigma, truncate))



def decimation_factor(frame_rate: float, output_rate: float) -> int:
    """Integer step from the feature rate to the output rate; a clear error otherwise."""
    if not output_rate > 0:
        raise InputError(f"output FAP rate must be positive, got {output_rate}")
    step = frame_rate / output_rate
    if abs(step - round(step)) > 1e-9 or round(step) < 1:
        raise InputError(
            f"output FAP rate {output_rate:g} must divide the feature rate {frame_rate:g} "
            f"(e.g. {', '.join(f'{frame_rate / k:g}' for k in (1, 2, 4, 5, 10))})"
        )
    return int(round(step))


def output_kernel(sigma_frames: float, step: int) -> np.ndarray:
    """The output Gaussian for a smoothing sigma and a decimation step."""
    sigma = max(float(sigma_frames), step / 2.0 if step > 1 else 0.0)
    return gaussian_kernel(sigma)


def apply_kernel(values: np.ndarray, kernel: np.ndarray) -> np.ndarray:
    """Apply ``kernel`` to each column of ``values`` (T, n) over time, edges held."""
    values = np.asarray(values, dtype=np.float64)
    radius = len(kernel) // 2
    if radius == 0 or len(values) == 0:
        return values.copy()
    padded = np.pad(values, ((radius, radius), (0, 0)), mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, len(kernel), axis=0)  # (T, n, K)
    return windows @ kernel


class StreamingFir:
    """The same filter on a stream: frame t is final once frame t + radius has arrived."""

    def __init__(self, kernel: np.ndarray, n_columns: int):
        self.kernel = np.asarray(kernel, dtype=np.float64)
        self.n_columns = int(n_columns)
        self.radius = len(self.kernel) // 2
        self._history: np.ndarray | None = None  # the last 2 * radius input frames (padded at start)
        self._last: np.ndarray | None = None

    def push(self, frames: np.ndarray) -> np.ndarray:
        frames = np.asarray(frames, dtype=np.float64)
        if frames.ndim != 2 or frames.shape[1] != self.n_columns:
            raise InputError(f"frames must be (k, {self.n_columns}), got shape {frames.shape}")
        if len(frames) == 0:
            return np.empty((0, self.n_columns))
        self._last = frames[-1]
        if self.radius == 0:
            return frames.copy()
        if self._history is None:
            self._history = np.repeat(frames[:1], self.radius, axis=0)
        buffer = np.vstack([self._history, frames])
        n_out = len(buffer) - 2 * self.radius
        if n_out <= 0:
            self._history = buffer
            return np.empty((0, frames.shape[1]))
        windows = np.lib.stride_tricks.sliding_window_view(buffer, len(self.kernel), axis=0)
        out = windows[:n_out] @ self.kernel
        self._history = buffer[n_out:]
        return out

    def flush(self) -> np.ndarray:
        if self._history is None or self.radius == 0:
            return np.empty((0, self.n_columns))
        tail = np.repeat(self._last[None], self.radius, axis=0)
        buffer = np.vstack([self._history, tail])
        n_out = len(buffer) - 2 * self.radius
        windows = np.lib.stride_tricks.sliding_window_view(buffer, len(self.kernel), axis=0)
        self._history = None
        return windows[:n_out] @ self.kernel
