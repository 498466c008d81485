"""Reading a video's frames and its audio track with PyAV (which ships its own ffmpeg).

GRID's ``.mpg`` files are MPEG-1 video + MP2 audio (44.1 kHz stereo); the other corpora are mp4
(H.264 / MPEG-4 part 2 + AAC at 16 kHz).  Frames come out as BGR ``uint8`` arrays (OpenCV's
order) with their presentation time in seconds; audio as float32 mono at the stream's native
rate, with the time (s) of its first sample, so that callers can align it to the frames.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import AudioError, InputError


@dataclass(frozen=True)
class VideoInfo:
    """What a container holds, read from its headers (no decoding)."""

    path: Path
    fps: float
    width: int
    height: int
    n_frames: int | None  # from the header; None when the container does not say
    duration_s: float | None
    video_codec: str
    audio_codec: str | None  # None: no audio track
    audio_rate: int | None
    audio_channels: int | None

    @property
    def has_audio(self) -> bool:
        return self.audio_codec is not None


def _open(path: str | Path):
    import av

    path = Path(path)
    if not path.is_file():
        raise InputError(f"video file not found: {path}")
    try:
        return av.open(str(path))
    except (av.error.FFmpegError, OSError, ValueError) as exc:
        raise InputError(f"cannot read video file {path}: {exc}") from exc


def _video_stream(container, path: Path):
    streams = [s for s in container.streams if s.type == "video"]
    if not streams:
        kinds = sorted({s.type for s in container.streams}) or ["none"]
        raise InputError(f"{path} has no video stream (streams: {', '.join(kinds)})")
    return streams[0]


def _audio_stream(container, path: Path):
    streams = [s for s in container.streams if s.type == "audio"]
    if not streams:
        raise AudioError(f"{path} has no audio track")
    return streams[0]


def _fps(stream, path: Path) -> float:
    rate = stream.average_rate or stream.guessed_rate or stream.base_rate
    if not rate or float(rate) <= 0:
        raise InputError(f"{path}: video stream has no frame rate")
    return float(rate)


def probe(path: str | Path) -> VideoInfo:
    """Header information of a video file; InputError for unreadable files or no video stream."""
    path = Path(path)
    with _open(path) as container:
        video = _video_stream(container, path)
        audio = next((s for s in container.streams if s.type == "audio"), None)
        duration = None
        if video.duration is not None and video.time_base is not None:
            duration = float(video.duration * video.time_base)
        elif container.duration is not None:
            duration = container.duration / 1e6
        return VideoInfo(
            path=path,
            fps=_fps(video, path),
            width=int(video.codec_context.width),
            height=int(video.codec_context.height),
            n_frames=int(video.frames) or None,
            duration_s=duration,
            video_codec=video.codec_context.name,
            audio_codec=audio.codec_context.name if audio is not None else None,
            audio_rate=int(audio.rate) if audio is not None else None,
            audio_channels=int(audio.channels) if audio is not None else None,
        )


def iter_frames(path: str | Path, *, gray: bool = False) -> Iterator[tuple[float, np.ndarray]]:
    """Decode frames one at a time -> ``(time_s, image)``; BGR (H, W, 3) or gray (H, W) uint8.

    Raises InputError when the file is unreadable, has no video stream, or decoding fails.
    """
    import av

    path = Path(path)
    with _open(path) as container:
        stream = _video_stream(container, path)
        stream.thread_type = "AUTO"
        fmt = "gray" if gray else "bgr24"
        fps = _fps(stream, path)
        k = 0
        try:
            for frame in container.decode(stream):
                t = float(frame.time) if frame.time is not None else k / fps
                yield t, frame.to_ndarray(format=fmt)
                k += 1
        except av.error.FFmpegError as exc:
            raise InputError(f"{path}: video decoding failed after {k} frames: {exc}") from exc
        if k == 0:
            raise InputError(f"{path}: the video stream has no decodable frame")


def read_frames(path: str | Path, *, gray: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """All frames -> ``(frames (n, H, W[, 3]) uint8, times (n,) s)``."""
    times, frames = [], []
    for t, image in iter_frames(path, gray=gray):
        times.append(t)
        frames.append(image)
    return np.stack(frames), np.asarray(times)


def read_audio(path: str | Path) -> tuple[np.ndarray, int, float]:
    """The audio track -> ``(float32 mono samples, sample rate, start time s)``.

    Multi-channel audio is averaged to mono; the rate is the stream's own (no resampling).
    Raises InputError for an unreadable file, AudioError for no audio track, a track that
    fails to decode, or one with no samples.
    """
    import av

    path = Path(path)
    with _open(path) as container:
        stream = _audio_stream(container, path)
        rate = int(stream.rate)
        if rate <= 0:
            raise AudioError(f"{path}: audio track has sample rate {rate}")
        chunks: list[np.ndarray] = []
        start: float | None = None
        try:
            for frame in container.decode(stream):
                if start is None and frame.time is not None:
                    start = float(frame.time)
                data = frame.to_ndarray()
                if frame.format.is_planar:  # (channels, samples)
                    data = data.T
                else:  # packed: (1, samples * channels)
                    data = data.reshape(-1, len(frame.layout.channels))
                if data.dtype == np.int16:
                    data = data.astype(np.float32) / 32768.0
                elif data.dtype == np.int32:
                    data = data.astype(np.float32) / 2147483648.0
                elif data.dtype == np.uint8:
                    data = (data.astype(np.float32) - 128.0) / 128.0
                chunks.append(data.astype(np.float32, copy=False).mean(axis=1))
        except av.error.FFmpegError as exc:
            raise AudioError(f"{path}: audio decoding failed: {exc}") from exc
    if not chunks or sum(len(c) for c in chunks) == 0:
        raise AudioError(f"{path}: the audio track has no samples")
    y = np.concatenate(chunks)
    if not np.all(np.isfinite(y)):
        raise AudioError(f"{path}: audio contains {int(np.sum(~np.isfinite(y)))} non-finite samples")
    return y, rate, start or 0.0


def align_audio(y: np.ndarray, sr: int, audio_start: float, video_start: float) -> np.ndarray:
    """Shift audio so that its sample 0 is at the first video frame's time.

    Audio that starts before the video is cut; audio that starts after it is padded with
    leading zeros (silence).
    """
    shift = int(round((video_start - audio_start) * sr))
    if shift > 0:
        return y[shift:]
    if shift < 0:
        return np.concatenate([np.zeros(-shift, dtype=y.dtype), y])
    return y
