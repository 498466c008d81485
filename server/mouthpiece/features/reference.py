"""The reference audio features, computed with librosa.

This is the definition every other implementation (the ONNX graph, the streaming runner) is
checked against.  Arrays are time-first: ``(n_frames, n_features)``.
"""

from __future__ import annotations

from functools import lru_cache

import librosa
import numpy as np
import scipy.fft

from ..errors import AudioError
from .config import FeatureConfig


@lru_cache(maxsize=16)
def mel_filterbank(config: FeatureConfig) -> np.ndarray:
    """librosa's (Slaney) mel filterbank for ``config``, shape ``(n_mels, n_fft // 2 + 1)``, float64."""
    return librosa.filters.mel(
        sr=config.sr, n_fft=config.n_fft, n_mels=config.n_mels, fmin=config.fmin, fmax=config.fmax
    ).astype(np.float64)


def as_mono_float(y: np.ndarray) -> np.ndarray:
    """Samples as a finite float32 mono vector in [-1, 1] (int16 is scaled by 1/32768).

    Multi-channel input is ``(n_samples, n_channels)`` and is averaged.
    """
    y = np.asarray(y)
    if y.dtype == np.int16:
        y = y.astype(np.float32) / 32768.0
    elif not np.issubdtype(y.dtype, np.floating):
        raise AudioError(f"audio samples must be int16 or float, got dtype {y.dtype}")
    if y.ndim == 2:
        y = y.mean(axis=1)
    elif y.ndim != 1:
        raise AudioError(f"audio must be 1-D (samples) or 2-D (samples, channels), got shape {y.shape}")
    if y.size == 0:
        raise AudioError("audio is empty (0 samples)")
    if not np.all(np.isfinite(y)):
        raise AudioError(f"audio contains {int(np.sum(~np.isfinite(y)))} non-finite samples (NaN or inf)")
    return y.astype(np.float32, copy=False)


def resample(y: np.ndarray, sr: int, target_sr: int) -> np.ndarray:
    """Resample float audio from ``sr`` to ``target_sr`` (soxr, high quality)."""
    if sr <= 0:
        raise AudioError(f"sample rate must be positive, got {sr}")
    if sr == target_sr:
        return y
    return librosa.resample(y, orig_sr=sr, target_sr=target_sr, res_type="soxr_hq").astype(np.float32)


def power_spectrogram(y: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Centred STFT power ``|X|^2``, time-first ``(n_frames, n_fft // 2 + 1)``, float64."""
    stft = librosa.stft(
        y.astype(np.float64),
        n_fft=config.n_fft,
        hop_length=config.hop_length,
        win_length=config.win_length,
        window="hann",
        center=True,
        pad_mode="constant",
    )
    return (np.abs(stft) ** 2).T


def static_features(power: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Static features from a power spectrogram ``(n_frames, n_bins)`` -> ``(n_frames, n_static)``."""
    amin = 10.0 ** (config.db_floor / 10.0)
    log_mel = 10.0 * np.log10(np.maximum(power @ mel_filterbank(config).T, amin))
    cepstra = scipy.fft.dct(log_mel, type=2, norm="ortho", axis=1)
    columns = []
    if config.energy == "log_energy":
        # Parseval over the one-sided spectrum: sum(w^2 x^2) = (2 sum|X_k|^2 - |X_0|^2 - |X_N/2|^2) / N.
        energy = (2.0 * power.sum(axis=1) - power[:, 0] - power[:, -1]) / config.n_fft
        columns.append(10.0 * np.log10(np.maximum(energy, amin))[:, None])
    elif config.energy == "c0":
        columns.append(cepstra[:, :1])
    columns.append(cepstra[:, 1 : 1 + config.n_cepstra])
    return np.concatenate(columns, axis=1)


def add_deltas(static: np.ndarray, config: FeatureConfig) -> np.ndarray:
    """Append regression deltas (librosa.feature.delta, edges held) up to ``config.deltas``."""
    if config.deltas == 0:
        return static
    parts = [static]
    for order in range(1, config.deltas + 1):
        parts.append(
            librosa.feature.delta(static, width=config.delta_width, order=order, axis=0, mode="nearest")
        )
    return np.concatenate(parts, axis=1)


def mfcc(y: np.ndarray, sr: int, config: FeatureConfig) -> np.ndarray:
    """Audio features of a whole signal.

    Parameters
    ----------
    y : np.ndarray [shape=(n_samples,) or (n_samples, n_channels)], int16 or float
    sr : int
        Sample rate of ``y``; resampled to ``config.sr`` if different.
    config : FeatureConfig

    Returns
    -------
    np.ndarray [shape=(n_frames, config.n_features)], float32
        ``n_frames = 1 + n_samples_at_model_rate // hop_length``.
    """
    y = resample(as_mono_float(y), sr, config.sr)
    if y.size < config.hop_length:
        raise AudioError(
            f"audio too short: {y.size} samples at {config.sr} Hz, need at least one hop ({config.hop_length})"
        )
    return add_deltas(static_features(power_spectrogram(y, config), config), config).astype(np.float32)


def n_frames(n_samples: int, config: FeatureConfig) -> int:
    """Frames that :func:`mfcc` yields for ``n_samples`` samples at the model rate."""
    return 1 + n_samples // config.hop_length
