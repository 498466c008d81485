"""MAP speaker adaptation of a joint HMM (Gauvain & Lee 1994).

A speaker-independent (SI) model is the prior; a few seconds of a target speaker's joint
frames move it by EM whose M-step is the MAP estimate with conjugate priors centred on the SI
parameters.  With ``n_i = sum_t gamma_t(i)`` (expected frames of component i) and relevance
``tau``:

- means:        ``mu_i = (tau mu0_i + sum_t gamma_t(i) x_t) / (tau + n_i)``
- covariances:  ``S_i = (tau (S0_i + mu0_i mu0_i^T) + sum_t gamma_t(i) x_t x_t^T) / (tau + n_i)
  - mu_i mu_i^T`` (the second moment of the prior mixed with the data, as in Reynolds et al.'s
  GMM-UBM adaptation; positive-definite for tau > 0), then the prior's relative covariance floor;
- transitions / start / mixture weights (Dirichlet mode with pseudo-counts ``tau * a0``):
  ``a_ij = (tau a0_ij + xi_ij) / (tau + sum_j xi_ij)``.

``tau -> inf`` returns the prior; ``tau = 0`` is maximum-likelihood Baum-Welch started at the
prior.  Parameters not named in ``adapt`` keep the prior's values.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from numbers import Real

import numpy as np

from ..errors import InputError, NotFittedError
from . import kernels
from .model import ConvergenceMonitor, JointHMM, _validate_frames

__all__ = ["map_adapt", "ADAPTABLE"]

ADAPTABLE = ("means", "covars", "transmat", "weights")
"""What ``map_adapt`` can adapt; ``"transmat"`` also adapts the start probabilities."""


def _floor_covars(covars: np.ndarray, ref_var: np.ndarray, floor: float, diag: bool) -> np.ndarray:
    """The JointHMM covariance floor (eigenvalues of ``C / sqrt(r r^T)`` >= floor), pure."""
    covars = np.array(covars, dtype=np.float64)
    if diag:
        d = np.maximum(np.diagonal(covars, axis1=-2, axis2=-1), floor * ref_var)
        return d[:, :, None] * np.eye(covars.shape[-1])
    covars = 0.5 * (covars + covars.transpose(0, 2, 1))
    s = np.sqrt(ref_var)
    scale = np.outer(s, s)
    lam, vec = np.linalg.eigh(covars / scale)
    low = lam.min(axis=1) < floor
    if low.any():
        fixed = np.einsum("kij,kj,klj->kil", vec[low], np.maximum(lam[low], floor), vec[low])
        covars[low] = 0.5 * (fixed + fixed.transpose(0, 2, 1)) * scale
    return covars


def _map_rows(prior_rows: np.ndarray, counts: np.ndarray, tau: float) -> np.ndarray:
    """Dirichlet-mode interpolation of stochastic rows: ``(tau p0 + c) / (tau + sum c)``."""
    if math.isinf(tau):
        return prior_rows.copy()
    num = tau * prior_rows + counts
    tot = num.sum(axis=-1, keepdims=True)
    empty = tot[..., 0] <= 0
    out = num / np.where(tot > 0, tot, 1.0)
    out[empty] = prior_rows[empty]
    return out


def _check_adapt(adapt) -> tuple[str, ...]:
    if isinstance(adapt, str):
        adapt = (adapt,)
    try:
        adapt = tuple(adapt)
    except TypeError:
        raise InputError(f"adapt must be a sequence of names from {ADAPTABLE}, got {adapt!r}")
    bad = [a for a in adapt if a not in ADAPTABLE]
    if bad or not adapt:
        raise InputError(f"adapt must name one or more of {ADAPTABLE}, got {adapt!r}")
    return adapt


def map_adapt(
    prior: JointHMM,
    X,
    lengths=None,
    *,
    relevance: float = 16.0,
    n_iter: int = 5,
    adapt: Sequence[str] = ("means",),
) -> JointHMM:
    """MAP-adapt a fitted joint HMM to new joint frames; returns a new fitted model.

    Parameters
    ----------
    prior : JointHMM
        Fitted (speaker-independent) model; it is not modified.
    X : array-like [shape=(T, D)]
        The target speaker's joint frames ``[audio | visual]``.
    lengths : array-like of int or None
        Sequence lengths (sum = T); None = one sequence.
    relevance : float
        ``tau`` >= 0 (may be ``inf``): pseudo-frames the prior counts for.  Same for all
        adapted parameters.
    n_iter : int
        EM iterations (>= 0; 0 returns a copy of the prior).
    adapt : sequence of {"means", "covars", "transmat", "weights"}

    Returns
    -------
    JointHMM
        Same ``n_states``, ``n_mix``, ``covariance_type``, ``covar_floor`` and floor reference
        variances (``ref_var_``, the prior's) as the prior.  ``monitor_.history`` holds the
        log-likelihood of the adaptation data before each M-step (MAP-EM raises likelihood plus
        log-prior, so this need not increase).
    """
    if not hasattr(prior, "means_"):
        raise NotFittedError("map_adapt needs a fitted prior JointHMM")
    adapt = _check_adapt(adapt)
    if isinstance(relevance, bool) or not isinstance(relevance, Real) or math.isnan(relevance) or relevance < 0:
        raise InputError(f"relevance must be a number >= 0 (inf allowed), got {relevance!r}")
    tau = float(relevance)
    if isinstance(n_iter, bool) or not isinstance(n_iter, (int, np.integer)) or n_iter < 0:
        raise InputError(f"n_iter must be an integer >= 0, got {n_iter!r}")
    N, M, D = prior.means_.shape
    K = N * M
    X, lengths = _validate_frames(X, lengths, D)
    diag = prior.covariance_type == "diag"
    ref_var = np.asarray(getattr(prior, "ref_var_", np.ones(D)), dtype=np.float64)
    floor = float(prior.covar_floor)

    mu0 = prior.means_.reshape(K, D).astype(np.float64)
    cov0 = prior.covars_.reshape(K, D, D).astype(np.float64)
    start0 = np.asarray(prior.startprob_, dtype=np.float64)
    trans0 = np.asarray(prior.transmat_, dtype=np.float64)
    w0 = np.asarray(prior.weights_, dtype=np.float64)

    startprob, transmat, weights = start0.copy(), trans0.copy(), w0.copy()
    means, covars = mu0.copy(), cov0.copy()

    center = X.mean(axis=0)
    Xc = X - center
    mu0_c = mu0 - center
    # prior second moments in centred coordinates: S0 + mu0 mu0^T
    prior_sq = cov0 + mu0_c[:, :, None] * mu0_c[:, None, :]
    history: list[float] = []
    for _ in range(int(n_iter)):
        if diag:
            var = np.diagonal(covars, axis1=-2, axis2=-1)
            log_comp = kernels.log_gaussian_diag(X, means, var)
        else:
            log_comp = kernels.log_gaussian_full(X, means, covars)
        log_b, log_resp = kernels.log_mixture_frame_prob(log_comp.reshape(-1, N, M), np.log(weights))
        logprob, gamma, xi, start = kernels.forward_backward(log_b, startprob, transmat, lengths)
        history.append(float(logprob))
        resp = gamma if M == 1 else (gamma[:, :, None] * np.exp(log_resp)).reshape(-1, K)
        n = resp.sum(axis=0)  # (K,)
        s1 = resp.T @ Xc  # (K, D)

        if "transmat" in adapt:
            startprob = _map_rows(start0, start, tau)
            transmat = _map_rows(trans0, xi, tau)
        if "weights" in adapt and M > 1:
            weights = _map_rows(w0, n.reshape(N, M), tau)

        if math.isinf(tau):
            continue  # the prior's means and covariances
        denom = tau + n
        ok = denom > 1e-10  # tau = 0 and an unvisited component: keep the current values
        safe = np.where(ok, denom, 1.0)
        new_mean_c = means - center
        if "means" in adapt:
            new_mean_c = np.where(ok[:, None], (tau * mu0_c + s1) / safe[:, None], new_mean_c)
            new_means = new_mean_c + center
        else:
            new_means = means  # bit-for-bit the prior's
        if "covars" in adapt:
            s2 = (resp.T @ (Xc[:, :, None] * Xc[:, None, :]).reshape(-1, D * D)).reshape(K, D, D)
            # MAP mean is used inside the covariance estimate whether or not means are adapted
            mean_for_cov = (tau * mu0_c + s1) / safe[:, None]
            second = (tau * prior_sq + s2) / safe[:, None, None]
            new_cov = second - mean_for_cov[:, :, None] * mean_for_cov[:, None, :]
            if "means" not in adapt:
                # keep the prior means: centre the second moment on them instead
                d = mean_for_cov - new_mean_c
                new_cov = new_cov + d[:, :, None] * d[:, None, :]
            if diag:
                new_cov = np.diagonal(new_cov, axis1=-2, axis2=-1)[:, :, None] * np.eye(D)
            covars = np.where(ok[:, None, None], new_cov, covars)
            covars = _floor_covars(covars, ref_var, floor, diag)
        means = new_means

    model = JointHMM.from_params(
        startprob,
        transmat,
        means.reshape(N, M, D),
        covars.reshape(N, M, D, D),
        weights,
        covariance_type=prior.covariance_type,
        n_iter=int(n_iter),
        tol=prior.tol,
        covar_floor=prior.covar_floor,
        random_state=prior.random_state,
    )
    model.ref_var_ = ref_var.copy()
    model.monitor_ = ConvergenceMonitor(float(prior.tol), int(n_iter))
    model.monitor_.history = history
    model.monitor_.iter = len(history)
    return model
