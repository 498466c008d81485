"""The HMM's audio front-end: running normalisation, temporal context and a projection fitted in training.

The paper feeds the HMM one frame of raw cepstra.  Two things the lips depend on are missing from that:
the speaker's and channel's level (raw log-energy and cepstra differ more between microphones than
between phonemes), and context (a lip shape is made over ~100-200 ms, and the lips move *before* the
sound they make).  The front-end adds both, causally, so that offline synthesis, training and a live
stream compute the same numbers::

    x_t  raw features (FeatureConfig: log-energy + cepstra, per 10 ms frame)
    z_t  = (x_t - m_t) / sqrt(max(v_t, floor))      running mean / variance, warm-started from training
    s_t  = [z_{t+o} for o in offsets]               context window; frames before 0 repeat frame 0,
                                                    frames past the end repeat the last one
    y_t  = (s_t - center) @ projection              a few dimensions, fitted in training

The running statistics are exponentially weighted with a count-based step over the frames that update them
(louder than ``GATE_SIGMAS`` below the running mean energy, so that pauses leave them alone):
``w_t = min(prior_frames + n_t + 1, memory_frames)``, ``m_t = m_{t-1} + (x_t - m_{t-1}) / w_t`` and
``v_t = v_{t-1} + ((x_t - m_{t-1}) (x_t - m_t) - v_{t-1}) / w_t``, starting from the training mean and
variance (``m_{-1}, v_{-1}``) as if ``prior_frames`` frames of them had been seen.  A new voice takes
over within about ``memory_frames`` frames; the first frames are normalised by the training statistics.

The front-end's latency is ``max(offsets)`` feature frames (:attr:`FrontEnd.lookahead_frames`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numba import njit

from ..errors import InputError, ModelError

__all__ = ["FrontEnd", "StreamingFrontEnd", "context_index", "context_offsets", "fit_frontend", "normalise_rows",
           "ridge_coefficients", "running_normalise", "stack_context"]

VARIANCE_FLOOR = 0.25
"""Floor on the running variances, relative to the training variance.  Silence is nearly constant: without
a floor a long pause (digital zeros, or a codec's faint noise) shrinks the variance until that noise is
normalised to speech-sized swings and the mouth chatters in silence.  A quarter of the training variance
(half its standard deviation) keeps silence still and never binds on speech."""

GATE_SIGMAS = 1.0
"""Statistics are updated only by frames whose first feature (log-energy) is above the running mean minus
this many running standard deviations: pauses do not drag the normalisation towards silence (which would
make a long pause look like average speech and move the mouth in it)."""

Z_LIMIT = 6.0
"""Normalised values are clipped to +-this: input far outside anything seen in training stays bounded."""


@njit(cache=True)
def normalise_rows(X, row_slot, mean, var, count, prior_frames, memory_frames, floor, gate, limit, Z):  # pragma: no cover
    """:func:`running_normalise` for rows of many streams at once: row ``i`` belongs to stream ``row_slot[i]``
    whose carried state is ``mean[s], var[s], count[s]`` (updated in place); rows of one stream are in order.
    The arithmetic of each row is exactly :func:`running_normalise`'s, so a batch equals its streams."""
    T, d = X.shape
    for k in range(T):
        s = row_slot[k]
        threshold = -gate * np.sqrt(max(var[s, 0], floor[0]))
        if X[k, 0] - mean[s, 0] > threshold:
            w = min(prior_frames + count[s] + 1.0, memory_frames)
            count[s] += 1
            for j in range(d):
                delta = X[k, j] - mean[s, j]
                mean[s, j] += delta / w
                var[s, j] += (delta * (X[k, j] - mean[s, j]) - var[s, j]) / w
        for j in range(d):
            z = (X[k, j] - mean[s, j]) / np.sqrt(max(var[s, j], floor[j]))
            Z[k, j] = min(max(z, -limit), limit)


def running_normalise(
    X: np.ndarray, mean: np.ndarray, var: np.ndarray, count: int, prior_frames: float, memory_frames: float,
    var_floor: np.ndarray | float = 1e-12,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Normalise frames ``X`` [shape=(T, d)] with running statistics carried in ``(mean, var)``.

    ``count`` frames have updated the statistics before ``X[0]`` in this stream (only frames louder than
    ``GATE_SIGMAS`` below the running mean do); ``var_floor`` is the (absolute) least variance a frame is
    divided by.  Returns ``(Z, mean, var, count)``: the normalised frames (clipped to +-``Z_LIMIT``) and the
    state after the last frame (to carry into the next call).  Chunking-invariant bit for bit: each
    frame's arithmetic depends only on the carried state and the frame (the one-stream case of
    :func:`normalise_rows`, which StreamBatch runs for all its streams).
    """
    X = np.ascontiguousarray(X, dtype=np.float64)
    means = np.array(mean, dtype=np.float64)[None]
    variances = np.array(var, dtype=np.float64)[None]
    counts = np.array([int(count)], dtype=np.int64)
    floor = np.broadcast_to(np.asarray(var_floor, dtype=np.float64), means.shape[1:]).copy()
    Z = np.empty_like(X)
    normalise_rows(X, np.zeros(len(X), dtype=np.int64), means, variances, counts, float(prior_frames),
                   float(memory_frames), floor, float(GATE_SIGMAS), float(Z_LIMIT), Z)
    return Z, means[0], variances[0], int(counts[0])


def context_index(t: np.ndarray, offsets, last: np.ndarray | int | None = None) -> np.ndarray:
    """Frame indices ``(len(t), len(offsets))`` of the context of frames ``t``: frames before 0 repeat frame 0
    and, when ``last`` (the stream's last frame) is given, frames past it repeat it.  The one rule for the
    offline transform, a stream and a batch of streams."""
    index = np.maximum(np.asarray(t)[:, None] + np.asarray(offsets)[None, :], 0)
    if last is not None:
        index = np.minimum(index, np.reshape(last, (-1, 1)))
    return index


def stack_context(Z: np.ndarray, offsets: tuple[int, ...]) -> np.ndarray:
    """Frames ``Z [shape=(T, d)]`` stacked over ``offsets`` -> ``(T, len(offsets) * d)``, edges repeated."""
    T = len(Z)
    return Z[context_index(np.arange(T), offsets, T - 1)].reshape(T, -1)


@dataclass(frozen=True)
class FrontEnd:
    """A fitted front-end (see the module docstring); immutable, shared by every stream of a model.

    Attributes
    ----------
    offsets : frame offsets of the context window, relative to the output frame (sorted, unique)
    prior_frames, memory_frames : weight of the warm start and memory of the running statistics, in frames
    init_mean, init_var : (d,) the training data's mean and variance of the raw features
    center : (len(offsets) * d,) mean of the stacked training frames
    projection : (len(offsets) * d, p) stacked frames -> HMM audio features
    """

    offsets: tuple[int, ...]
    prior_frames: float
    memory_frames: float
    init_mean: np.ndarray = field(repr=False)
    init_var: np.ndarray = field(repr=False)
    center: np.ndarray = field(repr=False)
    projection: np.ndarray = field(repr=False)

    def __post_init__(self) -> None:
        offsets = tuple(int(o) for o in self.offsets)
        if not offsets or list(offsets) != sorted(set(offsets)):
            raise ModelError(f"front-end offsets must be sorted and unique, got {self.offsets}")
        if not (np.isfinite(self.prior_frames) and self.prior_frames >= 0):
            raise ModelError(f"front-end prior_frames must be >= 0, got {self.prior_frames}")
        if not (np.isfinite(self.memory_frames) and self.memory_frames >= 1):
            raise ModelError(f"front-end memory_frames must be >= 1, got {self.memory_frames}")
        d = np.asarray(self.init_mean).shape
        if len(d) != 1 or np.asarray(self.init_var).shape != d:
            raise ModelError("front-end init_mean and init_var must be vectors of one length")
        stacked = len(offsets) * d[0]
        if np.asarray(self.center).shape != (stacked,) or np.asarray(self.projection).ndim != 2 \
                or np.asarray(self.projection).shape[0] != stacked:
            raise ModelError(f"front-end center/projection must have {stacked} rows "
                             f"({len(offsets)} offsets x {d[0]} features)")
        for name in ("init_mean", "init_var", "center", "projection"):
            if not np.all(np.isfinite(getattr(self, name))):
                raise ModelError(f"front-end {name} contains non-finite values")
        if np.any(np.asarray(self.init_var) <= 0):
            raise ModelError("front-end init_var must be positive")
        object.__setattr__(self, "offsets", offsets)

    # -- shape ---------------------------------------------------------------------------------------
    @property
    def n_inputs(self) -> int:
        return int(np.asarray(self.init_mean).shape[0])

    @property
    def n_outputs(self) -> int:
        return int(np.asarray(self.projection).shape[1])

    @property
    def lookahead_frames(self) -> int:
        """Frames after an output frame that must be known before it is final."""
        return max(0, self.offsets[-1])

    @property
    def history_frames(self) -> int:
        """Frames before an output frame that its context reaches back to."""
        return max(0, -self.offsets[0])

    # -- offline ---------------------------------------------------------------------------------------
    @property
    def var_floor(self) -> np.ndarray:
        return VARIANCE_FLOOR * np.asarray(self.init_var)

    def normalise(self, X: np.ndarray) -> np.ndarray:
        """Running normalisation of one utterance's raw frames from the warm start."""
        return running_normalise(X, self.init_mean, self.init_var, 0, self.prior_frames, self.memory_frames,
                                 self.var_floor)[0]

    def stacked(self, X: np.ndarray) -> np.ndarray:
        """Normalised, context-stacked frames of one utterance (before the projection)."""
        self._check(X)
        return stack_context(self.normalise(X), self.offsets)

    def transform(self, X: np.ndarray) -> np.ndarray:
        """HMM audio features ``(T, n_outputs)`` of one utterance's raw frames ``(T, n_inputs)``."""
        return (self.stacked(X) - self.center) @ self.projection

    def _check(self, X) -> None:
        X = np.asarray(X)
        if X.ndim != 2 or X.shape[1] != self.n_inputs or len(X) == 0:
            raise InputError(f"front-end input must be (T >= 1, {self.n_inputs}) frames, got shape {X.shape}")

    # -- persistence -----------------------------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        return {
            "offsets": np.asarray(self.offsets, dtype=np.int64),
            "prior_frames": np.array(float(self.prior_frames)),
            "memory_frames": np.array(float(self.memory_frames)),
            "init_mean": np.asarray(self.init_mean, dtype=np.float64),
            "init_var": np.asarray(self.init_var, dtype=np.float64),
            "center": np.asarray(self.center, dtype=np.float64),
            "projection": np.asarray(self.projection, dtype=np.float64),
        }

    @classmethod
    def from_arrays(cls, d) -> FrontEnd:
        missing = [k for k in ("offsets", "prior_frames", "memory_frames", "init_mean", "init_var", "center",
                               "projection") if k not in d]
        if missing:
            raise ModelError(f"front-end arrays are missing {missing}")
        return cls(
            offsets=tuple(int(o) for o in np.asarray(d["offsets"]).ravel()),
            prior_frames=float(d["prior_frames"]),
            memory_frames=float(d["memory_frames"]),
            init_mean=np.array(d["init_mean"], dtype=np.float64),
            init_var=np.array(d["init_var"], dtype=np.float64),
            center=np.array(d["center"], dtype=np.float64),
            projection=np.array(d["projection"], dtype=np.float64),
        )

    def describe(self) -> dict:
        """What the manifest records about the front-end (the arrays live in the bundle's npz)."""
        return {
            "kind": "running-norm+context+projection",
            "offsets": list(self.offsets),
            "prior_frames": float(self.prior_frames),
            "memory_frames": float(self.memory_frames),
            "n_inputs": self.n_inputs,
            "n_outputs": self.n_outputs,
            "lookahead_frames": self.lookahead_frames,
        }


class StreamingFrontEnd:
    """The same front-end on a live stream: one per stream, no I/O.

    ``push(frames)`` takes raw feature frames in order and returns the HMM features of the frames that
    are final (``lookahead_frames`` behind the newest); ``flush()`` ends the stream with the last frame
    repeated, exactly as :meth:`FrontEnd.transform` pads the end.  The concatenated output equals
    ``transform`` on the whole stream for any chunking.
    """

    def __init__(self, frontend: FrontEnd):
        self.frontend = frontend
        self.reset()

    def reset(self) -> None:
        fe = self.frontend
        self._mean = np.asarray(fe.init_mean, dtype=np.float64)
        self._var = np.asarray(fe.init_var, dtype=np.float64)
        self._count = 0  # raw frames normalised so far
        self._updates = 0  # frames that updated the running statistics
        self._z = np.empty((0, fe.n_inputs))  # normalised frames kept for context
        self._z_start = 0  # stream index of _z[0]
        self._emitted = 0  # output frames so far
        self._empty = np.empty((0, fe.n_outputs))

    @property
    def frames_emitted(self) -> int:
        return self._emitted

    def push(self, frames: np.ndarray) -> np.ndarray:
        frames = np.asarray(frames, dtype=np.float64)
        if len(frames) == 0:
            return self._empty
        fe = self.frontend
        Z, self._mean, self._var, self._updates = running_normalise(
            frames, self._mean, self._var, self._updates, fe.prior_frames, fe.memory_frames, fe.var_floor)
        self._count += len(frames)
        self._z = np.vstack([self._z, Z])
        return self._emit(self._count - fe.lookahead_frames, final=False)

    def flush(self) -> np.ndarray:
        out = self._emit(self._count, final=True) if self._count else self._empty
        self.reset()
        return out

    def _emit(self, upto: int, final: bool) -> np.ndarray:
        first = self._emitted
        if upto <= first:
            return self._empty
        fe = self.frontend
        index = context_index(np.arange(first, upto), fe.offsets, self._count - 1 if final else None)
        out = (self._z[index - self._z_start].reshape(upto - first, -1) - fe.center) @ fe.projection
        self._emitted = upto
        keep_from = max(0, upto - fe.history_frames) - self._z_start
        if keep_from > 0:
            self._z = self._z[keep_from:]
            self._z_start += keep_from
        return out


# -- fitting (training) -------------------------------------------------------------------------------

PROJECTIONS = ("pca", "ridge+pca")


def context_offsets(past: int, future: int, stride: int, lead: int = 0) -> tuple[int, ...]:
    """Offsets ``lead - past .. lead + future`` every ``stride`` frames (both ends included)."""
    if past < 0 or future < 0 or stride < 1:
        raise InputError(f"context needs past >= 0, future >= 0, stride >= 1; got {past}, {future}, {stride}")
    lo, hi = lead - past, lead + future
    offsets = list(range(hi, lo - 1, -stride))[::-1]  # anchored at the newest frame
    return tuple(offsets)


def ridge_coefficients(S: np.ndarray, V: np.ndarray, alphas=(1e-1, 1.0, 10.0, 100.0, 1e3, 1e4)) -> np.ndarray:
    """Ridge coefficients ``(D, n_visual)`` from centred stacked frames to centred visual frames, the
    penalty chosen by generalised cross-validation on the training frames (one SVD)."""
    U, sv, Vt = np.linalg.svd(S, full_matrices=False)
    UtV = U.T @ V
    best = None
    n = len(S)
    for alpha in alphas:
        f = sv**2 / (sv**2 + alpha)
        resid = V - U @ (f[:, None] * UtV)
        gcv = (resid**2).sum() / (n * (1.0 - f.sum() / n) ** 2)
        if best is None or gcv < best[0]:
            best = (gcv, alpha)
    alpha = best[1]
    return Vt.T @ ((sv / (sv**2 + alpha))[:, None] * UtV)


def fit_frontend(
    raw: list[np.ndarray],
    visual: list[np.ndarray],
    offsets: tuple[int, ...],
    n_outputs: int,
    projection: str = "ridge+pca",
    prior_frames: float = 100.0,
    memory_frames: float = 300.0,
) -> FrontEnd:
    """Fit a front-end on training utterances (raw feature frames and the aligned visual frames).

    ``projection``: ``"pca"`` keeps the ``n_outputs`` leading principal components of the stacked frames
    (whitened); ``"ridge+pca"`` makes the first ``n_visual`` outputs the ridge regression of the visual
    frames on the stacked frames (penalty by GCV) and fills the rest with whitened principal components:
    the HMM then starts from what a linear map of the context can say about the lips, and its states
    model where that map is wrong.
    """
    if projection not in PROJECTIONS:
        raise InputError(f"projection must be one of {PROJECTIONS}, got {projection!r}")
    if not raw or len(raw) != len(visual):
        raise InputError("fit_frontend needs one visual track per raw feature track")
    X = np.vstack(raw).astype(np.float64)
    init_mean, init_var = X.mean(axis=0), np.maximum(X.var(axis=0), 1e-9)
    floor = VARIANCE_FLOOR * init_var
    S = np.vstack([stack_context(running_normalise(x, init_mean, init_var, 0, prior_frames, memory_frames, floor)[0],
                                 offsets) for x in raw])
    center = S.mean(axis=0)
    S -= center
    V = np.vstack(visual).astype(np.float64)
    n_visual = V.shape[1]
    parts = []
    n_pca = n_outputs
    if projection == "ridge+pca":
        if n_outputs < n_visual:
            raise InputError(f"ridge+pca needs n_outputs >= {n_visual} (the visual dimensions), got {n_outputs}")
        B = ridge_coefficients(S, V - V.mean(axis=0))
        pred = S @ B
        parts.append(B / np.maximum(pred.std(axis=0), 1e-12))
        n_pca = n_outputs - n_visual
    if n_pca > 0:
        lam, vec = np.linalg.eigh(S.T @ S / len(S))
        order = np.argsort(lam)[::-1][:n_pca]
        parts.append(vec[:, order] / np.sqrt(np.maximum(lam[order], 1e-12)))
    return FrontEnd(offsets, prior_frames, memory_frames, init_mean, init_var, center, np.hstack(parts))
