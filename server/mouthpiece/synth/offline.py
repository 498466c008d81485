"""Offline synthesis: audio features -> visual features (paper section 5), then smoothing.

``synthesize_visual`` is the pure core; ``synthesize`` runs it on raw audio for a model
bundle, at any requested output frame rate.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import decoder_defaults
from ..errors import InputError
from ..faps import resample_track
from ..features import FeatureConfig, mfcc
from ..features.frontend import FrontEnd
from ..hmm import AudioVisualMap
from .smoothing import apply_kernel, decimation_factor, output_kernel

METHODS = decoder_defaults.METHODS


@dataclass(frozen=True)
class SynthesisOptions:
    """How audio is turned into FAPs.

    method : "viterbi" (the paper: the conditional mean of the decoded state) or "posterior"
        (sum over states of the posterior times the conditional mean).
    sigma_frames : Gaussian smoothing sigma, in feature frames (0 = none).
    """

    method: str = decoder_defaults.METHOD
    sigma_frames: float = decoder_defaults.SIGMA_FRAMES

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise InputError(f"decoder method must be one of {METHODS}, got {self.method!r}")
        if not self.sigma_frames >= 0:
            raise InputError(f"sigma_frames must be >= 0, got {self.sigma_frames}")


def synthesize_visual(
    avmap: AudioVisualMap, audio: np.ndarray, options: SynthesisOptions, step: int = 1, frontend: FrontEnd | None = None
) -> np.ndarray:
    """Visual features for audio features ``(T, n_features)`` of one utterance (through ``frontend``
    when the model has one, else straight into the HMM).

    Returns ``(ceil(T / step), n_visual)``: every ``step``-th frame of the smoothed track (the
    smoothing Gaussian widened to at least ``step / 2`` frames so that decimation does not alias).
    """
    audio = np.asarray(audio, dtype=float)
    if frontend is not None:
        if len(audio) == 0:
            raise InputError("no audio frames to synthesise from")
        audio = frontend.transform(audio)
    if audio.ndim != 2 or audio.shape[1] != avmap.n_audio:
        raise InputError(f"audio features must be (T, {avmap.n_audio}), got shape {audio.shape}")
    if len(audio) == 0:
        raise InputError("no audio frames to synthesise from")
    visual = avmap.predict(audio, method=options.method)
    return apply_kernel(visual, output_kernel(options.sigma_frames, step))[::step]


@dataclass
class FapTrack:
    """A synthesised FAP track: values (n_frames, n_faps) in FAPU at ``rate`` frames/s."""

    values: np.ndarray
    fap_ids: list[int]
    rate: float

    @property
    def times(self) -> np.ndarray:
        return np.arange(len(self.values)) / self.rate


def synthesize(
    avmap: AudioVisualMap,
    feature_config: FeatureConfig,
    fap_ids: list[int],
    samples: np.ndarray,
    sr: int,
    options: SynthesisOptions = SynthesisOptions(),
    output_rate: float | None = None,
    features: np.ndarray | None = None,
    frontend: FrontEnd | None = None,
) -> FapTrack:
    """FAPs for a whole recording.

    ``features`` may be given when they were computed elsewhere (the bundle's ONNX graph);
    otherwise the librosa reference computes them.  ``output_rate`` defaults to the feature
    frame rate.  A rate that divides it (50, 25, 20, ... for 100) is an exact decimation, the
    same as the streaming session's; any other rate is resampled (low-passed when lower).
    """
    if features is None:
        features = mfcc(samples, sr, feature_config)
    rate = feature_config.frame_rate
    if output_rate is None or output_rate == rate:
        return FapTrack(synthesize_visual(avmap, features, options, frontend=frontend), list(fap_ids), rate)
    if output_rate <= 0:
        raise InputError(f"output rate must be positive, got {output_rate}")
    try:
        step = decimation_factor(rate, output_rate)
    except InputError:
        visual = resample_track(synthesize_visual(avmap, features, options, frontend=frontend), rate, output_rate)
    else:
        visual = synthesize_visual(avmap, features, options, step, frontend=frontend)
    return FapTrack(visual, list(fap_ids), float(output_rate))
