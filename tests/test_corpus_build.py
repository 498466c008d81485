"""Corpus building: rendered marker videos with audio, bad input, real clips with MediaPipe, EMA."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from mouthpiece.corpus import list_corpus, load_observations
from mouthpiece.errors import InputError
from mouthpiece.faps import read_fap_csv
from mouthpiece.features import FeatureConfig, load_audio
from mouthpiece.video.corpus import add_corpus_parser, build_corpus, speaker_id
from mouthpiece.video.mediapipe_tracker import capture_available

from test_video_markers import FPS, H, W, lip_motion, render

SR = 16000


def write_av(path: Path, frames: list[np.ndarray], audio: np.ndarray | None, sr: int = SR) -> None:
    """An .avi with MPEG-4 video and (optionally) 16-bit PCM mono audio, written with PyAV."""
    import av

    with av.open(str(path), "w") as container:
        video = container.add_stream("mpeg4", rate=FPS)
        video.width, video.height, video.pix_fmt = W, H, "yuv420p"
        video.bit_rate = 4_000_000
        sound = container.add_stream("pcm_s16le", rate=sr, layout="mono") if audio is not None else None
        for image in frames:
            frame = av.VideoFrame.from_ndarray(np.repeat(image[:, :, None], 3, axis=2), format="bgr24")
            for packet in video.encode(frame):
                container.mux(packet)
        for packet in video.encode():
            container.mux(packet)
        if sound is not None:
            pcm = (np.clip(audio, -1, 1) * 32767).astype(np.int16)
            for start in range(0, len(pcm), 1024):
                chunk = av.AudioFrame.from_ndarray(pcm[None, start:start + 1024], format="s16", layout="mono")
                chunk.sample_rate = sr
                chunk.pts = start
                for packet in sound.encode(chunk):
                    container.mux(packet)
            for packet in sound.encode():
                container.mux(packet)


def marker_clip(rng: np.random.Generator, n: int, *, hide: slice | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    truth = lip_motion(n, rng)
    frames = [render(truth[k] if hide is None or not (hide.start <= k < hide.stop) else truth[k][:2], rng)
              for k in range(n)]
    t = np.arange(int(n / FPS * SR)) / SR
    audio = 0.3 * np.sin(2 * np.pi * 220 * t) * (0.5 + 0.5 * np.sin(2 * np.pi * 1.7 * t))
    return frames, audio


def test_marker_corpus_with_bad_input(tmp_path: Path, rng: np.random.Generator) -> None:
    src = tmp_path / "src" / "lab"
    src.mkdir(parents=True)
    frames, audio = marker_clip(rng, 75)
    write_av(src / "good.avi", frames, audio)
    write_av(src / "short_audio.avi", frames, audio[: int(2.0 * SR)])  # 3 s of video, 2 s of audio
    write_av(src / "silent_film.avi", frames, None)  # no audio track
    (src / "corrupt.mp4").write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(rng.integers(0, 256, 4000, dtype=np.uint8)))
    lost_frames, lost_audio = marker_clip(rng, 100, hide=slice(40, 60))  # markers hidden 0.8 s
    write_av(src / "lost.avi", lost_frames, lost_audio)
    out = tmp_path / "corpus"
    summary = build_corpus([src, tmp_path / "nowhere"], out, tracker="markers", sync="off")

    failures = {Path(f["source"]).name: f["reason"] for f in summary.failures}
    assert set(failures) == {"silent_film.avi", "corrupt.mp4", "nowhere"}, failures
    assert "has no audio track" in failures["silent_film.avi"]
    assert "cannot read video file" in failures["corrupt.mp4"]
    assert failures["nowhere"] == "no such file or folder"
    names = sorted(u.name for u in summary.utterances)
    assert names == ["lab_good", "lab_lost.p1", "lab_lost.p2", "lab_short_audio"]
    warnings = " | ".join(w["warning"] for w in summary.warnings)
    assert "audio lasts 2.000 s, video 3.000 s: trimmed to the shorter" in warnings
    assert "face lost for 0.80 s (frames 40-59)" in warnings
    assert summary.frames_lost == 20 and summary.frames_total == 75 + 75 + 100

    meta = json.loads((out / "lab_good.json").read_text())
    assert meta["speaker"] == "lab" and meta["language"] == "en" and meta["style"] == "speaking"
    assert meta["fps"] == FPS and meta["frames"] == 75 and meta["frames_lost"] == 0
    assert meta["fapu"]["mw0"] == pytest.approx(60.0, abs=1.5)
    times, values, ids = read_fap_csv(out / "lab_good.fap.csv")
    assert ids == [51, 52, 59, 60, 53, 54] and len(times) == 75 and np.allclose(np.diff(times), 1 / FPS)
    y, sr = load_audio(out / "lab_short_audio.wav")
    assert sr == SR and len(y) == 2 * SR
    assert len(read_fap_csv(out / "lab_short_audio.fap.csv")[0]) == 50
    # the trainer's corpus reader accepts every utterance
    for utterance in list_corpus(out):
        obs = load_observations(utterance, FeatureConfig.paper(), [51, 52, 59, 60])
        assert len(obs) > 50 and np.all(np.isfinite(obs.joint))
    saved = json.loads((out / "corpus.json").read_text())
    assert saved["utterances"] == 4 and len(saved["failures"]) == 3 and saved["frames_lost"] == 20


def test_cli_parser_and_handler(tmp_path: Path, rng: np.random.Generator, capsys) -> None:
    frames, audio = marker_clip(rng, 30)
    (tmp_path / "s").mkdir()
    write_av(tmp_path / "s" / "a.avi", frames, audio)
    parser = argparse.ArgumentParser(prog="mouthpiece")
    sub = parser.add_subparsers(dest="command", required=True)
    add_corpus_parser(sub)
    args = parser.parse_args(["corpus", "build", str(tmp_path / "s"), "-o", str(tmp_path / "c"),
                              "--tracker", "markers", "--faps", "51,52", "--neutral", "most-closed"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "1 utterances" in out and "corpus.json" in out
    assert read_fap_csv(tmp_path / "c" / "s_a.fap.csv")[2] == [51, 52]
    with pytest.raises(SystemExit):
        parser.parse_args(["corpus", "build", "x", "-o", "y", "--neutral", "middle"])
    with pytest.raises(InputError, match="tracker must be"):
        build_corpus([tmp_path], tmp_path / "d", tracker="dlib")


def test_speaker_ids_follow_the_data_naming() -> None:
    # the GRID clips show different people; only ``idN_`` names carry the speaker
    assert speaker_id(Path("/d/av/grid/bbaf2n.mpg")) == "grid_bbaf2n"
    assert speaker_id(Path("/d/av/grid/id2_vcd_swwp2s.mpg")) == "grid_s2"
    assert speaker_id(Path("/d/av/styletalk/Obama_clip2.mp4")) == "obama"
    assert speaker_id(Path("/d/av/styletalk/KristiNoem.mp4")) == "kristinoem"
    assert speaker_id(Path("/d/av/voxceleb2/00010.mp4")) == "voxceleb2_00010"
    assert speaker_id(Path("/d/av/lrs2/00010.mp4")) == "lrs2_00010"
    assert speaker_id(Path("/d/ema/haskins/M01_B01_S01_R01_N.mat")) == "M01"
    assert speaker_id(Path("/d/ema/mocha/fsew0_001.ema")) == "fsew0"


def test_ema_corpus(shared_data: Path, tmp_path: Path) -> None:
    summary = build_corpus([shared_data / "ema"], tmp_path / "ema")
    assert not summary.failures
    assert sorted(summary.speakers) == ["F01", "M01", "fsew0"]
    ids = {u.name: read_fap_csv(tmp_path / "ema" / f"{u.name}.fap.csv")[2] for u in summary.utterances}
    assert ids["haskins_F01_B01_S01_R01_N"] == [51, 52, 60, 53] and ids["mocha_fsew0_001"] == [51, 52]
    assert any("trimmed to the shorter" in w["warning"] for w in summary.warnings)  # MOCHA audio outlasts the coils


CAPTURE_OK, CAPTURE_WHY = capture_available()


@pytest.mark.skipif(not CAPTURE_OK, reason=CAPTURE_WHY)
def test_mediapipe_corpus_on_real_clips_with_bad_input(shared_data: Path, tmp_path: Path, rng: np.random.Generator) -> None:
    import av

    src = tmp_path / "bad"
    src.mkdir()
    (src / "corrupt.mpg").write_bytes(bytes(rng.integers(0, 256, 5000, dtype=np.uint8)))
    # a real clip's pictures without its sound
    with av.open(str(shared_data / "av" / "lrs2" / "00002.mp4")) as inp, av.open(str(src / "mute.mp4"), "w") as out:
        vin = inp.streams.video[0]
        vout = out.add_stream("mpeg4", rate=25)
        vout.width, vout.height, vout.pix_fmt = vin.codec_context.width, vin.codec_context.height, "yuv420p"
        for frame in inp.decode(vin):
            for packet in vout.encode(frame.reformat(format="yuv420p")):
                out.mux(packet)
        for packet in vout.encode():
            out.mux(packet)
    # a picture with no face
    write_av(src / "noface.avi", [np.full((H, W), 40, np.uint8)] * 30, np.zeros(int(1.2 * SR)))
    sources = [shared_data / "av" / "grid" / "bbaf2n.mpg", shared_data / "av" / "lrs2" / "00001.mp4", src]
    summary = build_corpus(sources, tmp_path / "corpus")
    failures = {Path(f["source"]).name: f["reason"] for f in summary.failures}
    assert set(failures) == {"corrupt.mpg", "mute.mp4", "noface.avi"}, failures
    assert "has no audio track" in failures["mute.mp4"]
    assert "no face found in any of the 30 frames" in failures["noface.avi"]
    assert sorted(u.name for u in summary.utterances) == ["grid_bbaf2n", "lrs2_00001"]
    meta = json.loads((tmp_path / "corpus" / "grid_bbaf2n.json").read_text())
    assert meta["frames_lost"] == 0 and meta["fps"] == 25.0 and meta["fapu"]["unit"] == "cm"
    assert 0.0 <= meta["av_lag_s"] <= 0.12 or meta["av_lag_s"] == pytest.approx(-0.04), meta["av_lag_s"]
    _, values, ids = read_fap_csv(tmp_path / "corpus" / "grid_bbaf2n.fap.csv")
    assert ids[:4] == [51, 52, 59, 60] and np.ptp(values[:, 1]) > 100  # the lower lip really moves
    for utterance in list_corpus(tmp_path / "corpus"):
        load_observations(utterance, FeatureConfig.paper(), [51, 52, 59, 60])


@pytest.mark.skipif(not CAPTURE_OK, reason=CAPTURE_WHY)
def test_mediapipe_corpus_on_two_grid_clips_with_sync_and_cache(shared_data: Path, tmp_path: Path) -> None:
    grid = shared_data / "av" / "grid"
    sources = [grid / "lwbsza.mpg", grid / "sbwe5n.mpg"]
    summary = build_corpus(sources, tmp_path / "corpus", neutral="most-closed", landmark_cache=tmp_path / "lm")
    assert not summary.failures and sorted(u.name for u in summary.utterances) == ["grid_lwbsza", "grid_sbwe5n"]
    assert sorted(summary.speakers) == ["grid_lwbsza", "grid_sbwe5n"]
    assert sorted(p.name for p in (tmp_path / "lm").iterdir()) == ["grid_lwbsza.npz", "grid_sbwe5n.npz"]
    for name in ("grid_lwbsza", "grid_sbwe5n"):
        meta = json.loads((tmp_path / "corpus" / f"{name}.json").read_text())
        assert meta["neutral_clip"] == name and meta["neutral_scope"] == "speaker"  # one clip per speaker
        assert meta["fapu"]["unit"] == "cm" and 2.0 < meta["fapu"]["mns0"] < 4.0  # canonical face: cm
        assert meta["sync"] == "auto" and abs(meta["av_lag_s"]) <= 0.2 and meta["frontal_residual_cm"] < 0.6
        _, values, ids = read_fap_csv(tmp_path / "corpus" / f"{name}.fap.csv")
        assert np.ptp(values[:, ids.index(52)]) > 100 and np.all(np.isfinite(values))
    # a rebuild from the cache gives the same tracks without tracking again
    again = build_corpus(sources, tmp_path / "again", neutral="most-closed", sync="off", landmark_cache=tmp_path / "lm")
    assert len(again.utterances) == 2 and all(u.sync_shift_s == 0.0 for u in again.utterances)
    a = read_fap_csv(tmp_path / "again" / "grid_lwbsza.fap.csv")[1]
    b = read_fap_csv(tmp_path / "corpus" / "grid_lwbsza.fap.csv")[1]
    if not summary.utterances[0].sync_shift_s:
        np.testing.assert_allclose(a, b)
