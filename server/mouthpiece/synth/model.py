"""`SynthesisModel`: everything synthesis needs from a bundle, prepared once and shared read-only.

Splitting the joint HMM (conditional-mean gains), taking logs of A and pi and building the
ONNX session cost milliseconds; a server does it once per model, not once per stream.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np

from ..errors import InputError
from ..features import FeatureConfig
from ..hmm import AudioVisualMap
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
    onnx_bytes: bytes | None = None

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
            avmap=bundle.hmm.split(bundle.feature_config.n_features),
            defaults=SynthesisOptions(
                method=decoder.get("method", "viterbi"), sigma_frames=float(smoothing.get("sigma_frames", 2.0))
            ),
            lag_frames=int(decoder.get("lag_frames", 3)),
            onnx_bytes=bundle.onnx_bytes,
        )

    @cached_property
    def log_startprob(self) -> np.ndarray:
        return self.avmap.audio_hmm._log_startprob()

    @cached_property
    def log_transmat(self) -> np.ndarray:
        return self.avmap.audio_hmm._log_transmat()

    @property
    def n_faps(self) -> int:
        return len(self.fap_ids)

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
