"""Video reader: real GRID (MPEG-1 + MP2 44.1 kHz stereo) and mp4 clips; clear errors for bad files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mouthpiece.errors import AudioError, InputError
from mouthpiece.video.reader import align_audio, probe, read_audio, read_frames


def test_grid_mpeg1_with_mp2_audio(shared_data: Path) -> None:
    clip = shared_data / "av" / "grid" / "bbaf2n.mpg"
    info = probe(clip)
    assert (info.fps, info.width, info.height, info.video_codec, info.audio_codec) == (25.0, 360, 288, "mpeg1video", "mp2")
    assert info.audio_rate == 44100 and info.audio_channels == 2
    frames, times = read_frames(clip)
    assert frames.shape == (75, 288, 360, 3) and frames.dtype == np.uint8
    assert np.allclose(np.diff(times), 0.04)
    y, sr, start = read_audio(clip)
    assert sr == 44100 and y.ndim == 1 and y.dtype == np.float32 and abs(len(y) / sr - 2.98) < 0.01
    assert 0.05 < np.abs(y).max() <= 1.0 and start == pytest.approx(0.0, abs=0.05)


def test_mp4_with_16k_audio(shared_data: Path) -> None:
    clip = shared_data / "av" / "lrs2" / "00002.mp4"
    y, sr, _ = read_audio(clip)
    frames, _ = read_frames(clip, gray=True)
    assert sr == 16000 and frames.shape == (35, 160, 160) and abs(len(y) / sr - 35 / 25) < 0.05


def test_missing_streams_are_clear_errors(tmp_path: Path) -> None:
    import av

    wav_only = tmp_path / "sound.mkv"
    with av.open(str(wav_only), "w") as container:
        stream = container.add_stream("pcm_s16le", rate=16000, layout="mono")
        frame = av.AudioFrame.from_ndarray(np.zeros((1, 1600), np.int16), format="s16", layout="mono")
        frame.sample_rate = 16000
        for packet in [*stream.encode(frame), *stream.encode()]:
            container.mux(packet)
    with pytest.raises(InputError, match="has no video stream"):
        probe(wav_only)
    with pytest.raises(InputError, match="has no video stream"):
        read_frames(wav_only)
    mute = tmp_path / "mute.avi"
    with av.open(str(mute), "w") as container:
        stream = container.add_stream("mpeg4", rate=25)
        stream.width, stream.height, stream.pix_fmt = 64, 48, "yuv420p"
        frame = av.VideoFrame.from_ndarray(np.zeros((48, 64, 3), np.uint8), format="bgr24")
        for packet in [*stream.encode(frame), *stream.encode()]:
            container.mux(packet)
    assert not probe(mute).has_audio
    with pytest.raises(AudioError, match="has no audio track"):
        read_audio(mute)


def test_align_audio_to_the_first_frame() -> None:
    y = np.arange(10, dtype=np.float32)
    assert align_audio(y, 10, 0.0, 0.2).tolist() == list(range(2, 10))  # audio began earlier: cut
    assert align_audio(y, 10, 0.3, 0.0)[:5].tolist() == [0, 0, 0, 0, 1]  # audio began later: pad
    assert len(align_audio(y, 10, 0.3, 0.0)) == 13
