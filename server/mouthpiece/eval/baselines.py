"""Frame-wise baselines every HMM figure is read against.

- ``NeutralFace``: all FAPs zero (the face never moves).
- ``RidgeRegression``: standardised audio features -> FAPs, linear, frame by frame.
- ``GmmRegression``: a joint Gaussian mixture over [audio | visual] (scikit-learn) and the
  conditional mean sum_k p(k | a) E[v | a, k] — the "GM" approach the paper cites (Chen & Rao).

All share ``fit(audio, visual)`` and ``predict(audio)`` on time-first arrays.
"""

from __future__ import annotations

import numpy as np
from scipy.special import logsumexp
from sklearn.linear_model import Ridge
from sklearn.mixture import GaussianMixture

from ..hmm import conditional_gains
from ..hmm.kernels import log_gaussian_full


class NeutralFace:
    name = "neutral"

    def fit(self, audio: np.ndarray, visual: np.ndarray) -> NeutralFace:
        self.n_visual_ = visual.shape[1]
        return self

    def predict(self, audio: np.ndarray) -> np.ndarray:
        return np.zeros((len(audio), self.n_visual_))


class RidgeRegression:
    name = "ridge"

    def __init__(self, alpha: float = 1.0):
        self.alpha = alpha

    def fit(self, audio: np.ndarray, visual: np.ndarray) -> RidgeRegression:
        self.mean_ = audio.mean(axis=0)
        self.scale_ = np.maximum(audio.std(axis=0), 1e-9)
        self.model_ = Ridge(alpha=self.alpha).fit((audio - self.mean_) / self.scale_, visual)
        return self

    def predict(self, audio: np.ndarray) -> np.ndarray:
        return self.model_.predict((audio - self.mean_) / self.scale_)


class GmmRegression:
    name = "gmm"

    def __init__(self, n_components: int = 16, random_state: int = 0, reg_covar: float = 1e-3):
        self.n_components = n_components
        self.random_state = random_state
        self.reg_covar = reg_covar

    def fit(self, audio: np.ndarray, visual: np.ndarray) -> GmmRegression:
        joint = np.hstack([audio, visual])
        self.n_audio_ = audio.shape[1]
        # reg_covar is absolute in scikit-learn: scale the data so that it acts relatively.
        self.scale_ = np.maximum(joint.std(axis=0), 1e-9)
        gmm = GaussianMixture(
            n_components=self.n_components,
            covariance_type="full",
            reg_covar=self.reg_covar,
            random_state=self.random_state,
            max_iter=200,
        ).fit(joint / self.scale_)
        means = gmm.means_ * self.scale_
        covars = gmm.covariances_ * np.outer(self.scale_, self.scale_)
        na = self.n_audio_
        self.log_weights_ = np.log(gmm.weights_)
        self.audio_means_ = means[:, :na]
        self.audio_covars_ = covars[:, :na, :na]
        self.gains_, self.offsets_ = conditional_gains(means, covars, na)
        return self

    def predict(self, audio: np.ndarray) -> np.ndarray:
        log_p = log_gaussian_full(audio, self.audio_means_, self.audio_covars_) + self.log_weights_
        resp = np.exp(log_p - logsumexp(log_p, axis=1, keepdims=True))  # (T, K)
        per_component = self.offsets_[None] + np.einsum("kva,ta->tkv", self.gains_, audio)
        return np.einsum("tk,tkv->tv", resp, per_component)


BASELINES = {"neutral": NeutralFace, "ridge": RidgeRegression, "gmm": GmmRegression}
