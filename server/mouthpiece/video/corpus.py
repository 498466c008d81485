"""Building a training corpus from recordings: videos (MediaPipe or marker tracking) and EMA.

``build_corpus(sources, out_dir)`` walks files and folders and writes, per utterance, the corpus
layout the trainer reads (``mouthpiece.corpus``):

* ``NAME.wav`` -- the audio, mono, at its native rate (the trainer resamples to the model's);
* ``NAME.fap.csv`` -- ``time_s,fap51,fap52,fap59,fap60,...`` in FAPU at the *video* frame rate
  (EMA: the coil rate); the trainer resamples it to the audio feature rate;
* ``NAME.json`` -- ``{"speaker", "language", "style", ["sex",] "source", "fps", "fapu", "frames",
  "frames_lost", ...}``;

and ``corpus.json``, the summary (speakers, minutes, frames read / tracked / lost / written,
failures with their reasons).  Bad input never stops the build: a file with no face, no audio
track, an unreadable file, a neutral frame index outside a clip's frames is listed as a failure
with a clear message naming the file; an audio/video length mismatch is
trimmed to the shorter and reported; a face lost for longer than ``max_gap_s`` splits the
utterance into its tracked parts (``NAME.p1``, ``NAME.p2``, ...), parts shorter than
``min_segment_s`` are dropped and counted as lost.

Sources recognised: ``.mpg .mp4 .avi .mov .mkv .webm`` (video with audio), ``.mat`` (Haskins
EMA), ``.ema`` (MOCHA EMA, with the ``.wav`` beside it).  Speaker ids come from the naming of
the data in ``../shared/data`` (see ``speaker_id``).

Language, style and sex (the conditions ``mouthpiece experiment`` compares, paper Tables 5-7) are inputs:
``build_corpus(..., language=, style=, sex=)`` (``--language``, ``--style``, ``--sex``) for every recording of
the build, overridden per folder by a ``metadata.json`` beside the recordings (``{"language": "zh", "sex":
"f", "style": "singing"}``, any of the three keys; it applies to the recordings in that folder, not below
it).  Without either: language ``en``, style ``speaking``, no sex.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ..errors import InputError, MouthpieceError
from ..faps import Fapu, fap_values, write_fap_csv
from ..features import save_wav

VIDEO_SUFFIXES = (".mpg", ".mpeg", ".mp4", ".avi", ".mov", ".mkv", ".webm")
EMA_SUFFIXES = (".mat", ".ema")
METADATA_FILE = "metadata.json"
"""Per-folder conditions of the recordings in that folder (see the module note)."""
CONDITION_KEYS = ("language", "style", "sex")
MARKER_FAPS: tuple[int, ...] = (51, 52, 59, 60, 53, 54)

Log = Callable[[str], None]


@dataclass
class UtteranceRecord:
    """One utterance written to the corpus."""

    name: str
    source: str
    speaker: str
    seconds: float
    frames: int
    frames_lost: int
    fps: float
    warnings: list[str] = field(default_factory=list)
    av_lag_s: float | None = None  # estimated lip/audio lag of the recording (s, + = audio later)
    sync_shift_s: float = 0.0  # by how much the FAP track was delayed to meet the audio


@dataclass
class CorpusSummary:
    """What a build produced: utterances, totals per speaker, failures with reasons."""

    out_dir: str
    tracker: str
    utterances: list[UtteranceRecord] = field(default_factory=list)
    failures: list[dict] = field(default_factory=list)  # {"source": path, "reason": message}
    warnings: list[dict] = field(default_factory=list)  # {"source": path, "warning": message}
    frames_total: int = 0  # every frame read (before trimming), lost ones included
    frames_lost: int = 0  # no face / no markers / dropped short parts

    @property
    def frames_tracked(self) -> int:
        return self.frames_total - self.frames_lost

    @property
    def frames_written(self) -> int:
        """Rows of the corpus's FAP files: tracked and interpolated frames, minus those cut by
        trimming to the audio's length or by the A/V sync shift."""
        return sum(u.frames for u in self.utterances)

    @property
    def minutes(self) -> float:
        return sum(u.seconds for u in self.utterances) / 60.0

    @property
    def speakers(self) -> dict[str, float]:
        """Minutes per speaker."""
        out: dict[str, float] = {}
        for u in self.utterances:
            out[u.speaker] = out.get(u.speaker, 0.0) + u.seconds / 60.0
        return {k: round(v, 3) for k, v in sorted(out.items())}

    def to_dict(self) -> dict:
        return {
            "out_dir": self.out_dir,
            "tracker": self.tracker,
            "utterances": len(self.utterances),
            "minutes": round(self.minutes, 3),
            "speakers": self.speakers,
            "sources": dict(Counter(u.source for u in self.utterances)),
            "frames": self.frames_total,
            "frames_tracked": self.frames_tracked,
            "frames_lost": self.frames_lost,
            "frames_written": self.frames_written,
            "failures": self.failures,
            "warnings": self.warnings,
            "items": [asdict(u) for u in self.utterances],
        }

    def format(self) -> str:
        lines = [
            f"corpus {self.out_dir}: {len(self.utterances)} utterances, {self.minutes:.2f} min, "
            f"{len(self.speakers)} speakers (video tracker: {self.tracker})",
            (f"frames: {self.frames_total} read, {self.frames_tracked} tracked, {self.frames_lost} lost, "
             f"{self.frames_written} written"),
            "speakers (minutes): " + ", ".join(f"{k} {v:.2f}" for k, v in self.speakers.items()),
        ]
        shifted = [u for u in self.utterances if u.sync_shift_s]
        if shifted:
            lines.append(f"A/V sync: {len(shifted)} parts shifted: " + ", ".join(
                f"{u.name} {1000 * u.sync_shift_s:+.0f} ms" for u in shifted))
        kept = sorted({(u.name.split('.p')[0], u.av_lag_s) for u in self.utterances
                       if not u.sync_shift_s and u.av_lag_s})
        if kept:
            lines.append("A/V lag not confident enough to apply: " + ", ".join(
                f"{name} {1000 * lag:+.0f} ms" for name, lag in kept))
        for w in self.warnings:
            lines.append(f"warning: {w['source']}: {w['warning']}")
        for f in self.failures:
            lines.append(f"FAILED: {f['source']}: {f['reason']}")
        return "\n".join(lines)


# -- discovery and naming --------------------------------------------------------------------------

def discover(sources: Iterable[str | Path]) -> tuple[list[Path], list[dict]]:
    """Recordings under ``sources`` (files or folders, recursively), sorted; and missing sources."""
    found: list[Path] = []
    missing: list[dict] = []
    for source in sources:
        source = Path(source)
        if source.is_dir():
            candidates = sorted(p for p in source.rglob("*") if p.is_file())
        elif source.is_file():
            candidates = [source]
        else:
            missing.append({"source": str(source), "reason": "no such file or folder"})
            continue
        for path in candidates:
            suffix = path.suffix.lower()
            if suffix in VIDEO_SUFFIXES or suffix in EMA_SUFFIXES:
                found.append(path)
            elif source.is_file():
                missing.append({"source": str(path), "reason": f"unknown recording type {suffix or '(none)'}"})
    unique = sorted(dict.fromkeys(p.resolve() for p in found))
    return unique, missing


def dataset_of(path: Path) -> str:
    """The data set a file belongs to: its folder name (``grid``, ``styletalk``, ``haskins``, ...)."""
    return path.parent.name or "data"


def speaker_id(path: Path) -> str:
    """Speaker of a recording, from the naming of each data set.

    GRID: ``idN_...`` -> ``grid_sN``; any other GRID clip name carries no speaker id, so each
    clip is its own speaker (``grid_bbaf2n``) -- the 11 clips in ``../shared/data/av/grid`` show
    ten different people, and pooling them as one speaker mixed ten faces (docs/capture.md);
    styletalk: the file name up to the first ``_``
    (``Obama_clip1`` -> ``obama``, ``KristiNoem`` -> ``kristinoem``); VoxCeleb2 / LRS2: one
    speaker per file id (``voxceleb2_00002``); Haskins / MOCHA: the speaker code
    (``F01``, ``M01``, ``fsew0``); anything else: the folder name.
    """
    dataset = dataset_of(path).lower()
    stem = path.stem
    if dataset == "grid":
        match = re.match(r"id(\d+)_", stem)
        return f"grid_s{int(match.group(1))}" if match else f"grid_{stem}"
    if dataset == "styletalk":
        return stem.split("_")[0].lower()
    if dataset in ("voxceleb2", "lrs2", "lrs3", "voxceleb"):
        return f"{dataset}_{stem}"
    if dataset in ("haskins", "mocha") or path.suffix.lower() in EMA_SUFFIXES:
        return stem.split("_")[0]
    return dataset_of(path)


def _condition_value(key: str, value, where: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise InputError(f"{where}: {key} must be a non-empty string, got {value!r}")
    return value.strip()


def folder_metadata(folder: Path) -> dict[str, str]:
    """The conditions ``folder/metadata.json`` sets for the recordings in ``folder`` ({} without the file)."""
    path = Path(folder) / METADATA_FILE
    if not path.is_file():
        return {}
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise InputError(f"{path}: not a readable JSON file: {exc}") from None
    if not isinstance(data, dict):
        raise InputError(f"{path}: must be a JSON object with any of {', '.join(CONDITION_KEYS)}")
    unknown = sorted(set(data) - set(CONDITION_KEYS))
    if unknown:
        raise InputError(f"{path}: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(CONDITION_KEYS)}")
    return {key: _condition_value(key, value, str(path)) for key, value in data.items()}


def utterance_name(path: Path) -> str:
    return f"{dataset_of(path)}_{path.stem}"


# -- per-recording processing ----------------------------------------------------------------------

@dataclass
class Tracked:
    """A recording reduced to what the corpus stores: FAPs at ``fps`` and its audio."""

    faps: np.ndarray  # (n_frames, k) FAPU, NaN in long gaps
    fap_ids: tuple[int, ...]
    fps: float
    audio: np.ndarray
    sr: int
    fapu: Fapu
    fapu_unit: str  # "px" or "mm"
    neutral: int
    frames_read: int
    frames_lost: int
    meta: dict = field(default_factory=dict)


def load_landmarks(path: Path, cache: Path | None = None):
    """The MediaPipe worker's landmarks of ``path``; with ``cache``, kept in ``cache/NAME.npz``
    (reused while the source's size and mtime are unchanged)."""
    from .mediapipe_tracker import LandmarkTrack, run_worker

    stat = path.stat()
    key = np.array([stat.st_size, int(stat.st_mtime)], dtype=np.int64)
    cached = None if cache is None else Path(cache) / f"{utterance_name(path)}.npz"
    if cached is not None and cached.is_file():
        with np.load(cached) as data:
            if "source_key" in data and np.array_equal(data["source_key"], key):
                return LandmarkTrack(data["landmarks"].astype(np.float64), data["times"].astype(np.float64),
                                     float(data["fps"]), int(data["width"]), int(data["height"]))
    track = run_worker(path)
    if cached is not None:
        cached.parent.mkdir(parents=True, exist_ok=True)
        np.savez(cached, landmarks=track.landmarks.astype(np.float32), times=track.times, fps=track.fps,
                 width=track.width, height=track.height, source_key=key)
    return track


@dataclass
class Frontal:
    """Phase 1 of a MediaPipe video: frontalised landmarks and the audio, waiting for the
    speaker's neutral face (phase 2 needs all of the speaker's clips)."""

    path: Path
    front: object  # mediapipe_tracker.FrontalTrack
    audio: np.ndarray
    sr: int
    fps: float


def _frontal_video(path: Path, max_gap_s: float, cache: Path | None) -> Frontal:
    from .mediapipe_tracker import frontalise_track
    from .reader import align_audio, probe, read_audio

    info = probe(path)  # InputError: unreadable / no video stream
    if not info.has_audio:
        raise InputError(f"{path} has no audio track")
    y, sr, audio_start = read_audio(path)
    raw = load_landmarks(path, cache)
    front = frontalise_track(raw, max_gap_s=max_gap_s)
    video_start = float(raw.times[0]) if len(raw.times) else 0.0
    return Frontal(path, front, align_audio(y, sr, audio_start, video_start), sr, raw.fps or info.fps)


def check_neutral_index(path: Path, index: int, n_frames: int) -> None:
    """An explicit neutral frame index must fall inside the recording's frames."""
    if not 0 <= index < n_frames:
        raise InputError(f"{path.name}: neutral frame {index} is outside the recording's frames 0..{n_frames - 1}")


def _shared_neutral(clips: Sequence[Frontal], neutral, scope: str) -> tuple[int, int] | None:
    """(clip, frame) of the neutral face all of a speaker's clips share, or None when each clip
    uses its own (scope "clip", or an explicit frame index)."""
    from .mediapipe_tracker import speaker_neutral

    if scope != "speaker" or isinstance(neutral, int):
        return None
    return speaker_neutral([clip.front.aligned for clip in clips], neutral)


def _own_neutral(clip: Frontal, neutral) -> int:
    """Frame of a clip's own neutral face; an explicit index is checked against the clip's frames."""
    from .mediapipe_tracker import choose_neutral

    if isinstance(neutral, int):
        check_neutral_index(clip.path, neutral, clip.front.frames)
    return choose_neutral(clip.front.aligned, neutral)


def _mediapipe_tracked(clip: Frontal, reference: Frontal, frame: int, fap_ids: Sequence[int] | None,
                       scope: str) -> Tracked:
    """Phase 2: FAPs of one clip against the neutral face at ``frame`` of ``reference`` (the
    clip itself, or the speaker's clip holding the shared neutral)."""
    from .mediapipe_tracker import MARKERLESS_FAPS, faps_against, neutral_of

    ids = tuple(fap_ids or MARKERLESS_FAPS)
    points, fapu = neutral_of(reference.front.aligned[frame])
    faps = faps_against(clip.front.aligned, points, fapu, ids)
    meta = {"long_gaps": clip.front.long_gaps, "neutral_scope": scope,
            "neutral_clip": utterance_name(reference.path),
            "frontal_residual_cm": round(float(np.nanmedian(clip.front.residual)), 3)}
    return Tracked(faps, ids, clip.fps, clip.audio, clip.sr, fapu, "cm", frame,
                   clip.front.frames, clip.front.frames_lost, meta)


def _track_marker_video(path: Path, fap_ids: Sequence[int] | None, neutral, max_gap_s: float) -> Tracked:
    from .reader import align_audio, probe, read_audio

    info = probe(path)  # InputError: unreadable / no video stream
    if not info.has_audio:
        raise InputError(f"{path} has no audio track")
    y, sr, audio_start = read_audio(path)
    out, video_start = _track_markers(path, tuple(fap_ids or MARKER_FAPS), neutral, max_gap_s, y, sr)
    out.audio = align_audio(y, sr, audio_start, video_start)
    return out


def _track_markers(path: Path, fap_ids: tuple[int, ...], neutral, max_gap_s: float, y: np.ndarray, sr: int):
    from .markers import MARKER_POINTS, marker_fapu, track_markers
    from .mediapipe_tracker import fill_short_gaps
    from .reader import iter_frames, probe

    info = probe(path)
    times: list[float] = []

    def frames():
        for t, image in iter_frames(path, gray=True):
            times.append(t)
            yield image

    tracks = track_markers(frames())
    stacked = np.stack([tracks[p] for p in MARKER_POINTS], axis=1)  # (n, 4, 2)
    lost = ~np.all(np.isfinite(stacked), axis=(1, 2))
    if lost.all():
        raise InputError(f"{path}: no frame shows four markers")
    filled, long_gaps = fill_short_gaps(stacked, info.fps, max_gap_s)
    tracks = {p: filled[:, j] for j, p in enumerate(MARKER_POINTS)}
    index = _marker_neutral(path, tracks, neutral)
    fapu = marker_fapu(tracks, index)
    faps = fap_values(tracks, fapu, fap_ids, neutral=index, y_down=True)
    out = Tracked(faps, fap_ids, info.fps, y, sr, fapu, "px", index, len(lost), int(lost.sum()),
                  {"long_gaps": long_gaps, "mns0": "0.6 x MW0 (no nose marker)"})
    return out, (times[0] if times else 0.0)


def _marker_neutral(path: Path, tracks: dict[str, np.ndarray], neutral) -> int:
    """Neutral frame of marker tracks (y down): the first frame with all four markers, the one
    with the smallest 8.1-8.2 gap, or an explicit index checked against the clip's frames."""
    found = np.flatnonzero(np.all(np.isfinite(np.stack(list(tracks.values()), axis=1)), axis=(1, 2)))
    if neutral == "first":
        return int(found[0])
    if neutral == "most-closed":
        gap = tracks["8.2"][:, 1] - tracks["8.1"][:, 1]
        return int(found[np.argmin(gap[found])])
    check_neutral_index(path, int(neutral), len(tracks["8.1"]))
    return int(neutral)


def _ema_neutral(path: Path, tracks: dict[str, np.ndarray], neutral) -> int:
    """Neutral frame of EMA coil tracks (y up): the first frame, the one with the smallest
    8.1-8.2 gap, or an explicit index checked against the recording's frames."""
    if neutral == "first":
        return 0
    if neutral == "most-closed":
        return int(np.nanargmin(tracks["8.1"][:, 1] - tracks["8.2"][:, 1]))
    check_neutral_index(path, int(neutral), len(tracks["8.1"]))
    return int(neutral)


def _track_ema(path: Path, fap_ids: Sequence[int] | None, neutral) -> Tracked:
    from .ema import EMA_FAPU, ema_faps, read_haskins, read_mocha

    rec = read_haskins(path) if path.suffix.lower() == ".mat" else read_mocha(path)
    index = _ema_neutral(path, rec.tracks, neutral)
    faps = ema_faps(rec, neutral=index)
    ids = rec.fap_ids
    if fap_ids is not None:
        keep = [i for i in fap_ids if i in ids]
        if not keep:
            raise InputError(f"{path}: the coils support FAPs {list(ids)}, none of the requested {list(fap_ids)}")
        faps, ids = faps[:, [ids.index(i) for i in keep]], tuple(keep)
    return Tracked(faps, ids, rec.rate, rec.audio, rec.sr, EMA_FAPU, "mm", index, rec.n_frames, 0,
                   {**rec.meta, "fapu_note": "nominal MNS0 30 mm, MW0 50 mm (no nostril coil)"})


def _segments(valid: np.ndarray) -> list[tuple[int, int]]:
    edges = np.diff(np.concatenate([[0], valid.astype(np.int8), [0]]))
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))


def _write_recording(path: Path, tracked: Tracked, out_dir: Path, summary: CorpusSummary, *,
                     source: str, length_tolerance_s: float, min_segment_s: float, sync: str = "off",
                     conditions: dict[str, str] | None = None) -> None:
    name, speaker = utterance_name(path), speaker_id(path)
    conditions = {"language": "en", "style": "speaking", **(conditions or {}), **folder_metadata(path.parent)}
    warnings: list[str] = []
    fps, sr = tracked.fps, tracked.sr
    video_s, audio_s = len(tracked.faps) / fps, len(tracked.audio) / sr
    if abs(video_s - audio_s) > length_tolerance_s:
        warnings.append(f"audio lasts {audio_s:.3f} s, {'video' if source == 'video' else 'EMA'} "
                        f"{video_s:.3f} s: trimmed to the shorter")
    n_frames = min(len(tracked.faps), int(round(audio_s * fps)))
    faps = tracked.faps[:n_frames]
    audio = tracked.audio[: min(len(tracked.audio), int(round(n_frames / fps * sr)))]
    lag, shift, offset = None, 0.0, 0
    if source == "video" and n_frames > 0:
        from .sync import clip_lag, shift_track

        lag = clip_lag(faps, tracked.fap_ids, fps, audio, sr)
        if sync == "auto" and lag is not None and lag.is_confident():
            shift = lag.lag_s
            faps, offset, stop = shift_track(faps, fps, shift)
            audio = audio[int(round(offset / fps * sr)): int(round(stop / fps * sr))]
            n_frames = len(faps)
    lost = tracked.frames_lost
    for start, stop in tracked.meta.get("long_gaps", []):
        warnings.append(f"face lost for {(stop - start) / fps:.2f} s (frames {start}-{stop - 1}): not interpolated")
    parts = _segments(np.all(np.isfinite(faps), axis=1))
    kept = [(a, b) for a, b in parts if (b - a) / fps >= min_segment_s]
    dropped = sum(b - a for a, b in parts if (a, b) not in kept)
    if dropped:
        warnings.append(f"{dropped} tracked frames in parts shorter than {min_segment_s} s dropped")
        lost += dropped
    summary.frames_total += tracked.frames_read
    summary.frames_lost += lost
    if not kept:
        if tracked.frames_lost == 0 and n_frames / fps < min_segment_s:
            raise InputError(f"recording lasts {n_frames / fps:.2f} s, shorter than the minimum {min_segment_s} s")
        raise InputError(f"no tracked stretch of at least {min_segment_s} s "
                         f"({tracked.frames_lost} of {tracked.frames_read} frames lost)")
    whole = len(kept) == 1 and kept[0] == (0, n_frames)
    for k, (a, b) in enumerate(kept, start=1):
        part_name = name if whole else f"{name}.p{k}"
        seg_faps = faps[a:b]
        seg_audio = audio[int(round(a / fps * sr)): int(round(b / fps * sr))]
        meta = {
            "speaker": speaker,
            "language": conditions["language"],
            "style": conditions["style"],
            **({"sex": conditions["sex"]} if "sex" in conditions else {}),
            "source": str(path),
            "dataset": dataset_of(path),
            "tracker": source if source != "video" else summary.tracker,
            "fps": fps,
            "fap_ids": list(tracked.fap_ids),
            "fapu": {"mns0": tracked.fapu.mns0, "mw0": tracked.fapu.mw0, "unit": tracked.fapu_unit},
            "neutral_frame": tracked.neutral,
            "frames": int(b - a),
            "frames_lost": int(lost if whole else 0),
            "start_s": (a + offset) / fps,
            "av_lag_s": None if lag is None else round(lag.lag_s, 3),
            "av_r": None if lag is None else round(lag.r, 3),
            "av_r_zero": None if lag is None else round(lag.r_zero, 3),
            "sync": sync if source == "video" else "off (EMA is recorded in sync)",
            "sync_shift_s": round(shift, 3),
            "warnings": warnings,
        }
        meta.update({k2: v for k2, v in tracked.meta.items() if k2 not in ("long_gaps",) and k2 not in meta})
        save_wav(out_dir / f"{part_name}.wav", seg_audio, sr)
        write_fap_csv(out_dir / f"{part_name}.fap.csv", seg_faps, tracked.fap_ids, fps)
        (out_dir / f"{part_name}.json").write_text(json.dumps(meta, indent=1) + "\n", encoding="utf-8")
        summary.utterances.append(UtteranceRecord(part_name, dataset_of(path), speaker, len(seg_audio) / sr,
                                                  int(b - a), meta["frames_lost"], fps, warnings,
                                                  meta["av_lag_s"], meta["sync_shift_s"]))
    for w in warnings:
        summary.warnings.append({"source": str(path), "warning": w})


def build_corpus(
    sources: Sequence[str | Path],
    out_dir: str | Path,
    *,
    tracker: str = "mediapipe",
    fap_ids: Sequence[int] | None = None,
    neutral: str | int = "first",
    max_gap_s: float = 0.2,
    min_segment_s: float = 0.5,
    length_tolerance_s: float = 0.1,
    sync: str = "auto",
    neutral_scope: str = "speaker",
    landmark_cache: str | Path | None = None,
    language: str = "en",
    style: str = "speaking",
    sex: str | None = None,
    log: Log | None = None,
) -> CorpusSummary:
    """Turn recordings into a corpus folder (see the module note); returns and writes the summary.

    tracker : "mediapipe" (markerless; needs .venv-capture) or "markers" (the paper's markers).
    fap_ids : FAPs to emit; default: all the tracker supports (MediaPipe 51 52 59 60 53 54 3 4 5,
        markers 51 52 59 60 53 54; EMA what its coils support).
    neutral : "first" (paper; the default on every path), "most-closed", or a frame index (a
        clip with fewer frames fails with a message naming it; the other clips are still built).
    sync : "auto" -- estimate each video's lip/audio lag and delay its FAP track by it when the
        estimate is confident (``mouthpiece.video.sync``); "off" -- keep the recorded timing.
        EMA is recorded in sync and never shifted.
    neutral_scope : "speaker" -- MediaPipe clips of one speaker share the neutral face and FAPU
        (chosen over all their clips, in the canonical frame); "clip" -- each clip its own.
        An explicit frame index always applies per clip.
    landmark_cache : folder keeping the MediaPipe landmarks per video (``NAME.npz``), so that
        rebuilding with other options does not track again.
    language, style, sex : written to every ``NAME.json`` (sex only when given), except where a
        ``metadata.json`` in a recording's folder says otherwise; a bad ``metadata.json`` fails the
        recordings of its folder, with the reason.
    """
    if tracker not in ("mediapipe", "markers"):
        raise InputError(f"tracker must be 'mediapipe' or 'markers', got {tracker!r}")
    if not (neutral in ("first", "most-closed") or (isinstance(neutral, int) and neutral >= 0)):
        raise InputError(f"neutral must be 'first', 'most-closed' or a frame index >= 0, got {neutral!r}")
    if sync not in ("auto", "off"):
        raise InputError(f"sync must be 'auto' or 'off', got {sync!r}")
    if neutral_scope not in ("speaker", "clip"):
        raise InputError(f"neutral_scope must be 'speaker' or 'clip', got {neutral_scope!r}")
    conditions = {key: _condition_value(key, value, "corpus build")
                  for key, value in (("language", language), ("style", style), ("sex", sex)) if value is not None}
    if fap_ids is not None:
        from ..faps import fap as _check_fap

        for i in fap_ids:
            _check_fap(i)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    log = log or (lambda message: None)
    paths, missing = discover(sources)
    summary = CorpusSummary(out_dir=str(out_dir), tracker=tracker, failures=list(missing))
    if not paths and not missing:
        summary.failures.append({"source": ", ".join(map(str, sources)), "reason": "no recordings found"})
    names = Counter(utterance_name(p) for p in paths)
    write = dict(length_tolerance_s=length_tolerance_s, min_segment_s=min_segment_s, sync=sync, conditions=conditions)

    def failed(i: int, path: Path, exc: Exception) -> None:
        reason = str(exc) if isinstance(exc, MouthpieceError) else f"{type(exc).__name__}: {exc}"
        summary.failures.append({"source": str(path), "reason": reason})
        log(f"[{i}/{len(paths)}] {path.name}: FAILED: {reason}")

    pending: dict[str, list[Frontal]] = {}  # MediaPipe videos per speaker, for phase 2
    for i, path in enumerate(paths, start=1):
        started = time.perf_counter()
        suffix = path.suffix.lower()
        if names[utterance_name(path)] > 1:
            summary.failures.append({"source": str(path), "reason": f"utterance name {utterance_name(path)} is not unique"})
            continue
        try:
            what = "ok"
            if suffix in EMA_SUFFIXES:
                tracked = _track_ema(path, fap_ids, neutral)
                _write_recording(path, tracked, out_dir, summary, source="haskins" if suffix == ".mat" else "mocha",
                                 **write)
            elif tracker == "markers":
                _write_recording(path, _track_marker_video(path, fap_ids, neutral, max_gap_s), out_dir, summary,
                                 source="video", **write)
            else:
                frontal = _frontal_video(path, max_gap_s, landmark_cache)
                pending.setdefault(speaker_id(path), []).append(frontal)
                what = "tracked and frontalised"
        except Exception as exc:  # noqa: BLE001 - one bad file must not stop the corpus
            failed(i, path, exc)
            continue
        log(f"[{i}/{len(paths)}] {path.name}: {what} ({time.perf_counter() - started:.1f} s)")
    for clips in pending.values():
        try:
            shared = _shared_neutral(clips, neutral, neutral_scope)
        except Exception as exc:  # noqa: BLE001 - the speaker's clips fail, the rest is still built
            for clip in clips:
                failed(paths.index(clip.path) + 1, clip.path, exc)
            continue
        for c, clip in enumerate(clips):
            try:
                reference, frame = shared if shared is not None else (c, _own_neutral(clip, neutral))
                tracked = _mediapipe_tracked(clip, clips[reference], frame, fap_ids,
                                             "clip" if shared is None else "speaker")
                _write_recording(clip.path, tracked, out_dir, summary, source="video", **write)
            except Exception as exc:  # noqa: BLE001 - one bad clip must not stop the corpus
                failed(paths.index(clip.path) + 1, clip.path, exc)
    (out_dir / "corpus.json").write_text(json.dumps(summary.to_dict(), indent=1) + "\n", encoding="utf-8")
    return summary


# -- command line ------------------------------------------------------------------------------------

def _neutral_arg(text: str) -> str | int:
    if text in ("first", "most-closed"):
        return text
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"neutral must be 'first', 'most-closed' or a frame index, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"neutral frame index must be >= 0, got {value}")
    return value


def _faps_arg(text: str) -> list[int]:
    try:
        return [int(t) for t in text.replace(" ", "").split(",") if t]
    except ValueError:
        raise argparse.ArgumentTypeError(f"FAP ids must be comma-separated integers, got {text!r}") from None


def add_corpus_parser(subparsers) -> argparse.ArgumentParser:
    """Add ``corpus build SRC... -o CORPUS_DIR [--tracker ...]`` to a CLI's subparsers."""
    corpus = subparsers.add_parser("corpus", help="build a training corpus from recordings")
    actions = corpus.add_subparsers(dest="corpus_command", required=True)
    p = actions.add_parser(
        "build", help="videos (.mpg/.mp4...) and EMA (.mat/.ema) -> NAME.wav + NAME.fap.csv + NAME.json",
        description="Build a corpus folder from recordings. Each NAME.json records the recording's language, style "
                    "and sex (what `mouthpiece experiment` compares): --language/--style/--sex for the whole build, "
                    f"overridden for the recordings of one folder by a {METADATA_FILE} in that folder, e.g. "
                    '{"language": "zh", "sex": "f", "style": "singing"} (any of the three keys).')
    p.add_argument("sources", nargs="+", help="files or folders (searched recursively)")
    p.add_argument("-o", "--output", required=True, help="corpus folder to write")
    p.add_argument("--tracker", choices=["mediapipe", "markers"], default="mediapipe",
                   help="mediapipe: markerless (needs `make -f mk/capture.mk capture-env`); markers: the paper's")
    p.add_argument("--faps", type=_faps_arg, default=None, help="FAP ids to emit, e.g. 51,52,59,60 (default: all available)")
    p.add_argument("--neutral", type=_neutral_arg, default="first", help="first (paper), most-closed, or a frame index")
    p.add_argument("--max-gap", type=float, default=0.2, help="interpolate face losses up to this many seconds")
    p.add_argument("--min-segment", type=float, default=0.5, help="drop tracked parts shorter than this (s)")
    p.add_argument("--length-tolerance", type=float, default=0.1,
                   help="report audio/video length differences above this (s); both are trimmed to the shorter")
    p.add_argument("--sync", choices=["auto", "off"], default="auto",
                   help="auto: delay each video's FAP track by its measured lip/audio lag when confident")
    p.add_argument("--neutral-scope", choices=["speaker", "clip"], default="speaker",
                   help="speaker: one neutral face and FAPU per speaker over all their clips (MediaPipe)")
    p.add_argument("--landmark-cache", default=None,
                   help="folder to keep MediaPipe landmarks in (NAME.npz) so rebuilds skip the tracking")
    p.add_argument("--language", default="en",
                   help="language of the recordings, e.g. en, zh (default en); a folder's metadata.json overrides it")
    p.add_argument("--style", default="speaking",
                   help="speaking style, e.g. speaking, singing (default speaking); metadata.json overrides it")
    p.add_argument("--sex", default=None,
                   help="the speakers' sex, e.g. f, m (default: not recorded); metadata.json overrides it")
    p.set_defaults(func=cmd_corpus_build)
    return p


def cmd_corpus_build(args: argparse.Namespace) -> int:
    """Handler of ``mouthpiece corpus build``: 0 when at least one utterance was built."""
    summary = build_corpus(
        args.sources, args.output, tracker=args.tracker, fap_ids=args.faps, neutral=args.neutral,
        max_gap_s=args.max_gap, min_segment_s=args.min_segment, length_tolerance_s=args.length_tolerance,
        sync=args.sync, neutral_scope=args.neutral_scope, landmark_cache=args.landmark_cache,
        language=args.language, style=args.style, sex=args.sex, log=lambda m: print(m, file=sys.stderr),
    )
    print(summary.format())
    print(f"summary written to {Path(args.output) / 'corpus.json'}")
    return 0 if summary.utterances else 1
