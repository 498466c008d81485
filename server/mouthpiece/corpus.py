"""Reading a training corpus and turning it into joint audio-visual observations.

A corpus is a folder of utterances, each ``NAME.wav`` + ``NAME.fap.csv`` (columns ``time_s``,
``fap51``, ... in FAPU) + optional ``NAME.json`` ({"speaker", "language", "style", ...}).
The FAP tracks (video rate: 15/25/30 fps) are resampled to the audio feature rate, and one
joint observation per feature frame is ``[audio features | FAPs]`` (paper section 3).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import InputError
from .faps import read_fap_csv, resample_track, track_rate
from .features import FeatureConfig, load_audio, mfcc

MAX_LENGTH_MISMATCH_S = 0.25
"""Audio and FAP tracks whose durations differ by more than this are refused as mismatched."""


@dataclass
class Utterance:
    """One recording of the corpus: audio, its FAP track and what is known about it."""

    name: str
    wav_path: Path
    fap_path: Path
    meta: dict = field(default_factory=dict)

    @property
    def speaker(self) -> str:
        return str(self.meta.get("speaker", "unknown"))

    @property
    def language(self) -> str:
        return str(self.meta.get("language", "unknown"))

    @property
    def style(self) -> str:
        return str(self.meta.get("style", "speaking"))

    def load_faps(self) -> tuple[np.ndarray, list[int], float]:
        """-> (values (n_frames, k) in FAPU, fap ids, frame rate)."""
        times, values, ids = read_fap_csv(self.fap_path)
        return values, ids, track_rate(times)


def list_corpus(corpus_dir: str | Path) -> list[Utterance]:
    """All utterances of a corpus folder, sorted by name.  Errors name what is missing."""
    corpus_dir = Path(corpus_dir)
    if not corpus_dir.is_dir():
        raise InputError(f"corpus folder not found: {corpus_dir}")
    utterances = []
    for fap_path in sorted(corpus_dir.glob("*.fap.csv")):
        name = fap_path.name[: -len(".fap.csv")]
        wav = corpus_dir / f"{name}.wav"
        if not wav.is_file():
            raise InputError(f"corpus {corpus_dir}: {fap_path.name} has no audio {wav.name}")
        meta_path = corpus_dir / f"{name}.json"
        meta = {}
        if meta_path.is_file():
            try:
                meta = json.loads(meta_path.read_text(encoding="utf-8"))
            except json.JSONDecodeError as exc:
                raise InputError(f"{meta_path}: not valid JSON ({exc})") from exc
        utterances.append(Utterance(name, wav, fap_path, meta))
    if not utterances:
        raise InputError(f"corpus {corpus_dir} holds no utterances (NAME.wav + NAME.fap.csv)")
    return utterances


@dataclass
class Observations:
    """Time-aligned features of one utterance at the audio feature rate."""

    name: str
    audio: np.ndarray  # (T, n_audio)
    visual: np.ndarray  # (T, n_visual), FAPU
    fap_ids: list[int]
    meta: dict

    @property
    def joint(self) -> np.ndarray:
        return np.hstack([self.audio, self.visual])

    def __len__(self) -> int:
        return len(self.audio)


def align(audio: np.ndarray, faps: np.ndarray, fap_rate: float, config: FeatureConfig, name: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Resample a FAP track to the feature rate and trim both to the common length."""
    visual = resample_track(faps, fap_rate, config.frame_rate)
    audio_s = len(audio) / config.frame_rate
    visual_s = len(faps) / fap_rate
    if abs(audio_s - visual_s) > MAX_LENGTH_MISMATCH_S:
        raise InputError(
            f"{name}: audio lasts {audio_s:.2f} s but the FAP track {visual_s:.2f} s "
            f"(more than {MAX_LENGTH_MISMATCH_S} s apart)"
        )
    n = min(len(audio), len(visual))
    return audio[:n], visual[:n]


def load_observations(
    utterance: Utterance, config: FeatureConfig, fap_ids: Sequence[int] | None = None
) -> Observations:
    """Audio features and aligned FAPs of one utterance (only ``fap_ids`` columns, in that order)."""
    y, sr = load_audio(utterance.wav_path)
    audio = mfcc(y, sr, config)
    values, ids, rate = utterance.load_faps()
    if fap_ids is not None:
        missing = [i for i in fap_ids if i not in ids]
        if missing:
            raise InputError(f"{utterance.fap_path}: lacks FAP columns {missing}")
        values = values[:, [ids.index(i) for i in fap_ids]]
        ids = list(fap_ids)
    audio, visual = align(audio, values, rate, config, utterance.name)
    return Observations(utterance.name, audio, visual, ids, utterance.meta)


def stack(observations: Sequence[Observations]) -> tuple[np.ndarray, np.ndarray]:
    """Concatenate joint observations -> (X (sum T, D), lengths)."""
    if not observations:
        raise InputError("no observations to stack")
    return np.vstack([o.joint for o in observations]), np.array([len(o) for o in observations])
