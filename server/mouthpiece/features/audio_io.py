"""Reading audio files into float32 mono arrays, with clear errors for bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import soundfile

from ..errors import AudioError
from .reference import as_mono_float


def load_audio(path: str | Path) -> tuple[np.ndarray, int]:
    """Read an audio file (wav, flac, ogg, ...) -> (float32 mono samples, sample rate).

    Raises
    ------
    AudioError
        If the file is missing, unreadable, empty or contains non-finite samples.
    """
    path = Path(path)
    if not path.is_file():
        raise AudioError(f"audio file not found: {path}")
    try:
        data, sr = soundfile.read(str(path), dtype="float32", always_2d=True)
    except (RuntimeError, soundfile.LibsndfileError, ValueError) as exc:
        raise AudioError(f"cannot read audio file {path}: {exc}") from exc
    if data.shape[0] == 0:
        raise AudioError(f"audio file {path} is empty (0 samples)")
    try:
        return as_mono_float(data), int(sr)
    except AudioError as exc:
        raise AudioError(f"{path}: {exc}") from exc


def save_wav(path: str | Path, y: np.ndarray, sr: int) -> None:
    """Write float or int16 mono samples as 16-bit PCM wav."""
    soundfile.write(str(path), np.asarray(y), sr, subtype="PCM_16")
