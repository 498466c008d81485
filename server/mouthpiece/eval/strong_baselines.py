"""The strongest simple baselines every lip figure is read against (utterance-level, not frame-wise).

The frame-wise baselines of :mod:`mouthpiece.eval.baselines` see one frame of the same features as the
HMM; these see what a 30-line lip-sync would use:

- ``LoudnessEnvelope``: the log-energy of each frame, standardised per utterance and smoothed over
  ~50 ms, mapped to each FAP by least squares — a volume meter driving the jaw;
- ``ContextRidge``: every raw feature standardised per utterance (mean and variance of the *whole*
  utterance: non-causal, so stronger than anything a live stream can do), stacked over +-200 ms
  (every 40 ms, i.e. +-5 video frames at 25 fps), ridge regression with the penalty chosen by
  generalised cross-validation on the training frames;
- ``ContextGmm``: the same stacked frames projected on their 16 leading principal components, a
  full-covariance joint GMM over [projection | FAPs] and its conditional mean (Chen & Rao's GM mapping
  with context).

All share ``fit(audio_list, visual_list)`` and ``predict(audio) -> visual`` on per-utterance arrays of raw
feature frames (the first column log-energy, as :class:`~mouthpiece.features.FeatureConfig` builds them); they
are given the same features as the model they are compared with (the product: log-energy + 20 cepstra).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from ..features.frontend import ridge_coefficients, stack_context
from ..synth.smoothing import smooth

CONTEXT_OFFSETS = tuple(range(-20, 21, 4))
"""+-200 ms every 40 ms at 100 feature frames per second."""


def standardise(X: np.ndarray) -> np.ndarray:
    """Per-utterance mean / variance normalisation of each column."""
    X = np.asarray(X, dtype=np.float64)
    return (X - X.mean(axis=0)) / np.maximum(X.std(axis=0), 1e-9)


class LoudnessEnvelope:
    name = "loudness"

    def __init__(self, sigma_frames: float = 2.0):
        self.sigma_frames = sigma_frames

    def _envelope(self, audio: np.ndarray) -> np.ndarray:
        return smooth(standardise(np.asarray(audio)[:, :1]), self.sigma_frames)

    def fit(self, audio: Sequence[np.ndarray], visual: Sequence[np.ndarray]) -> LoudnessEnvelope:
        E = np.vstack([self._envelope(a) for a in audio])
        V = np.vstack(visual)
        A = np.hstack([E, np.ones_like(E)])
        self.coef_ = np.linalg.lstsq(A, V, rcond=None)[0]
        return self

    def predict(self, audio: np.ndarray) -> np.ndarray:
        e = self._envelope(audio)
        return np.hstack([e, np.ones_like(e)]) @ self.coef_


class ContextRidge:
    name = "context-ridge"

    def __init__(self, offsets: tuple[int, ...] = CONTEXT_OFFSETS):
        self.offsets = offsets

    def features(self, audio: np.ndarray) -> np.ndarray:
        return stack_context(standardise(audio), self.offsets)

    def fit(self, audio: Sequence[np.ndarray], visual: Sequence[np.ndarray]) -> ContextRidge:
        S = np.vstack([self.features(a) for a in audio])
        V = np.vstack(visual).astype(np.float64)
        self.s_mean_, self.v_mean_ = S.mean(axis=0), V.mean(axis=0)
        self.coef_ = ridge_coefficients(S - self.s_mean_, V - self.v_mean_)
        return self

    def predict(self, audio: np.ndarray) -> np.ndarray:
        return (self.features(audio) - self.s_mean_) @ self.coef_ + self.v_mean_


class ContextGmm:
    name = "context-gmm"

    def __init__(self, n_components: int = 16, n_dims: int = 16, offsets: tuple[int, ...] = CONTEXT_OFFSETS,
                 random_state: int = 0):
        self.n_components, self.n_dims, self.offsets, self.random_state = n_components, n_dims, offsets, random_state

    def _project(self, audio: np.ndarray) -> np.ndarray:
        return (stack_context(standardise(audio), self.offsets) - self.s_mean_) @ self.basis_

    def fit(self, audio: Sequence[np.ndarray], visual: Sequence[np.ndarray]) -> ContextGmm:
        from .baselines import GmmRegression

        S = np.vstack([stack_context(standardise(a), self.offsets) for a in audio])
        self.s_mean_ = S.mean(axis=0)
        lam, vec = np.linalg.eigh(np.cov((S - self.s_mean_).T))
        order = np.argsort(lam)[::-1][: self.n_dims]
        self.basis_ = vec[:, order] / np.sqrt(np.maximum(lam[order], 1e-12))
        P = (S - self.s_mean_) @ self.basis_
        self.gmm_ = GmmRegression(n_components=self.n_components, random_state=self.random_state).fit(P, np.vstack(visual))
        return self

    def predict(self, audio: np.ndarray) -> np.ndarray:
        return self.gmm_.predict(self._project(audio))


STRONG_BASELINES = {"loudness": LoudnessEnvelope, "context-ridge": ContextRidge, "context-gmm": ContextGmm}
