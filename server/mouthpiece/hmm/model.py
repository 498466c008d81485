"""The joint audio-visual HMM estimator (paper section 4) and its convergence monitor."""

from __future__ import annotations

import math
import sys
import warnings
from collections.abc import Callable
from contextlib import nullcontext
from dataclasses import dataclass, field
from numbers import Integral, Real

import numpy as np

from ..errors import InputError, ModelError, NotFittedError
from . import kernels
from .kmeans import kmeans

__all__ = ["JointHMM", "ConvergenceMonitor", "ConvergenceWarning"]

_COVARIANCE_TYPES = ("full", "diag")
_INITS = ("kmeans", "params")
_MIN_OCCUPANCY = 1e-10  # expected frames below which a component keeps its previous parameters
_SCATTER_MAX_ELEMENTS = 32_000_000  # precompute x x^T per frame only below this size
FORMAT_VERSION = 1


def _single_threaded_blas():
    """Limit BLAS to one thread for the duration of a fit (if threadpoolctl is installed).

    The E/M-step matrix products are small (K x T x D^2); multi-threaded OpenBLAS made a fit
    iteration 2-2.5x slower on a loaded 2-core machine (threads spin while competing for cores)
    and was no faster on an idle one.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: without it BLAS keeps its own thread count
        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


class ConvergenceWarning(UserWarning):
    """EM's log-likelihood fell between two iterations (beyond round-off)."""


@dataclass
class ConvergenceMonitor:
    """Keeps the EM log-likelihood history and decides convergence.

    ``history[k]`` is the log-likelihood of the parameters *before* the k-th M-step (the same
    convention as hmmlearn), summed over all training frames.  EM has converged when the gain
    ``history[-1] - history[-2]`` is below ``tol`` (a fall also stops it) or after ``n_iter``
    iterations.  A fall larger than ``1e-10 * |previous|`` (round-off) raises a
    :class:`ConvergenceWarning`.
    """

    tol: float
    n_iter: int
    verbose: bool = False
    history: list[float] = field(default_factory=list)
    iter: int = 0

    def reset(self) -> None:
        self.history.clear()
        self.iter = 0

    def report(self, log_likelihood: float) -> None:
        """Record one iteration's log-likelihood; warn if it fell."""
        log_likelihood = float(log_likelihood)
        if self.history:
            prev = self.history[-1]
            delta = log_likelihood - prev
            if delta < -1e-10 * max(1.0, abs(prev)):
                warnings.warn(
                    f"log-likelihood fell at EM iteration {self.iter + 1}: "
                    f"{log_likelihood:.6f} < {prev:.6f} (delta {delta:.3e})",
                    ConvergenceWarning,
                    stacklevel=3,
                )
        else:
            delta = math.nan
        if self.verbose:
            print(f"{self.iter + 1:6d} {log_likelihood:16.6f} {delta:+16.6f}", file=sys.stderr)
        self.history.append(log_likelihood)
        self.iter += 1

    @property
    def converged(self) -> bool:
        if self.iter >= self.n_iter:
            return True
        return len(self.history) >= 2 and self.history[-1] - self.history[-2] < self.tol


def _check_int(name: str, value, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, Integral) or value < minimum:
        raise InputError(f"{name} must be an integer >= {minimum}, got {value!r}")
    return int(value)


def _check_real(name: str, value, *, positive: bool | None) -> float:
    """``positive``: True -> > 0, False -> >= 0, None -> any finite value."""
    if isinstance(value, bool) or not isinstance(value, Real) or not math.isfinite(value):
        raise InputError(f"{name} must be a finite number, got {value!r}")
    if positive is None:
        return float(value)
    if (positive and value <= 0) or value < 0:
        raise InputError(f"{name} must be {'> 0' if positive else '>= 0'}, got {value!r}")
    return float(value)


def _validate_frames(X, lengths, n_features: int | None, what: str = "X"):
    """Validated (X float64 C-contiguous, lengths int64) for public methods."""
    try:
        X = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{what} must be a numeric array of shape (n_frames, n_features): {exc}")
    if X.ndim != 2:
        raise InputError(f"{what} must be 2-D (n_frames, n_features), got shape {X.shape}")
    if X.shape[0] == 0:
        raise InputError(f"{what} has no frames (shape {X.shape})")
    if n_features is not None and X.shape[1] != n_features:
        raise InputError(f"{what} has {X.shape[1]} features, the model expects {n_features}")
    bad = ~np.isfinite(X)
    if bad.any():
        t, d = np.argwhere(bad)[0]
        kind = "NaN" if np.isnan(X[t, d]) else "inf"
        raise InputError(
            f"{what} contains {kind} at frame {t}, feature {d} ({int(bad.sum())} non-finite values)"
        )
    T = X.shape[0]
    if lengths is None:
        lengths = np.array([T], dtype=np.int64)
    else:
        raw = np.asarray(lengths)
        if raw.ndim != 1 or raw.size == 0:
            raise InputError(f"lengths must be a non-empty 1-D sequence, got shape {raw.shape}")
        if not np.issubdtype(raw.dtype, np.integer):
            if not np.all(np.equal(np.mod(raw, 1), 0)):
                raise InputError(f"lengths must be integers, got {raw.tolist()[:10]}")
        lengths = raw.astype(np.int64)
        if (lengths <= 0).any():
            i = int(np.flatnonzero(lengths <= 0)[0])
            raise InputError(f"lengths must be positive, got {lengths[i]} at index {i}")
        if int(lengths.sum()) != T:
            raise InputError(f"lengths sum to {int(lengths.sum())}, but {what} has {T} frames")
    return np.ascontiguousarray(X), lengths


class JointHMM:
    """Gaussian(-mixture) HMM over joint audio-visual frames, trained by Baum-Welch.

    Parameters
    ----------
    n_states : int
        Number of hidden states N.
    covariance_type : {"full", "diag"}
    n_mix : int
        Gaussian components per state M (paper: 1).
    n_iter : int
        Maximum EM iterations.
    tol : float
        Stop when the gain in total training log-likelihood (summed over all frames, as in
        hmmlearn) is below ``tol``.  A negative ``tol`` runs all ``n_iter`` iterations.
    covar_floor : float
        *Relative* covariance floor.  Let ``r_d`` be the training data's variance of feature d
        (features with zero variance use the mean variance of the others, or 1 if all are
        constant).  After every M-step (and at initialisation), in the scaled coordinates
        ``C' = C / sqrt(r r^T)`` every eigenvalue of every covariance is raised to at least
        ``covar_floor`` (diag: every variance ``>= covar_floor * r_d``).  Covariances already
        above the floor are left bit-for-bit untouched, so on well-conditioned data the M-step is
        plain maximum likelihood.  This guarantees positive-definite covariances even for a
        constant feature, duplicated frames or a state that owns a single frame.  A component
        whose expected occupancy is below 1e-10 frames keeps its previous parameters.
    random_state : None, int or numpy.random.Generator
        Seeds the k-means initialisation; stored as given, turned into a generator in ``fit``.
    init : {"kmeans", "params"}
        ``"kmeans"``: the paper's initialisation (k-means with k = N for the means and
        covariances, k-means within each cluster for mixtures; uniform A and pi).
        ``"params"``: start from the fitted attributes already set on the instance.
    verbose : bool
        Print each iteration's log-likelihood to stderr.
    progress : callable(iteration, log_likelihood) or None
        Called after every EM iteration (1-based iteration), e.g. for a progress bar.

    Notes
    -----
    ``fit`` runs BLAS single-threaded while it iterates (via threadpoolctl when installed; the
    limit is process-wide for the duration of the call and restored afterwards).

    Attributes
    ----------
    startprob_ : np.ndarray [shape=(N,)]
    transmat_ : np.ndarray [shape=(N, N)]
        ``transmat_[i, j] = P(s_t = j | s_{t-1} = i)``.
    weights_ : np.ndarray [shape=(N, M)]
    means_ : np.ndarray [shape=(N, M, D)]
    covars_ : np.ndarray [shape=(N, M, D, D)]
        Always stored as full matrices; for ``covariance_type="diag"`` they are diagonal.
    state_means_, state_covars_ : (N, D), (N, D, D)
        Views for ``n_mix == 1``.
    ref_var_ : np.ndarray [shape=(D,)]
        The per-feature reference variances of the covariance floor.
    n_features_ : int
    monitor_ : ConvergenceMonitor
    """

    def __init__(
        self,
        n_states: int = 16,
        covariance_type: str = "full",
        n_mix: int = 1,
        n_iter: int = 100,
        tol: float = 1e-3,
        covar_floor: float = 1e-3,
        random_state=None,
        init: str = "kmeans",
        verbose: bool = False,
        progress: Callable[[int, float], None] | None = None,
    ):
        self.n_states = n_states
        self.covariance_type = covariance_type
        self.n_mix = n_mix
        self.n_iter = n_iter
        self.tol = tol
        self.covar_floor = covar_floor
        self.random_state = random_state
        self.init = init
        self.verbose = verbose
        self.progress = progress

    def __repr__(self) -> str:
        return (
            f"JointHMM(n_states={self.n_states!r}, covariance_type={self.covariance_type!r}, "
            f"n_mix={self.n_mix!r}, n_iter={self.n_iter!r}, tol={self.tol!r}, "
            f"covar_floor={self.covar_floor!r}, random_state={self.random_state!r}, "
            f"init={self.init!r})"
        )

    # ---------------------------------------------------------------- hyperparameters

    def _check_hyperparameters(self) -> None:
        _check_int("n_states", self.n_states, 1)
        _check_int("n_mix", self.n_mix, 1)
        _check_int("n_iter", self.n_iter, 0)
        _check_real("tol", self.tol, positive=None)
        _check_real("covar_floor", self.covar_floor, positive=True)
        if self.covariance_type not in _COVARIANCE_TYPES:
            raise InputError(
                f"covariance_type must be one of {_COVARIANCE_TYPES}, got {self.covariance_type!r}"
            )
        if self.init not in _INITS:
            raise InputError(f"init must be one of {_INITS}, got {self.init!r}")
        if self.progress is not None and not callable(self.progress):
            raise InputError(f"progress must be callable or None, got {self.progress!r}")

    # ---------------------------------------------------------------- fitted-state helpers

    def _check_fitted(self) -> None:
        if not hasattr(self, "means_"):
            raise NotFittedError("this JointHMM is not fitted yet: call fit(X, lengths) first")

    @property
    def state_means_(self) -> np.ndarray:
        """Means [shape=(N, D)] (only for ``n_mix == 1``)."""
        self._check_fitted()
        if self.means_.shape[1] != 1:
            raise ModelError(f"state_means_ needs n_mix == 1, the model has {self.means_.shape[1]}")
        return self.means_[:, 0]

    @property
    def state_covars_(self) -> np.ndarray:
        """Covariances [shape=(N, D, D)] (only for ``n_mix == 1``)."""
        self._check_fitted()
        if self.covars_.shape[1] != 1:
            raise ModelError(f"state_covars_ needs n_mix == 1, the model has {self.covars_.shape[1]}")
        return self.covars_[:, 0]

    @property
    def log_startprob_(self) -> np.ndarray:
        """``log startprob_`` [shape=(N,)] (``-inf`` where zero)."""
        self._check_fitted()
        return self._log_startprob()

    @property
    def log_transmat_(self) -> np.ndarray:
        """``log transmat_`` [shape=(N, N)] (``-inf`` where zero)."""
        self._check_fitted()
        return self._log_transmat()

    @property
    def log_weights_(self) -> np.ndarray:
        """``log weights_`` [shape=(N, M)] (``-inf`` where zero)."""
        self._check_fitted()
        return self._log_weights()

    def _n_components(self) -> tuple[int, int, int]:
        N, M, D = self.means_.shape
        return N, M, D

    def _log_component_density(self, X: np.ndarray) -> np.ndarray:
        """``log N(x_t; mu_im, S_im)`` [shape=(T, N, M)]."""
        N, M, D = self._n_components()
        means = self.means_.reshape(N * M, D)
        if self.covariance_type == "diag":
            var = np.diagonal(self.covars_, axis1=-2, axis2=-1).reshape(N * M, D)
            lp = kernels.log_gaussian_diag(X, means, var)
        else:
            lp = kernels.log_gaussian_full(X, means, self.covars_.reshape(N * M, D, D))
        return lp.reshape(X.shape[0], N, M)

    def _log_weights(self) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return np.log(self.weights_)

    def _log_frame_prob(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return kernels.log_mixture_frame_prob(self._log_component_density(X), self._log_weights())

    def _log_startprob(self) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return np.log(self.startprob_)

    def _log_transmat(self) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return np.log(self.transmat_)

    # ---------------------------------------------------------------- covariance floor

    @staticmethod
    def _reference_variance(X: np.ndarray) -> np.ndarray:
        var = X.var(axis=0)
        scale = max(float(np.abs(X).max()), 1.0)
        degenerate = var <= (1e-12 * scale) ** 2
        if degenerate.all():
            return np.ones_like(var)
        out = var.copy()
        out[degenerate] = var[~degenerate].mean()
        return out

    def _apply_floor(self, covars: np.ndarray) -> np.ndarray:
        """Floor a batch [shape=(K, D, D)] of covariances in place (see ``covar_floor``)."""
        floor = float(self.covar_floor)
        s = np.sqrt(self.ref_var_)
        if self.covariance_type == "diag":
            d = np.diagonal(covars, axis1=-2, axis2=-1)
            low = d < floor * self.ref_var_
            out = np.zeros_like(covars)
            idx = np.arange(covars.shape[-1])
            out[:, idx, idx] = np.where(low, floor * self.ref_var_, d)
            return out
        covars = 0.5 * (covars + covars.transpose(0, 2, 1))
        scaled = covars / np.outer(s, s)
        lam, vec = np.linalg.eigh(scaled)
        low = lam.min(axis=1) < floor
        if low.any():
            lam_c = np.maximum(lam[low], floor)
            fixed = np.einsum("kij,kj,klj->kil", vec[low], lam_c, vec[low])
            fixed = 0.5 * (fixed + fixed.transpose(0, 2, 1))
            covars[low] = fixed * np.outer(s, s)
        return covars

    # ---------------------------------------------------------------- initialisation

    def _init_kmeans(self, X: np.ndarray, rng: np.random.Generator) -> None:
        N, M = int(self.n_states), int(self.n_mix)
        T, D = X.shape
        _, labels = kmeans(X, N, rng=rng)
        global_cov = np.atleast_2d(np.cov(X.T, bias=True))
        means = np.empty((N, M, D))
        covars = np.empty((N, M, D, D))
        for i in range(N):
            Xi = X[labels == i]
            if Xi.shape[0] == 0:  # cannot happen when T >= N, kept for safety
                Xi = X[rng.integers(T, size=1)]
            cov_i = np.atleast_2d(np.cov(Xi.T, bias=True)) if Xi.shape[0] > 1 else global_cov
            if M == 1:
                means[i, 0] = Xi.mean(axis=0)
                covars[i, 0] = cov_i
                continue
            n_i = Xi.shape[0]
            sub = kmeans(Xi, M, rng=rng)[1] if n_i >= M else None
            for m in range(M):
                Xm = Xi[sub == m] if sub is not None else Xi[[m % n_i]]
                means[i, m] = Xm.mean(axis=0)
                covars[i, m] = np.atleast_2d(np.cov(Xm.T, bias=True)) if Xm.shape[0] > 1 else cov_i
        self.startprob_ = np.full(N, 1.0 / N)
        self.transmat_ = np.full((N, N), 1.0 / N)
        self.weights_ = np.full((N, M), 1.0 / M)
        self.means_ = means
        if self.covariance_type == "diag":
            idx = np.arange(D)
            diag = covars[..., idx, idx]
            covars = np.zeros_like(covars)
            covars[..., idx, idx] = diag
        self.covars_ = self._apply_floor(covars.reshape(N * M, D, D)).reshape(N, M, D, D)

    def _init_from_params(self, D: int) -> None:
        N, M = int(self.n_states), int(self.n_mix)
        try:
            startprob = np.asarray(self.startprob_, dtype=np.float64)
            transmat = np.asarray(self.transmat_, dtype=np.float64)
            means = np.asarray(self.means_, dtype=np.float64)
            covars = np.asarray(self.covars_, dtype=np.float64)
            weights = np.asarray(getattr(self, "weights_", np.ones((N, 1))), dtype=np.float64)
        except AttributeError as exc:
            raise InputError(f"init='params' needs startprob_, transmat_, means_, covars_ set: {exc}")
        if means.ndim == 2:
            means = means[:, None, :]
        n, m, d = means.shape if means.ndim == 3 else (N, M, D)
        if self.covariance_type == "diag" and covars.ndim == means.ndim - 1:  # (N, D) vectors
            covars = covars[:, None, :]
        if self.covariance_type == "diag" and covars.ndim == 3 and covars.shape[1:] == (m, d):
            covars = covars[..., None] * np.eye(d)  # (N, M, D) vectors -> diagonal matrices
        if covars.ndim == 3:  # (N, D, D), single component
            covars = covars[:, None]
        if self.covariance_type == "diag" and covars.ndim == 4:
            covars = np.diagonal(covars, axis1=-2, axis2=-1)[..., None] * np.eye(covars.shape[-1])
        self.startprob_, self.transmat_, self.weights_ = startprob, transmat, weights
        self.means_, self.covars_ = means, covars
        self._check_params(N=N, M=M, D=D)

    def _check_params(self, N: int | None = None, M: int | None = None, D: int | None = None) -> None:
        """Shapes, stochasticity and positive-definiteness of the parameters (raises ModelError)."""
        means = self.means_
        if means.ndim != 3:
            raise ModelError(f"means_ must have shape (N, M, D), got {means.shape}")
        n, m, d = means.shape
        for name, want in (("N", N), ("M", M), ("D", D)):
            got = {"N": n, "M": m, "D": d}[name]
            if want is not None and got != want:
                raise ModelError(f"means_ has {name}={got}, expected {want}")
        checks = [
            ("startprob_", self.startprob_, (n,)),
            ("transmat_", self.transmat_, (n, n)),
            ("weights_", self.weights_, (n, m)),
            ("covars_", self.covars_, (n, m, d, d)),
        ]
        for name, arr, shape in checks:
            if arr.shape != shape:
                raise ModelError(f"{name} must have shape {shape}, got {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ModelError(f"{name} contains non-finite values")
        for name, arr, axis in (("startprob_", self.startprob_, 0), ("transmat_", self.transmat_, 1),
                                ("weights_", self.weights_, 1)):
            if (arr < 0).any():
                raise ModelError(f"{name} has negative entries (min {arr.min():g})")
            sums = arr.sum(axis=axis)
            if not np.allclose(sums, 1.0, rtol=0, atol=1e-8):
                raise ModelError(f"{name} must sum to 1 along axis {axis}, got sums {np.round(sums, 6)}")
        try:
            np.linalg.cholesky(self.covars_.reshape(n * m, d, d))
        except np.linalg.LinAlgError:
            raise ModelError("covars_ contains a matrix that is not symmetric positive-definite")

    # ---------------------------------------------------------------- EM

    def _scatter_basis(self, X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        """Centre X (for accuracy) and precompute per-frame products for the M-step GEMM.

        Returns ``(center, Xc, XX)``: XX is ``Xc**2`` (diag), the flattened outer products (full, when they
        fit in ``_SCATTER_MAX_ELEMENTS``) or None (full, computed per component in the M-step instead).
        """
        center = X.mean(axis=0)
        Xc = X - center
        T, D = X.shape
        if self.covariance_type == "diag":
            return center, Xc, Xc**2
        if T * D * D <= _SCATTER_MAX_ELEMENTS:
            return center, Xc, (Xc[:, :, None] * Xc[:, None, :]).reshape(T, D * D)
        return center, Xc, None

    def _em_step(self, X, lengths, center, Xc, XX) -> float:
        N, M, D = self._n_components()
        K = N * M
        log_b, log_resp = self._log_frame_prob(X)
        logprob, gamma, xi, start = kernels.forward_backward(
            log_b, self.startprob_, self.transmat_, lengths
        )
        if M == 1:
            resp = gamma
        else:
            resp = (gamma[:, :, None] * np.exp(log_resp)).reshape(-1, K)
        post = resp.sum(axis=0)  # (K,)
        obs = resp.T @ Xc  # (K, D), centred coordinates
        if XX is not None:
            sq = resp.T @ XX
        else:
            sq = np.stack([(Xc * resp[:, k, None]).T @ Xc for k in range(K)]).reshape(K, D * D)
        # ---- M-step: transitions and start
        self.startprob_ = start / start.sum()
        rows = xi.sum(axis=1)
        keep = rows <= 0
        new_trans = xi / np.where(keep, 1.0, rows)[:, None]
        new_trans[keep] = self.transmat_[keep]
        self.transmat_ = new_trans
        # ---- weights, means, covariances
        occ = post > _MIN_OCCUPANCY
        if M > 1:
            state_post = post.reshape(N, M).sum(axis=1, keepdims=True)
            w = post.reshape(N, M) / np.where(state_post > 0, state_post, 1.0)
            w_keep = state_post[:, 0] <= _MIN_OCCUPANCY
            w[w_keep] = self.weights_[w_keep]
            self.weights_ = w
        denom = np.where(occ, post, 1.0)
        mean_c = obs / denom[:, None]
        means = self.means_.reshape(K, D).copy()
        covars = self.covars_.reshape(K, D, D).copy()
        if self.covariance_type == "diag":
            var = sq / denom[:, None] - mean_c**2
            new_cov = np.zeros((K, D, D))
            idx = np.arange(D)
            new_cov[:, idx, idx] = var
        else:
            new_cov = sq.reshape(K, D, D) / denom[:, None, None] - mean_c[:, :, None] * mean_c[:, None, :]
        means[occ] = mean_c[occ] + center
        covars[occ] = new_cov[occ]
        self.means_ = means.reshape(N, M, D)
        self.covars_ = self._apply_floor(covars).reshape(N, M, D, D)
        return logprob

    def fit(self, X, lengths=None) -> "JointHMM":
        """Estimate the parameters by Baum-Welch.

        Parameters
        ----------
        X : array-like [shape=(T, D)]
            Concatenated joint frames ``[audio | visual]`` of all training sequences.
        lengths : array-like of int [shape=(n_sequences,)] or None
            Sequence lengths (sum = T); None = one sequence.

        Returns
        -------
        self
        """
        self._check_hyperparameters()
        X, lengths = _validate_frames(X, lengths, None)
        N, M = int(self.n_states), int(self.n_mix)
        T, D = X.shape
        if T < N * M:
            raise InputError(
                f"too few frames for the model: got {T} frames, need at least "
                f"n_states * n_mix = {N * M}"
            )
        rng = (
            self.random_state
            if isinstance(self.random_state, np.random.Generator)
            else np.random.default_rng(self.random_state)
        )
        self.ref_var_ = self._reference_variance(X)
        self.n_features_ = D
        if self.init == "kmeans":
            self._init_kmeans(X, rng)
        else:
            self._init_from_params(D)
        self.monitor_ = ConvergenceMonitor(float(self.tol), int(self.n_iter), bool(self.verbose))
        center, Xc, XX = self._scatter_basis(X)
        with _single_threaded_blas():
            for it in range(int(self.n_iter)):
                logprob = self._em_step(X, lengths, center, Xc, XX)
                self.monitor_.report(logprob)
                if self.progress is not None:
                    self.progress(it + 1, logprob)
                if self.monitor_.converged:
                    break
        return self

    # ---------------------------------------------------------------- inference

    def _prepare(self, X, lengths):
        self._check_fitted()
        return _validate_frames(X, lengths, self.means_.shape[2])

    def score(self, X, lengths=None) -> float:
        """Total log-likelihood ``sum_s log P(O_s | model)`` of the sequences in X [shape=(T, D)]."""
        X, lengths = self._prepare(X, lengths)
        log_b, _ = self._log_frame_prob(X)
        return kernels.forward_backward(log_b, self.startprob_, self.transmat_, lengths, want_xi=False)[0]

    def score_samples(self, X, lengths=None) -> tuple[float, np.ndarray]:
        """``(log-likelihood, posteriors [shape=(T, N)])``; posteriors = ``P(s_t = i | O)``."""
        X, lengths = self._prepare(X, lengths)
        log_b, _ = self._log_frame_prob(X)
        lp, gamma, _, _ = kernels.forward_backward(
            log_b, self.startprob_, self.transmat_, lengths, want_xi=False
        )
        return lp, gamma

    def predict_proba(self, X, lengths=None) -> np.ndarray:
        """State posteriors ``P(s_t = i | O)`` [shape=(T, N)]."""
        return self.score_samples(X, lengths)[1]

    def decode(self, X, lengths=None) -> tuple[float, np.ndarray]:
        """Viterbi: ``(log P(O, best path), states [shape=(T,)] int64)``."""
        X, lengths = self._prepare(X, lengths)
        log_b, _ = self._log_frame_prob(X)
        return kernels.viterbi(log_b, self._log_startprob(), self._log_transmat(), lengths)

    def predict(self, X, lengths=None) -> np.ndarray:
        """Viterbi state path [shape=(T,)]."""
        return self.decode(X, lengths)[1]

    def sample(self, n_samples: int = 1, random_state=None) -> tuple[np.ndarray, np.ndarray]:
        """Draw one sequence: ``(X [shape=(n_samples, D)], states [shape=(n_samples,)])``."""
        self._check_fitted()
        n_samples = _check_int("n_samples", n_samples, 1)
        rng = (
            random_state
            if isinstance(random_state, np.random.Generator)
            else np.random.default_rng(random_state)
        )
        N, M, D = self._n_components()
        chol = np.linalg.cholesky(self.covars_)
        states = np.empty(n_samples, dtype=np.int64)
        s = rng.choice(N, p=self.startprob_)
        for t in range(n_samples):
            if t:
                s = rng.choice(N, p=self.transmat_[s])
            states[t] = s
        comps = np.array([rng.choice(M, p=self.weights_[s]) for s in states])
        z = rng.standard_normal((n_samples, D))
        X = self.means_[states, comps] + np.einsum("tij,tj->ti", chol[states, comps], z)
        return X, states

    # ---------------------------------------------------------------- audio sub-model

    def split(self, n_audio: int):
        """Audio sub-HMM and visual mapping (paper Fig. 4-5); see :class:`AudioVisualMap`.

        ``n_audio`` leading features are audio, the rest visual.
        """
        from .mapping import AudioVisualMap

        return AudioVisualMap.from_joint(self, n_audio)

    @classmethod
    def from_params(
        cls,
        startprob: np.ndarray,
        transmat: np.ndarray,
        means: np.ndarray,
        covars: np.ndarray,
        weights: np.ndarray | None = None,
        *,
        covariance_type: str = "full",
        **hyper,
    ) -> "JointHMM":
        """A fitted model from parameters (means (N, M, D) or (N, D); covars (N, M, D, D),
        (N, D, D), or diag (N, M, D)/(N, D)).  Raises ModelError on inconsistent shapes."""
        means = np.asarray(means, dtype=np.float64)
        n = means.shape[0]
        m = means.shape[1] if means.ndim == 3 else 1
        model = cls(n_states=n, n_mix=m, covariance_type=covariance_type, init="params", **hyper)
        model.startprob_ = np.asarray(startprob, dtype=np.float64)
        model.transmat_ = np.asarray(transmat, dtype=np.float64)
        model.means_ = means
        model.covars_ = np.asarray(covars, dtype=np.float64)
        model.weights_ = np.ones((n, 1)) if weights is None else np.asarray(weights, dtype=np.float64)
        model._init_from_params(means.shape[-1])
        model.n_features_ = model.means_.shape[2]
        if not hasattr(model, "ref_var_"):
            model.ref_var_ = np.ones(model.n_features_)
        return model

    # ---------------------------------------------------------------- persistence

    def to_arrays(self) -> dict[str, np.ndarray]:
        """Parameters and hyperparameters as plain arrays (``np.savez(..., **d)``, no pickle).

        ``random_state`` is saved as an int (-1 when it was None or a Generator).
        """
        self._check_fitted()
        rs = self.random_state
        rs = int(rs) if isinstance(rs, Integral) and not isinstance(rs, bool) else -1
        history = getattr(getattr(self, "monitor_", None), "history", [])
        return {
            "format_version": np.array(FORMAT_VERSION, dtype=np.int64),
            "n_states": np.array(int(self.n_states), dtype=np.int64),
            "covariance_type": np.array(str(self.covariance_type)),
            "n_mix": np.array(int(self.n_mix), dtype=np.int64),
            "n_iter": np.array(int(self.n_iter), dtype=np.int64),
            "tol": np.array(float(self.tol)),
            "covar_floor": np.array(float(self.covar_floor)),
            "random_state": np.array(rs, dtype=np.int64),
            "init": np.array(str(self.init)),
            "startprob": self.startprob_.copy(),
            "transmat": self.transmat_.copy(),
            "weights": self.weights_.copy(),
            "means": self.means_.copy(),
            "covars": self.covars_.copy(),
            "ref_var": self.ref_var_.copy(),
            "log_likelihood_history": np.asarray(history, dtype=np.float64),
        }

    @classmethod
    def from_arrays(cls, d) -> "JointHMM":
        """Inverse of :meth:`to_arrays` (accepts a dict or an ``np.load`` NpzFile). ModelError if bad."""
        required = ("n_states", "covariance_type", "n_mix", "startprob", "transmat", "weights",
                    "means", "covars")
        missing = [k for k in required if k not in d]
        if missing:
            raise ModelError(f"HMM arrays are missing keys {missing}")
        version = int(d["format_version"]) if "format_version" in d else FORMAT_VERSION
        if version > FORMAT_VERSION:
            raise ModelError(f"HMM format_version {version} is newer than supported {FORMAT_VERSION}")
        rs = int(d["random_state"]) if "random_state" in d else -1
        model = cls(
            n_states=int(d["n_states"]),
            covariance_type=str(d["covariance_type"]),
            n_mix=int(d["n_mix"]),
            n_iter=int(d["n_iter"]) if "n_iter" in d else 100,
            tol=float(d["tol"]) if "tol" in d else 1e-3,
            covar_floor=float(d["covar_floor"]) if "covar_floor" in d else 1e-3,
            random_state=None if rs < 0 else rs,
            init=str(d["init"]) if "init" in d else "kmeans",
        )
        if model.covariance_type not in _COVARIANCE_TYPES:
            raise ModelError(f"unknown covariance_type {model.covariance_type!r} in HMM arrays")
        model.startprob_ = np.array(d["startprob"], dtype=np.float64)
        model.transmat_ = np.array(d["transmat"], dtype=np.float64)
        model.weights_ = np.array(d["weights"], dtype=np.float64)
        model.means_ = np.array(d["means"], dtype=np.float64)
        model.covars_ = np.array(d["covars"], dtype=np.float64)
        if model.means_.ndim != 3:
            raise ModelError(f"means must have shape (N, M, D), got {model.means_.shape}")
        model._check_params(N=model.n_states, M=model.n_mix)
        D = model.means_.shape[2]
        model.n_features_ = D
        model.ref_var_ = np.array(d["ref_var"], dtype=np.float64) if "ref_var" in d else np.ones(D)
        model.monitor_ = ConvergenceMonitor(model.tol, model.n_iter)
        if "log_likelihood_history" in d:
            model.monitor_.history = [float(v) for v in np.asarray(d["log_likelihood_history"])]
            model.monitor_.iter = len(model.monitor_.history)
        return model
