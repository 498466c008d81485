"""Streaming audio features: one small stateful object per stream, no I/O.

``StreamingFeatures.push(samples)`` returns the feature frames that are final — frame ``t`` (centred
on sample ``t * hop_length``) is final once every sample its window covers and, with deltas, the
``delta_width // 2`` following frames are known; ``flush()`` ends the stream with the same zero
padding as ``center=True`` and the same edge-replicated deltas as the offline computation.  The
concatenated output for any chunking is identical (bit for bit) to pushing the whole signal at once,
and equals :func:`mouthpiece.features.mfcc` (librosa) within 1e-3 (in practice ~1e-5: float64 inside).

Per-frame work is done by a *static backend* — a callable ``frames (k, n_fft) float32 -> static
(k, n_static) float64``:

* :class:`NumpyStatic` — ``rfft`` plus ``einsum`` (row-independent arithmetic, no BLAS);
* :class:`OnnxStatic` — onnxruntime running :func:`~mouthpiece.features.onnx_graph.build_frames_graph`,
  one frame per run.  (BLAS and onnxruntime's GEMM round differently for different batch sizes, so a
  frame's bits would otherwise depend on how many frames share its chunk; one fixed shape per frame
  makes every chunking produce the same bits.)

A backend is immutable and can be shared by many streams (build it once per model); deltas are added
in numpy over a carried window of ``delta_width // 2`` static frames on each side, in the same order
of operations as the offline graph.

Latency: :attr:`StreamingFeatures.lookahead_samples` = ``n_fft // 2 + deltas * (delta_width // 2) * hop``
samples after a frame's centre (``FeatureConfig.lookahead_samples``).
"""

from __future__ import annotations

from typing import Literal, Protocol

import numpy as np

from ..errors import AudioError, InputError
from .config import FeatureConfig
from .onnx_graph import (
    FRAMES_INPUT,
    STATIC_OUTPUT,
    band_kernel,
    build_frames_graph,
    cepstral_kernel,
    delta_kernels,
    make_session,
    padded_window,
)


class StaticBackend(Protocol):
    config: FeatureConfig

    def __call__(self, frames: np.ndarray) -> np.ndarray: ...


def static_from_frames(frames: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Static features of centred frames ``(k, n_fft)`` -> ``(k, n_static)`` float64 (pure numpy).

    Each row's arithmetic is independent of the other rows (``einsum`` without BLAS), so the result
    of a frame does not depend on how frames are batched.
    """
    spectrum = np.fft.rfft(frames.astype(np.float64) * padded_window(config), axis=1)
    power = spectrum.real**2 + spectrum.imag**2
    bands = np.einsum("tk,kb->tb", power, band_kernel(config), optimize=False)
    log_bands = 10.0 * np.log10(np.maximum(bands, 10.0 ** (config.db_floor / 10.0)))
    return np.einsum("tb,bs->ts", log_bands, cepstral_kernel(config), optimize=False)


class NumpyStatic:
    """Static features in numpy (float64)."""

    def __init__(self, config: FeatureConfig):
        self.config = config

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        return static_from_frames(frames, self.config)


class OnnxStatic:
    """Static features with onnxruntime (the frames graph, one run per push; float64 inside).

    All frames that became ready in one push go through one run: a run costs ~50 us of fixed
    overhead, so per-frame runs would dominate a live stream's cost.  The price is that a frame
    may round differently in its last float32 bit depending on how many frames shared its run
    (GEMM blocking), so ONNX streaming is chunking-invariant to round-off, not to the bit; the
    numpy backend is bit-exact.

    Parameters
    ----------
    config : FeatureConfig
    model : bytes, optional
        A serialised frames graph; built from ``config`` when absent.
    intra_op_threads, session_options
        As :func:`mouthpiece.features.onnx_graph.make_session` (default: one thread).
    """

    def __init__(self, config: FeatureConfig, model: bytes | None = None, *, intra_op_threads: int = 1, session_options=None):
        self.config = config
        if model is None:
            model = build_frames_graph(config).SerializeToString()
        self.session = make_session(model, intra_op_threads=intra_op_threads, session_options=session_options)

    def __call__(self, frames: np.ndarray) -> np.ndarray:
        frames = np.ascontiguousarray(frames, dtype=np.float32)
        if frames.shape[0] == 0:
            return np.empty((0, self.config.n_static), dtype=np.float64)
        return np.asarray(self.session.run([STATIC_OUTPUT], {FRAMES_INPUT: frames})[0], dtype=np.float64)


def add_deltas_window(static: np.ndarray, config: FeatureConfig, n_out: int) -> np.ndarray:
    """Deltas of the ``n_out`` central frames of ``static`` (``n_out + 2 h`` rows, edges already
    replicated; ``h = delta_width // 2``, or 0 without deltas) -> ``(n_out, n_static * (1 + deltas))``
    float64.  Same operation order as the graph."""
    h = config.delta_width // 2 if config.deltas else 0
    centre = static[h : h + n_out]
    if config.deltas == 0:
        return centre
    parts = [centre]
    for taps in delta_kernels(config):
        acc = None
        for k, tap in enumerate(taps):
            term = static[k : k + n_out] * tap
            acc = term if acc is None else acc + term
        parts.append(acc)
    return np.concatenate(parts, axis=1)


class StreamingFeatures:
    """Incremental features of one audio stream.

    Parameters
    ----------
    config : FeatureConfig
    backend : "onnx", "numpy", or a static backend object (e.g. one :class:`OnnxStatic` shared by
        every stream of a model).

    Attributes
    ----------
    frames_emitted : int
        Frames returned so far; the next frame returned has index ``frames_emitted`` and is centred on
        sample ``frames_emitted * hop_length``.
    samples_received : int
    """

    def __init__(self, config: FeatureConfig, backend: Literal["onnx", "numpy"] | StaticBackend = "onnx"):
        if backend == "onnx":
            backend = OnnxStatic(config)
        elif backend == "numpy":
            backend = NumpyStatic(config)
        elif isinstance(backend, str) or not callable(backend):
            raise InputError(f"backend must be 'onnx', 'numpy' or a static backend object, got {backend!r}")
        if getattr(backend, "config", config) != config:
            raise InputError("the static backend was built for a different FeatureConfig")
        self.config = config
        self.backend = backend
        self._pad = config.n_fft // 2
        self._h = config.delta_width // 2 if config.deltas else 0
        self.reset()

    def reset(self) -> None:
        """Start a new stream."""
        # Samples in padded coordinates: padded index = sample index + n_fft // 2.
        self._buf = np.zeros(self._pad, dtype=np.float32)
        self._buf_start = 0  # padded index of _buf[0]
        self._static = np.empty((0, self.config.n_static), dtype=np.float64)
        self._static_start = 0  # frame index of _static[0]
        self._n_static = 0  # static frames computed
        self.frames_emitted = 0
        self.samples_received = 0
        self._finished = False

    # -- properties ------------------------------------------------------------------------------
    @property
    def lookahead_samples(self) -> int:
        """Samples after a frame's centre that must arrive before the frame is final."""
        return self.config.lookahead_samples

    @property
    def lookahead_seconds(self) -> float:
        return self.lookahead_samples / self.config.sr

    @property
    def n_features(self) -> int:
        return self.config.n_features

    def centre_samples(self, first: int, count: int) -> np.ndarray:
        """Sample index of the centre of frames ``first .. first + count - 1`` (``t * hop_length``)."""
        return (np.arange(first, first + count, dtype=np.int64)) * self.config.hop_length

    # -- streaming -------------------------------------------------------------------------------
    def push(self, samples: np.ndarray) -> np.ndarray:
        """Add samples (float32 or int16, 1-D, at ``config.sr``); return the frames now final,
        ``(k, n_features)`` float32 (k may be 0)."""
        if self._finished:
            raise InputError("this stream has been flushed; call reset() to start a new one")
        samples = np.asarray(samples)
        if samples.ndim != 1:
            raise AudioError(f"push expects 1-D samples at {self.config.sr} Hz, got shape {samples.shape}")
        if samples.size == 0:
            return np.empty((0, self.n_features), dtype=np.float32)
        from .reference import as_mono_float

        samples = as_mono_float(samples)
        self._buf = np.concatenate([self._buf, samples])
        self.samples_received += samples.size
        # Frame t spans padded samples [t*hop, t*hop + n_fft).
        available = self._buf_start + self._buf.size
        n_ready = 0 if available < self.config.n_fft else 1 + (available - self.config.n_fft) // self.config.hop_length
        self._compute_static(n_ready)
        return self._emit(self._n_static - self._h, final=False)

    def flush(self) -> np.ndarray:
        """End the stream: zero padding like ``center=True``; return the remaining frames."""
        if self._finished:
            return np.empty((0, self.n_features), dtype=np.float32)
        self._finished = True
        if self.samples_received == 0:
            return np.empty((0, self.n_features), dtype=np.float32)
        self._buf = np.concatenate([self._buf, np.zeros(self._pad, dtype=np.float32)])
        total = self.samples_received + 2 * self._pad
        n_total = 1 + (total - self.config.n_fft) // self.config.hop_length
        self._compute_static(n_total)
        return self._emit(n_total, final=True)

    def process(self, samples: np.ndarray) -> np.ndarray:
        """Features of a whole signal through the streaming path (push everything, then flush)."""
        self.reset()
        return np.concatenate([self.push(samples), self.flush()])

    # -- internals -------------------------------------------------------------------------------
    def _compute_static(self, n_ready: int) -> None:
        hop, n_fft = self.config.hop_length, self.config.n_fft
        if n_ready <= self._n_static:
            return
        t = np.arange(self._n_static, n_ready)
        index = (t * hop - self._buf_start)[:, None] + np.arange(n_fft)[None, :]
        new = self.backend(self._buf[index])
        self._static = np.concatenate([self._static, new])
        self._n_static = n_ready
        # Drop samples no future frame needs.
        drop = n_ready * hop - self._buf_start
        if drop > 0:
            self._buf = self._buf[drop:]
            self._buf_start += drop

    def _emit(self, upto: int, *, final: bool) -> np.ndarray:
        """Frames ``frames_emitted .. upto - 1`` with deltas; edges replicated at 0 and, if final, at the end."""
        first = self.frames_emitted
        if upto <= first:
            return np.empty((0, self.n_features), dtype=np.float32)
        h = self._h
        rows = np.arange(first - h, upto + h)
        rows = np.maximum(rows, 0)
        if final:
            rows = np.minimum(rows, self._n_static - 1)
        window = self._static[rows - self._static_start]
        out = add_deltas_window(window, self.config, upto - first).astype(np.float32)
        self.frames_emitted = upto
        # Keep the h frames before the next one to emit (left delta context).
        keep_from = max(0, upto - h) - self._static_start
        if keep_from > 0:
            self._static = self._static[keep_from:]
            self._static_start += keep_from
        return out
