"""Electromagnetic articulography (EMA) readers: lip coils as marker ground truth.

EMA coils glued to the lips are the closest thing to the paper's fluorescent markers: they give
the lip feature points directly, in millimetres, with no tracker in between.

* Haskins (``.mat``; Haskins Production Rate Comparison corpus): a struct array with NAME, SRATE,
  SIGNAL per channel; AUDIO at 44.1 kHz; sensors at 100 Hz, SIGNAL columns x, y, z, ... with z
  vertical (up), in mm.  Sensors UL (upper lip), LL (lower lip) and ML (the speaker's left mouth
  corner) map to feature points 8.1, 8.2 and 8.3.  There is no right-corner coil, so FAPs that
  need 8.4 (54, 59) are not emitted: Haskins gives FAPs **51, 52, 60** (vertical) and 53
  (horizontal: the corner's lateral motion, y column, sign chosen so that positive = away from
  the midline).
* MOCHA-TIMIT (``.ema`` ASCII at 500 Hz + ``.wav`` 16 kHz): 22 columns, time, a flag, then 10
  coils x/y in 1/100 mm; per the data's README the upper lip's vertical is column 10 and the
  lower lip's column 11 (0-based).  MOCHA has no corner coil: FAPs **51, 52** only.  The file
  does not say which way its vertical axis points; it is taken from the data itself: the upper
  lip coil must sit above the lower lip coil at rest (median over the utterance).

FAPU: neither set-up has a coil at the nostrils and Haskins has only one corner, so the units
are nominal adult values, the same for every EMA speaker: ``MNS0 = 30 mm`` (nostrils' line to
the corners' line) and ``MW0 = 50 mm`` (corner to corner).  FAP values therefore scale with the
true mouth size of each speaker only through their real motion in mm, which is what a coil
measures.  The neutral frame is the first frame, as in the paper, or the caller's choice.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import AudioError, InputError
from ..faps import Fapu

EMA_FAPU = Fapu(mns0=30.0, mw0=50.0)
"""Nominal FAPU (mm) for EMA recordings: no coil marks the nostrils or both corners."""

HASKINS_FAPS: tuple[int, ...] = (51, 52, 60, 53)
MOCHA_FAPS: tuple[int, ...] = (51, 52)


@dataclass
class EmaRecording:
    """Lip feature-point tracks (mm, y up) of one EMA utterance with its audio."""

    name: str
    speaker: str
    source: str  # "haskins" or "mocha"
    rate: float  # coil sample rate (frames/s)
    tracks: dict[str, np.ndarray]  # "8.1" -> (n_frames, 2) as (lateral, vertical), mm, y up
    fap_ids: tuple[int, ...]
    audio: np.ndarray  # float32 mono
    sr: int
    meta: dict = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return len(next(iter(self.tracks.values())))


def read_haskins(path: str | Path) -> EmaRecording:
    """Read a Haskins ``.mat`` file -> UL/LL/ML as 8.1/8.2/8.3 (lateral y, vertical z; mm, z up)."""
    import scipy.io

    path = Path(path)
    if not path.is_file():
        raise InputError(f"EMA file not found: {path}")
    try:
        data = scipy.io.loadmat(str(path), squeeze_me=True, struct_as_record=False)
    except (ValueError, OSError, TypeError, IndexError, NotImplementedError) as exc:  # MatReadError is a ValueError
        raise InputError(f"cannot read Haskins .mat file {path}: {exc}") from exc
    structs = [v for k, v in data.items() if not k.startswith("__")]
    if len(structs) != 1:
        raise InputError(f"{path}: expected one struct array, found variables {[k for k in data if not k.startswith('__')]}")
    channels = {}
    for entry in np.atleast_1d(structs[0]):
        try:
            channels[str(entry.NAME)] = entry
        except AttributeError:
            raise InputError(f"{path}: struct entries need NAME, SRATE, SIGNAL fields") from None
    missing = [c for c in ("AUDIO", "UL", "LL", "ML") if c not in channels]
    if missing:
        raise InputError(f"{path}: channels {missing} missing (has {sorted(channels)})")
    rates = {c: float(channels[c].SRATE) for c in ("UL", "LL", "ML")}
    if len(set(rates.values())) != 1:
        raise InputError(f"{path}: lip sensors have different rates {rates}")
    rate = rates["UL"]
    tracks = {}
    for sensor, point in (("UL", "8.1"), ("LL", "8.2"), ("ML", "8.3")):
        signal = np.asarray(channels[sensor].SIGNAL, dtype=float)
        if signal.ndim != 2 or signal.shape[1] < 3:
            raise InputError(f"{path}: {sensor} SIGNAL must be (n, >=3) x, y, z columns, got {signal.shape}")
        tracks[point] = signal[:, [1, 2]]  # (lateral y, vertical z)
    # Lateral sign: FAP 53 is positive when 8.3 moves away from the midline (UL's lateral position).
    if np.nanmedian(tracks["8.3"][:, 0]) < np.nanmedian(tracks["8.1"][:, 0]):
        for point in tracks:
            tracks[point] = tracks[point] * np.array([-1.0, 1.0])
    audio = np.asarray(channels["AUDIO"].SIGNAL, dtype=np.float32).reshape(-1)
    sr = int(channels["AUDIO"].SRATE)
    _check_audio(audio, sr, path)
    speaker = path.name.split("_")[0]
    meta = {"sentence": str(getattr(channels["AUDIO"], "SENTENCE", "")).strip()}
    return EmaRecording(path.stem, speaker, "haskins", rate, tracks, HASKINS_FAPS, audio, sr, meta)


def read_mocha(ema_path: str | Path, wav_path: str | Path | None = None) -> EmaRecording:
    """Read a MOCHA ``.ema`` (ASCII, 500 Hz, 1/100 mm) and its ``.wav`` -> UL/LL as 8.1/8.2 (mm, y up)."""
    from ..features import load_audio

    ema_path = Path(ema_path)
    wav_path = Path(wav_path) if wav_path is not None else ema_path.with_suffix(".wav")
    if not ema_path.is_file():
        raise InputError(f"EMA file not found: {ema_path}")
    try:
        table = np.loadtxt(ema_path, ndmin=2)
    except ValueError as exc:
        raise InputError(f"{ema_path}: not a MOCHA ASCII .ema table ({exc})") from exc
    if table.shape[1] != 22 or table.shape[0] < 2:
        raise InputError(f"{ema_path}: expected 22 columns (time, flag, 10 coils x/y), got shape {table.shape}")
    step = np.diff(table[:, 0])
    if np.any(step <= 0):
        raise InputError(f"{ema_path}: time column is not increasing")
    rate = 1.0 / float(np.median(step))
    upper, lower = table[:, 10] / 100.0, table[:, 11] / 100.0  # mm
    # Vertical direction from the data: the upper lip is above the lower lip.
    sign = 1.0 if np.median(upper) > np.median(lower) else -1.0
    zeros = np.zeros(len(table))
    tracks = {"8.1": np.column_stack([zeros, sign * upper]), "8.2": np.column_stack([zeros, sign * lower])}
    audio, sr = load_audio(wav_path)
    speaker = ema_path.name.split("_")[0]
    return EmaRecording(ema_path.stem, speaker, "mocha", rate, tracks, MOCHA_FAPS, audio, sr,
                        {"vertical_sign": sign, "t0": float(table[0, 0])})


def _check_audio(audio: np.ndarray, sr: int, path: Path) -> None:
    if audio.size == 0:
        raise AudioError(f"{path}: AUDIO channel is empty")
    if sr <= 0:
        raise AudioError(f"{path}: AUDIO sample rate is {sr}")
    if not np.all(np.isfinite(audio)):
        raise AudioError(f"{path}: AUDIO has {int(np.sum(~np.isfinite(audio)))} non-finite samples")


def ema_faps(recording: EmaRecording, neutral: int = 0) -> np.ndarray:
    """FAP values ``(n_frames, len(recording.fap_ids))`` in (nominal) FAPU, y up."""
    from ..faps import fap_values

    return fap_values(recording.tracks, EMA_FAPU, recording.fap_ids, neutral=neutral, y_down=False)
