"""Pure HMM kernels: Gaussian log-densities, forward/backward, posteriors, Viterbi, online steps.

Conventions
-----------
* Arrays are time-first: ``X`` is ``(n_frames, n_features)``, ``log_b`` (the per-frame emission
  log-likelihoods, "frame log-probabilities") is ``(n_frames, n_states)``.
* Several sequences are concatenated along time; ``lengths`` is an ``int64`` array of sequence
  lengths summing to ``n_frames``.
* ``log_`` prefixes log-domain arrays.  Probability-domain arrays (``startprob``, ``transmat``)
  have no prefix.  The two are never mixed in one argument.
* Kernels trust their inputs; validation happens in the estimator (``JointHMM``).

Numerics
--------
The numba loops for the Mahalanobis distances and the scaled forward-backward allow only the
``reassoc``/``contract`` fast-math flags (sums may be reordered / fused); never ``nnan``/``ninf``,
so infinities and NaN checks keep their meaning.  Viterbi uses no fast-math at all (its result
must be bit-identical between the offline and the streaming decoder).

Offline forward-backward runs in the *scaled* probability domain: each frame's emission
likelihoods are shifted by their maximum (``b_t = exp(log_b_t - max log_b_t)``, so the best state
has ``b = 1``) and the forward variable is renormalised every frame.  This is exact (the shifts are
added back to the log-likelihood) and never overflows; if a frame's predicted mass still underflows
to zero (possible only with near-zero transitions into the only plausible states) that sequence
is recomputed in the log domain.  Viterbi always runs in the log domain, renormalised per frame so
that long streams do not drift; the offline and streaming Viterbi share the same per-frame code,
hence give bit-identical results.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = [
    "LOG_2PI",
    "cholesky_precisions",
    "log_gaussian_full",
    "log_gaussian_diag",
    "log_mixture_frame_prob",
    "forward_backward",
    "forward_backward_log",
    "xi_sum",
    "viterbi",
    "forward_init",
    "forward_step",
    "backward_window",
    "log_normalize",
]

LOG_2PI = math.log(2.0 * math.pi)


# --------------------------------------------------------------------------------------------
# Gaussian log-densities
# --------------------------------------------------------------------------------------------


def cholesky_precisions(covars: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inverse Cholesky factors and log-determinants of a batch of covariances.

    Parameters
    ----------
    covars : np.ndarray [shape=(K, D, D)]
        Symmetric positive-definite matrices.

    Returns
    -------
    inv_chol : np.ndarray [shape=(K, D, D)]
        Lower-triangular ``L_k^{-1}`` with ``covars[k] = L_k L_k^T``; so that
        ``(x-mu)^T S^-1 (x-mu) = ||L^-1 (x-mu)||^2``.
    log_det : np.ndarray [shape=(K,)]
        ``log |covars[k]|``.

    Raises
    ------
    numpy.linalg.LinAlgError
        If a matrix is not positive-definite.
    """
    covars = np.asarray(covars, dtype=np.float64)
    chol = np.linalg.cholesky(covars)
    d = covars.shape[-1]
    eye = np.broadcast_to(np.eye(d), covars.shape)
    inv_chol = np.linalg.solve(chol, eye)
    inv_chol = np.tril(inv_chol)
    log_det = 2.0 * np.log(np.diagonal(chol, axis1=-2, axis2=-1)).sum(axis=-1)
    return inv_chol, log_det


def log_gaussian_full(
    X: np.ndarray,
    means: np.ndarray,
    covars: np.ndarray | None = None,
    *,
    inv_chol: np.ndarray | None = None,
    log_det: np.ndarray | None = None,
) -> np.ndarray:
    """Log-density of each frame under each full-covariance Gaussian.

    Parameters
    ----------
    X : np.ndarray [shape=(T, D)]
    means : np.ndarray [shape=(K, D)]
    covars : np.ndarray [shape=(K, D, D)], optional
        Needed unless ``inv_chol`` and ``log_det`` (from :func:`cholesky_precisions`) are given.

    Returns
    -------
    log_prob : np.ndarray [shape=(T, K)]
        ``log N(X[t]; means[k], covars[k])``.

    Notes
    -----
    The whitening ``L_k^-1 (x - mu_k)`` runs in a numba loop (measured 3-4x faster here than one
    batched BLAS product followed by numpy's small-axis reduction).
    """
    X = np.asarray(X, dtype=np.float64)
    means = np.asarray(means, dtype=np.float64)
    if inv_chol is None or log_det is None:
        inv_chol, log_det = cholesky_precisions(covars)
    n_comp, dim = means.shape
    const = -0.5 * (dim * LOG_2PI + log_det)
    out = np.empty((X.shape[0], n_comp))
    _sq_mahalanobis(np.ascontiguousarray(X), np.ascontiguousarray(means),
                    np.ascontiguousarray(inv_chol), out)
    out *= -0.5
    out += const
    return out


@njit(cache=True, fastmath={"reassoc", "contract"})
def _sq_mahalanobis(X, means, inv_chol, out):
    """out[t, k] = ||inv_chol[k] (X[t] - means[k])||^2 (lower-triangular inv_chol)."""
    T, D = X.shape
    K = means.shape[0]
    diff = np.empty(D)
    for t in range(T):
        for k in range(K):
            for d in range(D):
                diff[d] = X[t, d] - means[k, d]
            acc = 0.0
            for i in range(D):
                s = 0.0
                for j in range(i + 1):
                    s += inv_chol[k, i, j] * diff[j]
                acc += s * s
            out[t, k] = acc


def log_gaussian_diag(X: np.ndarray, means: np.ndarray, variances: np.ndarray) -> np.ndarray:
    """Log-density of each frame under each diagonal-covariance Gaussian.

    Parameters
    ----------
    X : np.ndarray [shape=(T, D)]
    means : np.ndarray [shape=(K, D)]
    variances : np.ndarray [shape=(K, D)]
        Positive diagonal of each covariance.

    Returns
    -------
    log_prob : np.ndarray [shape=(T, K)]
    """
    X = np.asarray(X, dtype=np.float64)
    means = np.asarray(means, dtype=np.float64)
    variances = np.asarray(variances, dtype=np.float64)
    prec = 1.0 / variances
    dim = means.shape[1]
    # sum_d (x-mu)^2/var = x^2 @ prec^T - 2 x @ (mu*prec)^T + sum mu^2 prec
    const = -0.5 * (dim * LOG_2PI + np.log(variances).sum(axis=1) + (means**2 * prec).sum(axis=1))
    out = (X**2) @ (-0.5 * prec).T
    out += X @ (means * prec).T
    out += const
    return out


def log_mixture_frame_prob(
    log_comp: np.ndarray, log_weights: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Combine component log-densities into state emission log-likelihoods.

    Parameters
    ----------
    log_comp : np.ndarray [shape=(T, N, M)]
        ``log N(x_t; mu_im, S_im)``.
    log_weights : np.ndarray [shape=(N, M)]
        Log mixture weights ``log c_im`` (``-inf`` allowed for pruned components).

    Returns
    -------
    log_b : np.ndarray [shape=(T, N)]
        ``log sum_m c_im N(x_t; mu_im, S_im)``.
    log_resp : np.ndarray [shape=(T, N, M)]
        Log component responsibilities given the state, ``log P(m | x_t, state=i)``.
    """
    joint = log_comp + log_weights[None]
    if joint.shape[2] == 1:
        return joint[:, :, 0].copy(), np.zeros_like(joint)
    m = joint.max(axis=2, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    log_b = np.log(np.exp(joint - m).sum(axis=2)) + m[:, :, 0]
    return log_b, joint - log_b[:, :, None]


def log_normalize(log_x: np.ndarray, axis: int = -1) -> tuple[np.ndarray, np.ndarray]:
    """Normalise log-weights along ``axis``; returns ``(log_x - lse, lse)``."""
    m = np.max(log_x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    lse = np.log(np.sum(np.exp(log_x - m), axis=axis, keepdims=True)) + m
    return log_x - lse, np.squeeze(lse, axis=axis)


# --------------------------------------------------------------------------------------------
# Forward-backward (offline)
# --------------------------------------------------------------------------------------------


@njit(cache=True, fastmath={"reassoc", "contract"})
def _fb_scaled(b, startprob, transmat, lengths, alpha, beta, scale):
    """Scaled forward-backward over concatenated sequences (in-place into alpha/beta/scale).

    Returns a boolean array ``ok`` per sequence; False means a frame's mass underflowed.
    """
    n_states = b.shape[1]
    n_seq = lengths.shape[0]
    ok = np.ones(n_seq, dtype=np.bool_)
    tmp = np.empty(n_states)
    pos = 0
    for s in range(n_seq):
        L = lengths[s]
        # forward
        c = 0.0
        for j in range(n_states):
            v = startprob[j] * b[pos, j]
            alpha[pos, j] = v
            c += v
        good = c > 0.0 and c < np.inf
        if good:
            scale[pos] = c
            inv = 1.0 / c
            for j in range(n_states):
                alpha[pos, j] *= inv
        for t in range(pos + 1, pos + L):
            if not good:
                break
            for j in range(n_states):
                tmp[j] = 0.0
            for i in range(n_states):
                a = alpha[t - 1, i]
                if a != 0.0:
                    for j in range(n_states):
                        tmp[j] += a * transmat[i, j]
            c = 0.0
            for j in range(n_states):
                v = tmp[j] * b[t, j]
                alpha[t, j] = v
                c += v
            if not (c > 0.0 and c < np.inf):
                good = False
                break
            scale[t] = c
            inv = 1.0 / c
            for j in range(n_states):
                alpha[t, j] *= inv
        if not good:
            ok[s] = False
            for t in range(pos, pos + L):
                scale[t] = 1.0
                for j in range(n_states):
                    alpha[t, j] = 0.0
                    beta[t, j] = 0.0
            pos += L
            continue
        # backward
        last = pos + L - 1
        for i in range(n_states):
            beta[last, i] = 1.0
        for t in range(last - 1, pos - 1, -1):
            inv = 1.0 / scale[t + 1]
            for j in range(n_states):
                tmp[j] = b[t + 1, j] * beta[t + 1, j] * inv
            for i in range(n_states):
                acc = 0.0
                for j in range(n_states):
                    acc += transmat[i, j] * tmp[j]
                beta[t, i] = acc
        pos += L
    return ok


@njit(cache=True)
def _logsumexp_vec(x):
    m = -np.inf
    for v in x:
        if v > m:
            m = v
    if m == -np.inf:
        return -np.inf
    acc = 0.0
    for v in x:
        acc += math.exp(v - m)
    return m + math.log(acc)


@njit(cache=True)
def _fb_log_one(log_b, log_startprob, log_transmat):
    """Log-domain forward-backward of ONE sequence: (logprob, gamma, xi_sum)."""
    T, n = log_b.shape
    la = np.empty((T, n))
    lb = np.empty((T, n))
    buf = np.empty(n)
    for j in range(n):
        la[0, j] = log_startprob[j] + log_b[0, j]
    for t in range(1, T):
        for j in range(n):
            for i in range(n):
                buf[i] = la[t - 1, i] + log_transmat[i, j]
            la[t, j] = _logsumexp_vec(buf) + log_b[t, j]
    for i in range(n):
        lb[T - 1, i] = 0.0
    for t in range(T - 2, -1, -1):
        for i in range(n):
            for j in range(n):
                buf[j] = log_transmat[i, j] + log_b[t + 1, j] + lb[t + 1, j]
            lb[t, i] = _logsumexp_vec(buf)
    logprob = _logsumexp_vec(la[T - 1])
    gamma = np.empty((T, n))
    for t in range(T):
        for i in range(n):
            gamma[t, i] = math.exp(la[t, i] + lb[t, i] - logprob)
    xi = np.zeros((n, n))
    for t in range(T - 1):
        for i in range(n):
            for j in range(n):
                xi[i, j] += math.exp(
                    la[t, i] + log_transmat[i, j] + log_b[t + 1, j] + lb[t + 1, j] - logprob
                )
    return logprob, gamma, xi


def _safe_log(x: np.ndarray) -> np.ndarray:
    with np.errstate(divide="ignore"):
        return np.log(x)


def forward_backward(
    log_b: np.ndarray,
    startprob: np.ndarray,
    transmat: np.ndarray,
    lengths: np.ndarray,
    *,
    want_xi: bool = True,
) -> tuple[float, np.ndarray, np.ndarray | None, np.ndarray]:
    """Posteriors and expected transition counts over concatenated sequences.

    Parameters
    ----------
    log_b : np.ndarray [shape=(T, N)]
        Emission log-likelihoods ``log b_i(o_t)``.
    startprob : np.ndarray [shape=(N,)]
    transmat : np.ndarray [shape=(N, N)]
        ``transmat[i, j] = P(s_t = j | s_{t-1} = i)``.
    lengths : np.ndarray [shape=(n_sequences,)], int
        Sum equals ``T``.
    want_xi : bool
        Also return the expected transition counts.

    Returns
    -------
    logprob : float
        ``sum_s log P(O_s | model)``.
    gamma : np.ndarray [shape=(T, N)]
        ``P(s_t = i | O)``.
    xi_sum : np.ndarray [shape=(N, N)] or None
        ``sum_t P(s_t = i, s_{t+1} = j | O)`` within sequences.
    start_counts : np.ndarray [shape=(N,)]
        ``sum_s gamma`` at each sequence's first frame.
    """
    log_b = np.asarray(log_b, dtype=np.float64)
    startprob = np.ascontiguousarray(startprob, dtype=np.float64)
    transmat = np.ascontiguousarray(transmat, dtype=np.float64)
    lengths = np.asarray(lengths, dtype=np.int64)
    T, n = log_b.shape
    shift = log_b.max(axis=1)
    shift = np.where(np.isfinite(shift), shift, 0.0)
    b = np.exp(log_b - shift[:, None])
    alpha = np.empty((T, n))
    beta = np.empty((T, n))
    scale = np.empty(T)
    ok = _fb_scaled(b, startprob, transmat, lengths, alpha, beta, scale)
    starts = np.concatenate(([0], np.cumsum(lengths)[:-1]))
    gamma = alpha * beta
    norm = gamma.sum(axis=1, keepdims=True)
    norm[norm == 0.0] = 1.0
    gamma /= norm
    logprob = float(np.log(scale).sum() + shift[np.repeat(ok, lengths)].sum())
    xi = None
    if want_xi:
        # xi_sum = A * sum_t alpha_t (b_{t+1} beta_{t+1} / c_{t+1})^T ; the pair (end of one
        # sequence, start of the next) is excluded by zeroing alpha at sequence ends.
        ends = starts + lengths - 1
        w = b[1:] * beta[1:] / scale[1:, None]
        a = alpha[:-1].copy()
        a[ends[ends < T - 1]] = 0.0
        xi = transmat * (a.T @ w)
    if not ok.all():
        log_start = _safe_log(startprob)
        log_trans = _safe_log(transmat)
        for s in np.flatnonzero(~ok):
            sl = slice(starts[s], starts[s] + lengths[s])
            lp, g, x = _fb_log_one(np.ascontiguousarray(log_b[sl]), log_start, log_trans)
            logprob += lp
            gamma[sl] = g
            if want_xi:
                xi += x
    start_counts = gamma[starts].sum(axis=0)
    return logprob, gamma, xi, start_counts


def forward_backward_log(
    log_b: np.ndarray, log_startprob: np.ndarray, log_transmat: np.ndarray, lengths: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """Reference log-domain forward-backward (slower; the tests check :func:`forward_backward` against it).

    Shapes as :func:`forward_backward`; returns ``(logprob, gamma (T, N), xi_sum (N, N))``.
    """
    log_b = np.asarray(log_b, dtype=np.float64)
    lengths = np.asarray(lengths, dtype=np.int64)
    n = log_b.shape[1]
    gamma = np.empty_like(log_b)
    xi = np.zeros((n, n))
    total = 0.0
    pos = 0
    ls = np.ascontiguousarray(log_startprob, dtype=np.float64)
    lt = np.ascontiguousarray(log_transmat, dtype=np.float64)
    for L in lengths:
        lp, g, x = _fb_log_one(np.ascontiguousarray(log_b[pos : pos + L]), ls, lt)
        total += lp
        gamma[pos : pos + L] = g
        xi += x
        pos += L
    return total, gamma, xi


def xi_sum(
    log_b: np.ndarray, startprob: np.ndarray, transmat: np.ndarray, lengths: np.ndarray
) -> np.ndarray:
    """Expected transition counts ``sum_t xi_t(i, j)`` [shape=(N, N)]; see :func:`forward_backward`."""
    return forward_backward(log_b, startprob, transmat, lengths)[2]


# --------------------------------------------------------------------------------------------
# Viterbi (log domain, renormalised per frame; shared by offline and streaming decoders)
# --------------------------------------------------------------------------------------------


@njit(cache=True)
def _viterbi_init(log_startprob, log_b0, delta):
    """delta = log_pi + log_b0, normalised to max 0; returns the removed offset."""
    n = delta.shape[0]
    m = -np.inf
    for j in range(n):
        v = log_startprob[j] + log_b0[j]
        delta[j] = v
        if v > m:
            m = v
    for j in range(n):
        delta[j] -= m
    return m


@njit(cache=True)
def _viterbi_steps(delta, log_transmat, log_b, psi):
    """Advance ``delta`` (N,) over frames ``log_b`` (L, N) in place, writing backpointers
    ``psi`` (L, N); returns the sum of per-frame offsets removed by renormalisation.

    The max over predecessors runs with the predecessor loop outside and the target loop
    inside (contiguous rows of ``log_transmat``, vectorisable); strict ``>`` in ascending
    predecessor order keeps the first maximiser, as ``argmax`` does.
    """
    n = delta.shape[0]
    best = np.empty(n)
    arg = np.empty(n, dtype=np.int64)
    total = 0.0
    for t in range(log_b.shape[0]):
        d0 = delta[0]
        for j in range(n):
            best[j] = d0 + log_transmat[0, j]
            arg[j] = 0
        for i in range(1, n):
            di = delta[i]
            for j in range(n):
                v = di + log_transmat[i, j]
                if v > best[j]:
                    best[j] = v
                    arg[j] = i
        m_all = -np.inf
        for j in range(n):
            psi[t, j] = arg[j]
            v = best[j] + log_b[t, j]
            best[j] = v
            if v > m_all:
                m_all = v
        for j in range(n):
            delta[j] = best[j] - m_all
        total += m_all
    return total


@njit(cache=True)
def _argmax_first(x):
    best = -np.inf
    arg = 0
    for i in range(x.shape[0]):
        if x[i] > best:
            best = x[i]
            arg = i
    return arg


@njit(cache=True)
def _backtrack(psi, last_state, out):
    """Fill ``out`` (L,) from ``last_state`` using ``psi`` (L, N) (``psi[t]`` points t -> t-1)."""
    L = out.shape[0]
    s = last_state
    out[L - 1] = s
    for t in range(L - 1, 0, -1):
        s = psi[t, s]
        out[t - 1] = s


@njit(cache=True)
def _viterbi_all(log_b, log_startprob, log_transmat, lengths):
    T, n = log_b.shape
    states = np.empty(T, dtype=np.int64)
    psi = np.zeros((T, n), dtype=np.int64)
    delta = np.empty(n)
    total = 0.0
    pos = 0
    for s in range(lengths.shape[0]):
        L = lengths[s]
        total += _viterbi_init(log_startprob, log_b[pos], delta)
        total += _viterbi_steps(delta, log_transmat, log_b[pos + 1 : pos + L], psi[pos + 1 : pos + L])
        last = _argmax_first(delta)
        total += delta[last]
        _backtrack(psi[pos : pos + L], last, states[pos : pos + L])
        pos += L
    return total, states


def viterbi(
    log_b: np.ndarray, log_startprob: np.ndarray, log_transmat: np.ndarray, lengths: np.ndarray
) -> tuple[float, np.ndarray]:
    """Most likely state path of each sequence.

    Parameters
    ----------
    log_b : np.ndarray [shape=(T, N)]
    log_startprob : np.ndarray [shape=(N,)]
    log_transmat : np.ndarray [shape=(N, N)]
    lengths : np.ndarray [shape=(n_sequences,)]

    Returns
    -------
    logprob : float
        Sum over sequences of the best path's joint log-probability.
    states : np.ndarray [shape=(T,)], int64
    """
    return _viterbi_all(
        np.ascontiguousarray(log_b, dtype=np.float64),
        np.ascontiguousarray(log_startprob, dtype=np.float64),
        np.ascontiguousarray(log_transmat, dtype=np.float64),
        np.asarray(lengths, dtype=np.int64),
    )


# --------------------------------------------------------------------------------------------
# Online (streaming) steps: caller carries the state explicitly
# --------------------------------------------------------------------------------------------


def forward_init(log_startprob: np.ndarray, log_b_t: np.ndarray) -> tuple[np.ndarray, float]:
    """First filtering step: ``log P(s_0 = i | o_0)`` [shape=(N,)] and ``log P(o_0)``."""
    return log_normalize(np.asarray(log_startprob) + np.asarray(log_b_t))


def forward_step(
    log_alpha_prev: np.ndarray | None,
    log_transmat: np.ndarray,
    log_b_t: np.ndarray,
    log_startprob: np.ndarray | None = None,
) -> tuple[np.ndarray, float]:
    """One filtering step of the forward recursion in the log domain.

    Parameters
    ----------
    log_alpha_prev : np.ndarray [shape=(N,)] or None
        Normalised ``log P(s_{t-1} = i | o_{0..t-1})``; ``None`` at the first frame (then
        ``log_startprob`` is used).
    log_transmat : np.ndarray [shape=(N, N)]
    log_b_t : np.ndarray [shape=(N,)]
    log_startprob : np.ndarray [shape=(N,)], optional
        Required when ``log_alpha_prev`` is None.

    Returns
    -------
    log_alpha : np.ndarray [shape=(N,)]
        Normalised ``log P(s_t = j | o_{0..t})``.
    log_c : float
        ``log P(o_t | o_{0..t-1})``; summing it over frames gives the log-likelihood.
    """
    if log_alpha_prev is None:
        if log_startprob is None:
            raise ValueError("forward_step needs log_startprob at the first frame")
        return forward_init(log_startprob, log_b_t)
    out = np.empty(log_transmat.shape[0])
    log_c = _forward_step(
        np.ascontiguousarray(log_alpha_prev, dtype=np.float64),
        np.ascontiguousarray(log_transmat, dtype=np.float64),
        np.ascontiguousarray(log_b_t, dtype=np.float64),
        out,
    )
    return out, log_c


@njit(cache=True)
def _forward_step(log_alpha_prev, log_transmat, log_b_t, out):
    n = out.shape[0]
    m = -np.inf
    for i in range(n):
        if log_alpha_prev[i] > m:
            m = log_alpha_prev[i]
    p = np.empty(n)
    for i in range(n):
        p[i] = math.exp(log_alpha_prev[i] - m)
    top = -np.inf
    for j in range(n):
        acc = 0.0
        for i in range(n):
            acc += p[i] * math.exp(log_transmat[i, j])
        v = (m + math.log(acc) if acc > 0.0 else -np.inf) + log_b_t[j]
        out[j] = v
        if v > top:
            top = v
    acc = 0.0
    for j in range(n):
        acc += math.exp(out[j] - top)
    log_c = top + math.log(acc)
    for j in range(n):
        out[j] -= log_c
    return log_c


@njit(cache=True)
def _backward_window(log_transmat, log_b_window):
    """Scaled backward pass over a window; returns (log_beta0, ok)."""
    n = log_transmat.shape[0]
    A = np.empty((n, n))
    for i in range(n):
        for j in range(n):
            A[i, j] = math.exp(log_transmat[i, j])
    out = np.empty(n)
    ok = _backward_scaled(A, log_b_window, out)
    return out, ok


@njit(cache=True)
def _backward_scaled(A, log_b_window, out):
    """``log_beta0`` of :func:`backward_window` into ``out`` in the probability domain (``A`` = exp of the log
    transition matrix); False if a message underflowed entirely (``out`` is then undefined)."""
    n = A.shape[0]
    beta = np.ones(n)
    w = np.empty(n)
    for t in range(log_b_window.shape[0] - 1, -1, -1):
        m = -np.inf
        for j in range(n):
            if log_b_window[t, j] > m:
                m = log_b_window[t, j]
        for j in range(n):
            w[j] = math.exp(log_b_window[t, j] - m) * beta[j]
        top = 0.0
        for i in range(n):
            acc = 0.0
            for j in range(n):
                acc += A[i, j] * w[j]
            beta[i] = acc
            if acc > top:
                top = acc
        if not top > 0.0:
            return False
        for i in range(n):
            beta[i] /= top
    for i in range(n):
        out[i] = math.log(beta[i]) if beta[i] > 0.0 else -np.inf
    return True


@njit(cache=True)
def _backward_log(log_transmat, log_b_window, out):
    """The log-domain fallback of :func:`backward_window` (a message underflowed in the scaled pass)."""
    n = log_transmat.shape[0]
    log_beta = np.zeros(n)
    v = np.empty(n)
    for t in range(log_b_window.shape[0] - 1, -1, -1):
        for j in range(n):
            v[j] = log_b_window[t, j] + log_beta[j]
        top = -np.inf
        for i in range(n):
            out[i] = _logsumexp_row_plus(log_transmat, i, v)
            if out[i] > top:
                top = out[i]
        for i in range(n):
            log_beta[i] = out[i] - top
    for i in range(n):
        out[i] = log_beta[i]


@njit(cache=True)
def _logsumexp_row_plus(log_transmat, i, v):
    n = v.shape[0]
    m = -np.inf
    for j in range(n):
        x = log_transmat[i, j] + v[j]
        if x > m:
            m = x
    if m == -np.inf:
        return -np.inf
    acc = 0.0
    for j in range(n):
        acc += math.exp(log_transmat[i, j] + v[j] - m)
    return m + math.log(acc)


@njit(cache=True)
def fixed_lag_posterior_batch(slots, counts, row_start, n_frames, log_b_rows, means_rows, log_startprob, transmat,
                              log_transmat, lag, delta, alpha, log_b_ring, means_ring, visual_ring, n_visual):
    """Fixed-lag posterior decoding of many streams' new frames, state carried in per-slot rings.

    For stream ``q`` (slot ``slots[q]``) the rows ``row_start[q] .. + counts[q]`` of ``log_b_rows`` (K, N) and
    ``means_rows`` (K, N, nv) are its frames ending at frame ``n_frames[q] - 1``. Each frame runs one forward
    filter step (``delta``: the newest normalised log filter per slot; ``alpha``/``log_b_ring``/``means_ring``:
    rings of the last frames) and, once ``lag`` frames have followed frame ``t - lag``, that frame's smoothed
    posterior ``gamma`` and its visual vector ``sum_n gamma_n means_n``, appended to the slot's ``visual_ring``.
    The same arithmetic as :func:`forward_step` and :func:`backward_window` (with its log-domain fallback).
    """
    N = transmat.shape[0]
    R = alpha.shape[1]
    Rv = visual_ring.shape[1]
    nv = means_rows.shape[2]
    p = np.empty(N)
    v = np.empty(N)
    g = np.empty(N)
    log_beta = np.empty(N)
    window = np.empty((lag, N))
    for q in range(slots.shape[0]):
        s = slots[q]
        c = counts[q]
        for j in range(c):
            row = row_start[q] + j
            t = n_frames[q] - c + j
            pos = t % R
            if t == 0:
                for n in range(N):
                    v[n] = log_startprob[n] + log_b_rows[row, n]
            else:
                top = -np.inf
                for i in range(N):
                    if delta[s, i] > top:
                        top = delta[s, i]
                for i in range(N):
                    p[i] = math.exp(delta[s, i] - top)
                for n in range(N):
                    acc = 0.0
                    for i in range(N):
                        acc += p[i] * transmat[i, n]
                    v[n] = (math.log(acc) + top if acc > 0.0 else -np.inf) + log_b_rows[row, n]
            vmax = -np.inf
            for n in range(N):
                if v[n] > vmax:
                    vmax = v[n]
            acc = 0.0
            for n in range(N):
                acc += math.exp(v[n] - vmax)
            norm = math.log(acc) + vmax
            for n in range(N):
                delta[s, n] = v[n] - norm
                alpha[s, pos, n] = v[n] - norm
                log_b_ring[s, pos, n] = log_b_rows[row, n]
                for d in range(nv):
                    means_ring[s, pos, n, d] = means_rows[row, n, d]
            if t < lag:
                continue
            for k in range(lag):  # frames t-lag+1 .. t, oldest first
                wpos = (t - lag + 1 + k) % R
                for n in range(N):
                    window[k, n] = log_b_ring[s, wpos, n]
            if lag == 0:
                for n in range(N):
                    log_beta[n] = 0.0
            elif not _backward_scaled(transmat, window, log_beta):
                _backward_log(log_transmat, window, log_beta)
            pos0 = (t - lag) % R
            gmax = -np.inf
            for n in range(N):
                g[n] = alpha[s, pos0, n] + log_beta[n]
                if g[n] > gmax:
                    gmax = g[n]
            total = 0.0
            for n in range(N):
                g[n] = math.exp(g[n] - gmax)
                total += g[n]
            slot_n = n_visual[s]
            out = slot_n % Rv
            for d in range(nv):
                acc = 0.0
                for n in range(N):
                    acc += g[n] * means_ring[s, pos0, n, d]
                visual_ring[s, out, d] = acc / total
            n_visual[s] = slot_n + 1


def backward_window(log_transmat: np.ndarray, log_b_window: np.ndarray) -> np.ndarray:
    """Normalised backward messages over a window that ends at the current frame.

    Parameters
    ----------
    log_transmat : np.ndarray [shape=(N, N)]
    log_b_window : np.ndarray [shape=(W, N)]
        Emission log-likelihoods of frames ``t-W+1 .. t``.

    Returns
    -------
    log_beta0 : np.ndarray [shape=(N,)]
        ``log P(o_{t-W+1..t} | s_{t-W} = i)`` up to a constant (max 0), i.e. the message that
        turns the filter at ``t-W`` into the fixed-lag smoothed posterior ``gamma_{t-W}``
        (``W = lag``).  With ``W = 0`` returns zeros.  Runs scaled in the probability domain
        (numba); falls back to the log domain if a message underflows entirely.
    """
    log_transmat = np.ascontiguousarray(log_transmat, dtype=np.float64)
    log_b_window = np.ascontiguousarray(log_b_window, dtype=np.float64)
    out, ok = _backward_window(log_transmat, log_b_window)
    if not ok:
        _backward_log(log_transmat, log_b_window, out)
    return out
