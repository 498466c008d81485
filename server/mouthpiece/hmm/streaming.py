"""Fixed-lag decoders for live streams: one small stateful object per stream, no I/O.

Both objects consume emission log-likelihoods ``log_b`` [shape=(n, N)] (e.g.
``AudioVisualMap.audio_log_frame_prob(A)[0]``) in chunks of any size and emit results for frame
``t - lag`` once frame ``t`` has arrived.  Memory is bounded by ``lag``.  ``flush()`` ends the
utterance: it emits the remaining frames and resets the object (frame numbering restarts at 0
and the next frame uses the start probabilities again).

Guarantees (tested): the output does not depend on how the frames are chunked (bit-identical),
and with ``lag >= T`` the output equals the offline result (Viterbi: identical states, since
both share the per-frame kernel; smoother: offline posteriors to ~1e-12).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ..errors import InputError
from . import kernels

__all__ = ["FixedLagViterbi", "FixedLagSmoother"]


def _check_lag(lag) -> int:
    if isinstance(lag, bool) or not isinstance(lag, (int, np.integer)) or lag < 0:
        raise InputError(f"lag must be an integer >= 0 (frames), got {lag!r}")
    return int(lag)


def _check_model(log_startprob, log_transmat) -> tuple[np.ndarray, np.ndarray]:
    log_startprob = np.ascontiguousarray(log_startprob, dtype=np.float64)
    log_transmat = np.ascontiguousarray(log_transmat, dtype=np.float64)
    n = log_startprob.shape[0] if log_startprob.ndim == 1 else -1
    if n < 1 or log_transmat.shape != (n, n):
        raise InputError(
            f"need log_startprob (N,) and log_transmat (N, N), got {log_startprob.shape} "
            f"and {log_transmat.shape}"
        )
    return log_startprob, log_transmat


def _check_frames(log_b, n_states: int) -> np.ndarray:
    log_b = np.asarray(log_b, dtype=np.float64)
    if log_b.ndim == 1:
        log_b = log_b[None, :]
    if log_b.ndim != 2 or log_b.shape[1] != n_states:
        raise InputError(f"log_b must have shape (n_frames, {n_states}), got {log_b.shape}")
    if np.isnan(log_b).any() or np.isposinf(log_b).any():
        raise InputError("log_b contains NaN or +inf")
    return np.ascontiguousarray(log_b)


class FixedLagViterbi:
    """Online Viterbi that commits the state of frame ``t - lag`` when frame ``t`` arrives.

    The committed state is the one on the best partial path ending at ``t`` (standard fixed-lag
    decision); later evidence may make an already committed state suboptimal, which is the price
    of bounded latency (``lag`` frames).

    Parameters
    ----------
    log_startprob : np.ndarray [shape=(N,)]
    log_transmat : np.ndarray [shape=(N, N)]
    lag : int
        Frames of look-ahead (latency), ``>= 0``.
    """

    def __init__(self, log_startprob, log_transmat, lag: int):
        self.log_startprob, self.log_transmat = _check_model(log_startprob, log_transmat)
        self.lag = _check_lag(lag)
        self.reset()

    @property
    def n_states(self) -> int:
        return self.log_startprob.shape[0]

    def reset(self) -> None:
        """Forget the current utterance."""
        self._delta: np.ndarray | None = None
        self._psi: deque[np.ndarray] = deque(maxlen=self.lag + 1)  # backpointers of pending frames
        self._t = 0  # index of the next frame
        self._t_first = 0  # first frame not yet committed

    def _commit_first(self) -> tuple[int, int]:
        s = int(kernels._argmax_first(self._delta))
        # psi[k] points frame (t_first + k) -> (t_first + k - 1); walk back to t_first
        for k in range(len(self._psi) - 1, 0, -1):
            s = int(self._psi[k][s])
        out = (self._t_first, s)
        self._psi.popleft()
        self._t_first += 1
        return out

    def push(self, log_b) -> list[tuple[int, int]]:
        """Feed frames ``log_b`` [shape=(n, N) or (N,)]; returns newly committed ``(t, state)``."""
        log_b = _check_frames(log_b, self.n_states)
        out: list[tuple[int, int]] = []
        n = self.n_states
        for row in log_b:
            psi = np.zeros((1, n), dtype=np.int64)
            if self._delta is None:
                self._delta = np.empty(n)
                kernels._viterbi_init(self.log_startprob, row, self._delta)
            else:
                kernels._viterbi_steps(self._delta, self.log_transmat, row[None, :], psi)
            self._psi.append(psi[0])
            self._t += 1
            if self._t - 1 - self.lag >= self._t_first:
                out.append(self._commit_first())
        return out

    def flush(self) -> list[tuple[int, int]]:
        """End the utterance: commit all pending frames by full backtracking, then reset."""
        out: list[tuple[int, int]] = []
        if self._delta is not None and self._psi:
            L = len(self._psi)
            psi = np.stack(list(self._psi))
            states = np.empty(L, dtype=np.int64)
            kernels._backtrack(psi, kernels._argmax_first(self._delta), states)
            out = [(self._t_first + k, int(s)) for k, s in enumerate(states)]
        self.reset()
        return out


class FixedLagSmoother:
    """Online forward filter + backward pass over the last ``lag`` frames.

    Emits ``gamma_{t-lag}(i) = P(s_{t-lag} = i | o_0 .. o_t)`` when frame ``t`` arrives.

    Parameters
    ----------
    log_startprob : np.ndarray [shape=(N,)]
    log_transmat : np.ndarray [shape=(N, N)]
    lag : int
        ``>= 0``; 0 gives the filtered posteriors.
    """

    def __init__(self, log_startprob, log_transmat, lag: int):
        self.log_startprob, self.log_transmat = _check_model(log_startprob, log_transmat)
        self.lag = _check_lag(lag)
        self.reset()

    @property
    def n_states(self) -> int:
        return self.log_startprob.shape[0]

    def reset(self) -> None:
        """Forget the current utterance."""
        self._log_alpha: deque[np.ndarray] = deque(maxlen=self.lag + 1)
        self._log_b: deque[np.ndarray] = deque(maxlen=self.lag + 1)
        self._last: np.ndarray | None = None  # filter of the newest frame
        self.n_emitted = 0  # frames emitted so far in this utterance
        self.log_likelihood = 0.0  # log P(o_0 .. o_t) so far

    def _gamma(self, log_alpha: np.ndarray, log_beta: np.ndarray) -> np.ndarray:
        g = log_alpha + log_beta
        g = np.exp(g - g.max())
        return g / g.sum()

    def push(self, log_b) -> np.ndarray:
        """Feed frames [shape=(n, N) or (N,)]; returns posteriors [shape=(n_out, N)] of frames
        ``n_emitted, n_emitted + 1, ...`` (``n_emitted`` read before the call)."""
        log_b = _check_frames(log_b, self.n_states)
        out = []
        for row in log_b:
            log_alpha, log_c = kernels.forward_step(
                self._last, self.log_transmat, row, self.log_startprob
            )
            self._last = log_alpha
            self.log_likelihood += float(log_c)
            self._log_alpha.append(log_alpha)
            self._log_b.append(row.copy())
            if len(self._log_alpha) == self.lag + 1:
                window = np.array(list(self._log_b)[1:]).reshape(self.lag, self.n_states)
                log_beta = kernels.backward_window(self.log_transmat, window)
                out.append(self._gamma(self._log_alpha[0], log_beta))
                self._log_alpha.popleft()
                self._log_b.popleft()
                self.n_emitted += 1
        return np.array(out).reshape(len(out), self.n_states)

    def flush(self) -> np.ndarray:
        """End the utterance: posteriors of all pending frames [shape=(n_pending, N)], then reset."""
        alphas = list(self._log_alpha)
        bs = list(self._log_b)
        L = len(alphas)
        out = np.empty((L, self.n_states))
        log_beta = np.zeros(self.n_states)
        for k in range(L - 1, -1, -1):
            out[k] = self._gamma(alphas[k], log_beta)
            if k:
                v = self.log_transmat + (bs[k] + log_beta)[None, :]
                log_beta = kernels.log_normalize(v, axis=1)[1]
                log_beta -= log_beta.max()
        self.reset()
        return out
