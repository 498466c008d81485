"""`SynthesisModel`: everything synthesis needs from a bundle, prepared once and shared read-only.

Splitting the joint HMM (conditional-mean gains), taking logs of A and pi and building the
ONNX session cost milliseconds; a server does it once per model, not once per stream.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .. import decoder_defaults
from ..errors import InputError
from ..features import FeatureConfig
from ..features.frontend import FrontEnd
from ..hmm import AudioVisualMap, kernels
from .offline import SynthesisOptions


@dataclass(frozen=True)
class SynthesisModel:
    id: str
    name: str
    feature_config: FeatureConfig
    fap_ids: tuple[int, ...]
    avmap: AudioVisualMap
    defaults: SynthesisOptions
    lag_frames: int
    onnx_bytes: bytes | None = field(default=None, repr=False)
    frontend: FrontEnd | None = None
    """The audio front-end between the features and the HMM (None: the HMM reads the features)."""

    @classmethod
    def from_bundle(cls, bundle) -> SynthesisModel:
        """From a loaded, validated ``mouthpiece.bundle.Bundle``."""
        manifest = bundle.manifest
        decoder = manifest.get("decoder", {})
        smoothing = manifest.get("smoothing", {})
        return cls(
            id=bundle.id,
            name=bundle.name,
            feature_config=bundle.feature_config,
            fap_ids=tuple(bundle.fap_ids),
            avmap=bundle.hmm.split(bundle.n_audio),
            defaults=SynthesisOptions(
                method=decoder.get("method", decoder_defaults.METHOD),
                sigma_frames=float(smoothing.get("sigma_frames", decoder_defaults.SIGMA_FRAMES)),
            ),
            lag_frames=int(decoder.get("lag_frames", decoder_defaults.LAG_FRAMES)),
            onnx_bytes=bundle.onnx_bytes,
            frontend=bundle.frontend,
        )

    @cached_property
    def log_startprob(self) -> np.ndarray:
        return self.avmap.audio_hmm.log_startprob_

    @cached_property
    def log_transmat(self) -> np.ndarray:
        return self.avmap.audio_hmm.log_transmat_

    @property
    def n_faps(self) -> int:
        return len(self.fap_ids)

    @property
    def frontend_lookahead_frames(self) -> int:
        return 0 if self.frontend is None else self.frontend.lookahead_frames

    def latency_samples(self, lag_frames: int, smoothing_radius: int) -> int:
        """Algorithmic latency at the model rate: feature look-ahead + front-end context + decoder lag +
        smoothing radius."""
        config = self.feature_config
        frames = self.frontend_lookahead_frames + int(lag_frames) + int(smoothing_radius)
        return config.lookahead_samples + frames * config.hop_length

    # -- the per-frame hot path (precisions prepared once) -----------------------------------
    @cached_property
    def _audio_density(self) -> tuple:
        hmm = self.avmap.audio_hmm
        N, M, D = hmm.means_.shape
        means = np.ascontiguousarray(hmm.means_.reshape(N * M, D))
        if hmm.covariance_type == "diag":
            variances = np.diagonal(hmm.covars_, axis1=-2, axis2=-1).reshape(N * M, D)
            return "diag", means, variances, None, hmm.log_weights_
        inv_chol, log_det = kernels.cholesky_precisions(hmm.covars_.reshape(N * M, D, D))
        return "full", means, inv_chol, log_det, hmm.log_weights_

    def audio_log_frame_prob(self, audio: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(log_b (T, N), log_resp (T, N, M))`` of trusted audio frames, as the audio HMM computes them."""
        kind, means, a, b, log_weights = self._audio_density
        if kind == "diag":
            log_comp = kernels.log_gaussian_diag(audio, means, a)
        else:
            log_comp = kernels.log_gaussian_full(audio, means, inv_chol=a, log_det=b)
        N, M = log_weights.shape
        return kernels.log_mixture_frame_prob(log_comp.reshape(len(audio), N, M), log_weights)

    def visual_for_states(self, audio: np.ndarray, states: np.ndarray, log_resp: np.ndarray) -> np.ndarray:
        """E[v | a_t, state_t] for trusted frames (component-weighted when n_mix > 1)."""
        avmap = self.avmap
        if avmap.gains_.shape[1] == 1:
            return avmap.offsets_[states, 0] + np.einsum("tva,ta->tv", avmap.gains_[states, 0], audio)
        weights = np.zeros(log_resp.shape)
        t = np.arange(len(states))
        weights[t, states] = np.exp(log_resp[t, states])
        return avmap.visual_for_weights(audio, weights)

    def visual_for_posteriors(self, audio: np.ndarray, gamma: np.ndarray, log_resp: np.ndarray) -> np.ndarray:
        """sum_i gamma_t(i) E[v | a_t, i] for trusted frames."""
        return self.avmap.visual_for_weights(audio, gamma[:, :, None] * np.exp(log_resp))

    @cached_property
    def _feature_backends(self) -> dict:
        return {}

    def feature_backend(self, kind: str):
        """The per-frame static-feature backend ("onnx" or "numpy"), built once and shared by streams."""
        from ..features.streaming import NumpyStatic, OnnxStatic

        backends = self._feature_backends
        if kind not in backends:
            if kind == "onnx":
                backends[kind] = OnnxStatic(self.feature_config)
            elif kind == "numpy":
                backends[kind] = NumpyStatic(self.feature_config)
            else:
                raise InputError(f"feature backend must be 'onnx' or 'numpy', got {kind!r}")
        return backends[kind]
