"""Audio sub-HMM and the state-conditional audio -> visual mapping (paper section 4 end, Fig. 4-5).

For a joint Gaussian with mean ``[mu_a; mu_v]`` and covariance ``[[S_aa, S_av], [S_va, S_vv]]``,
the peak of the slice at ``a = o_a`` (paper: ``argmax_v N(a, v | a = o_a)``) is the conditional
mean ``E[v | a] = mu_v + S_va S_aa^-1 (a - mu_a) = offset + gain @ a``.
"""

from __future__ import annotations

import numpy as np

from .. import decoder_defaults
from ..errors import InputError
from . import kernels
from .model import JointHMM, _validate_frames

__all__ = ["AudioVisualMap", "conditional_mean", "conditional_gains"]

_METHODS = decoder_defaults.METHODS


def conditional_gains(
    means: np.ndarray, covars: np.ndarray, n_audio: int
) -> tuple[np.ndarray, np.ndarray]:
    """Affine maps of the conditional means of a batch of joint Gaussians.

    Parameters
    ----------
    means : np.ndarray [shape=(K, D)]
    covars : np.ndarray [shape=(K, D, D)]
    n_audio : int
        The first ``n_audio`` coordinates are the conditioning (audio) block.

    Returns
    -------
    gains : np.ndarray [shape=(K, D - n_audio, n_audio)]
        ``S_va S_aa^-1``.
    offsets : np.ndarray [shape=(K, D - n_audio)]
        ``mu_v - gains @ mu_a``, so ``E[v | a, k] = offsets[k] + gains[k] @ a``.
    """
    means = np.asarray(means, dtype=np.float64)
    covars = np.asarray(covars, dtype=np.float64)
    na = n_audio
    s_aa = covars[:, :na, :na]
    s_va = covars[:, na:, :na]
    # gains = S_va S_aa^-1  <=>  S_aa gains^T = S_av  (S_aa symmetric)
    gains = np.linalg.solve(s_aa, s_va.transpose(0, 2, 1)).transpose(0, 2, 1)
    offsets = means[:, na:] - np.einsum("kva,ka->kv", gains, means[:, :na])
    return gains, offsets


def conditional_mean(a: np.ndarray, mean: np.ndarray, covar: np.ndarray) -> np.ndarray:
    """``E[v | a]`` of one joint Gaussian over ``[a; v]``.

    Parameters
    ----------
    a : np.ndarray [shape=(n_audio,) or (T, n_audio)]
    mean : np.ndarray [shape=(D,)]
    covar : np.ndarray [shape=(D, D)]

    Returns
    -------
    v : np.ndarray [shape=(D - n_audio,) or (T, D - n_audio)]
    """
    a = np.asarray(a, dtype=np.float64)
    na = a.shape[-1]
    gains, offsets = conditional_gains(np.asarray(mean)[None], np.asarray(covar)[None], na)
    return offsets[0] + a @ gains[0].T


class AudioVisualMap:
    """The audio HMM of a joint model plus the per-state(-component) visual regressors.

    Attributes
    ----------
    audio_hmm : JointHMM
        Same ``startprob_``, ``transmat_``, ``weights_``; means/covariances restricted to the
        audio block (paper Fig. 4).
    n_audio, n_visual : int
    gains_ : np.ndarray [shape=(N, M, n_visual, n_audio)]
    offsets_ : np.ndarray [shape=(N, M, n_visual)]
        ``E[v | a, state i, component m] = offsets_[i, m] + gains_[i, m] @ a``.
    """

    def __init__(self, audio_hmm: JointHMM, gains: np.ndarray, offsets: np.ndarray):
        self.audio_hmm = audio_hmm
        self.gains_ = gains
        self.offsets_ = offsets
        self.n_audio = int(gains.shape[3])
        self.n_visual = int(gains.shape[2])

    @classmethod
    def from_joint(cls, model: JointHMM, n_audio: int) -> "AudioVisualMap":
        """Split a fitted joint model whose first ``n_audio`` features are audio."""
        model._check_fitted()
        N, M, D = model.means_.shape
        if isinstance(n_audio, bool) or not isinstance(n_audio, (int, np.integer)) or not 1 <= n_audio < D:
            raise InputError(f"n_audio must be an integer in [1, {D - 1}] for {D} features, got {n_audio!r}")
        na = int(n_audio)
        audio = JointHMM.from_params(
            model.startprob_,
            model.transmat_,
            model.means_[:, :, :na],
            model.covars_[:, :, :na, :na],
            model.weights_,
            covariance_type=model.covariance_type,
            covar_floor=model.covar_floor,
        )
        audio.ref_var_ = np.asarray(model.ref_var_)[:na].copy()
        gains, offsets = conditional_gains(
            model.means_.reshape(N * M, D), model.covars_.reshape(N * M, D, D), na
        )
        return cls(audio, gains.reshape(N, M, D - na, na), offsets.reshape(N, M, D - na))

    # ---------------------------------------------------------------- audio HMM inference

    def _validate(self, A, lengths):
        return _validate_frames(A, lengths, self.n_audio, what="audio features")

    def audio_log_frame_prob(self, A) -> tuple[np.ndarray, np.ndarray]:
        """``(log_b [shape=(T, N)], log component responsibilities [shape=(T, N, M)])`` for audio."""
        A, _ = self._validate(A, None)
        return self.audio_hmm._log_frame_prob(A)

    def decode_audio(self, A, lengths=None) -> tuple[float, np.ndarray]:
        """Viterbi on the audio HMM: ``(logprob, states [shape=(T,)])``."""
        return self.audio_hmm.decode(A, lengths)

    def posteriors_audio(self, A, lengths=None) -> np.ndarray:
        """Forward-backward state posteriors on the audio HMM [shape=(T, N)]."""
        return self.audio_hmm.predict_proba(A, lengths)

    # ---------------------------------------------------------------- visual output

    def visual_for_weights(self, A: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """``sum_{i,m} weights[t, i, m] * E[v | a_t, i, m]`` [shape=(T, n_visual)].

        ``A`` [shape=(T, n_audio)] is trusted (validated by the callers); ``weights``
        [shape=(T, N, M)].
        """
        T = A.shape[0]
        N, M, nv, na = self.gains_.shape
        W = weights.reshape(T, N * M)
        out = W @ self.offsets_.reshape(N * M, nv)
        G = (W @ self.gains_.reshape(N * M, nv * na)).reshape(T, nv, na)
        out += np.einsum("tva,ta->tv", G, A)
        return out

    def _component_resp(self, A: np.ndarray) -> np.ndarray:
        log_b, log_resp = self.audio_hmm._log_frame_prob(A)
        return np.exp(log_resp)

    def visual_for_states(self, A, states) -> np.ndarray:
        """Conditional mean of the given state per frame [shape=(T, n_visual)].

        With mixtures the components of the state are weighted by their responsibility given
        the audio frame.  ``states`` [shape=(T,)] e.g. from :meth:`decode_audio` or
        :class:`~mouthpiece.hmm.streaming.FixedLagViterbi`.
        """
        A, _ = self._validate(A, None)
        states = np.asarray(states, dtype=np.int64)
        N = self.gains_.shape[0]
        if states.shape != (A.shape[0],):
            raise InputError(f"states must have shape ({A.shape[0]},), got {states.shape}")
        if states.size and (states.min() < 0 or states.max() >= N):
            raise InputError(f"states must be in [0, {N - 1}], got range [{states.min()}, {states.max()}]")
        resp = self._component_resp(A)
        W = np.zeros_like(resp)
        t = np.arange(A.shape[0])
        W[t, states] = resp[t, states]
        return self.visual_for_weights(A, W)

    def visual_for_posteriors(self, A, gamma) -> np.ndarray:
        """``sum_i gamma[t, i] E[v | a_t, i]`` [shape=(T, n_visual)]; gamma [shape=(T, N)]."""
        A, _ = self._validate(A, None)
        gamma = np.asarray(gamma, dtype=np.float64)
        if gamma.shape != (A.shape[0], self.gains_.shape[0]):
            raise InputError(f"gamma must have shape {(A.shape[0], self.gains_.shape[0])}, got {gamma.shape}")
        resp = self._component_resp(A)
        return self.visual_for_weights(A, gamma[:, :, None] * resp)

    def predict(self, A, lengths=None, method: str = "viterbi") -> np.ndarray:
        """Visual features for audio frames.

        Parameters
        ----------
        A : array-like [shape=(T, n_audio)]
        lengths : array-like of int or None
        method : {"viterbi", "posterior"}
            ``"viterbi"``: conditional mean of the Viterbi state (the paper);
            ``"posterior"``: ``sum_i gamma_t(i) E[v | a_t, i]`` from forward-backward.

        Returns
        -------
        V : np.ndarray [shape=(T, n_visual)]
        """
        if method not in _METHODS:
            raise InputError(f"method must be one of {_METHODS}, got {method!r}")
        A, lengths = self._validate(A, lengths)
        log_b, log_resp = self.audio_hmm._log_frame_prob(A)
        hmm = self.audio_hmm
        if method == "viterbi":
            _, states = kernels.viterbi(log_b, hmm._log_startprob(), hmm._log_transmat(), lengths)
            W = np.zeros_like(log_resp)
            t = np.arange(A.shape[0])
            W[t, states] = np.exp(log_resp[t, states])
        else:
            _, gamma, _, _ = kernels.forward_backward(
                log_b, hmm.startprob_, hmm.transmat_, lengths, want_xi=False
            )
            W = gamma[:, :, None] * np.exp(log_resp)
        return self.visual_for_weights(A, W)
