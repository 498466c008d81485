"""Corpus building: rendered marker videos with audio, bad input, real clips with MediaPipe, EMA."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from mouthpiece.cli import build_parser, main
from mouthpiece.corpus import list_corpus, load_observations
from mouthpiece.errors import InputError
from mouthpiece.faps import read_fap_csv
from mouthpiece.features import FeatureConfig, load_audio
from mouthpiece.video.corpus import add_corpus_parser, build_corpus, speaker_id
from mouthpiece.video.ema import read_haskins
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


def marker_recording(rng: np.random.Generator, n: int, *,
                     hide: slice | None = None) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """Frames of four rendered markers, a tone as the audio, and the markers' true centres (n, 4, 2)."""
    truth = lip_motion(n, rng)
    frames = [render(truth[k] if hide is None or not (hide.start <= k < hide.stop) else truth[k][:2], rng)
              for k in range(n)]
    t = np.arange(int(n / FPS * SR)) / SR
    audio = 0.3 * np.sin(2 * np.pi * 220 * t) * (0.5 + 0.5 * np.sin(2 * np.pi * 1.7 * t))
    return frames, audio, truth


def marker_clip(rng: np.random.Generator, n: int, *, hide: slice | None = None) -> tuple[list[np.ndarray], np.ndarray]:
    frames, audio, _ = marker_recording(rng, n, hide=hide)
    return frames, audio


def video_frames(path: Path) -> int:
    """Frames of a video as PyAV decodes them (independent of the corpus code)."""
    import av

    with av.open(str(path)) as container:
        return sum(1 for _ in container.decode(video=0))


def wav_seconds(path: Path) -> float:
    y, sr = load_audio(path)
    return len(y) / sr


def fap_columns(path: Path, *fap_ids: int) -> np.ndarray:
    """The columns of ``fap_ids`` of a written FAP file, (n, len(fap_ids))."""
    _, values, ids = read_fap_csv(path)
    return values[:, [ids.index(i) for i in fap_ids]]


def closing_beyond_neutral(path: Path) -> np.ndarray:
    """FAP 51 + FAP 52 per frame: the outer-lip gap's shrinking beyond the neutral's, in MNS
    (both FAPs positive = lips towards each other), so <= 0 everywhere iff the neutral is the
    most closed frame."""
    return fap_columns(path, 51, 52).sum(axis=1)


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
    # the summary's figures, recomputed from the sources and the files written
    seconds = sum(wav_seconds(w) for w in out.glob("*.wav"))
    assert seconds == pytest.approx(3.0 + 2.0 + 1.6 + 1.6, abs=0.01)
    assert saved["minutes"] == pytest.approx(seconds / 60, abs=5e-4)
    assert saved["speakers"] == {"lab": pytest.approx(seconds / 60, abs=5e-4)}
    read = {name: video_frames(src / name) for name in ("good.avi", "short_audio.avi", "lost.avi")}
    assert saved["frames"] == sum(read.values())
    p1, p2 = (json.loads((out / f"lab_lost.p{k}.json").read_text()) for k in (1, 2))
    between_parts = round(p2["start_s"] * FPS) - round(p1["start_s"] * FPS) - p1["frames"]
    assert saved["frames_lost"] == between_parts
    assert saved["frames_tracked"] == sum(read.values()) - between_parts
    rows = sum(len(read_fap_csv(csv)[0]) for csv in out.glob("*.fap.csv"))
    cut_to_audio = read["short_audio.avi"] - round(wav_seconds(out / "lab_short_audio.wav") * FPS)
    assert saved["frames_written"] == rows == saved["frames_tracked"] - cut_to_audio
    assert f"{saved['frames_tracked']} tracked, 20 lost, {rows} written" in summary.format()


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


@pytest.fixture(scope="module")
def marker_lab(tmp_path_factory) -> tuple[Path, np.ndarray]:
    """``lab/short.avi`` (30 frames) and ``lab/long.avi`` (75 frames, true centres returned)."""
    rng = np.random.default_rng(20062)
    lab = tmp_path_factory.mktemp("markers") / "lab"
    lab.mkdir()
    frames, audio, _ = marker_recording(rng, 30)
    write_av(lab / "short.avi", frames, audio)
    frames, audio, truth = marker_recording(rng, 75)
    write_av(lab / "long.avi", frames, audio)
    return lab, truth


def test_marker_neutral_is_the_first_frame_by_default(marker_lab, tmp_path: Path) -> None:
    lab, _ = marker_lab
    build_corpus([lab / "long.avi"], tmp_path, tracker="markers", sync="off")
    assert json.loads((tmp_path / "lab_long.json").read_text())["neutral_frame"] == 0
    faps = read_fap_csv(tmp_path / "lab_long.fap.csv")[1]
    assert np.all(faps[0] == 0.0) and np.abs(faps[1:]).max(axis=1).min() > 0


def test_marker_neutral_chosen_frame_and_most_closed(marker_lab, tmp_path: Path) -> None:
    lab, truth = marker_lab
    build_corpus([lab / "long.avi"], tmp_path / "chosen", tracker="markers", sync="off", neutral=7)
    assert json.loads((tmp_path / "chosen" / "lab_long.json").read_text())["neutral_frame"] == 7
    faps = read_fap_csv(tmp_path / "chosen" / "lab_long.fap.csv")[1]
    assert np.all(faps[7] == 0.0) and not np.all(faps[0] == 0.0)
    build_corpus([lab / "long.avi"], tmp_path / "closed", tracker="markers", sync="off", neutral="most-closed")
    k = json.loads((tmp_path / "closed" / "lab_long.json").read_text())["neutral_frame"]
    assert np.all(closing_beyond_neutral(tmp_path / "closed" / "lab_long.fap.csv") <= 1e-3)
    true_gap = truth[:, 1, 1] - truth[:, 0, 1]  # 8.2 y - 8.1 y, y down
    assert true_gap[k] < true_gap.min() + 0.1 < np.median(true_gap)  # tracked within 0.1 px of the truth


def test_marker_neutral_index_outside_one_clip_fails_only_that_clip(marker_lab, tmp_path: Path) -> None:
    lab, _ = marker_lab
    summary = build_corpus([lab], tmp_path, tracker="markers", sync="off", neutral=50)
    assert summary.failures == [{"source": str((lab / "short.avi").resolve()),
                                 "reason": "short.avi: neutral frame 50 is outside the recording's frames 0..29"}]
    assert [u.name for u in summary.utterances] == ["lab_long"]
    assert np.all(read_fap_csv(tmp_path / "lab_long.fap.csv")[1][50] == 0.0)
    saved = json.loads((tmp_path / "corpus.json").read_text())
    assert saved["utterances"] == 1 and saved["failures"] == summary.failures


def test_corpus_build_command_through_main(marker_lab, tmp_path: Path, capsys) -> None:
    lab, _ = marker_lab
    out = tmp_path / "corpus"
    assert main(["corpus", "build", str(lab), "-o", str(out), "--tracker", "markers", "--sync", "off"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "corpus.json", "lab_long.fap.csv", "lab_long.json", "lab_long.wav",
        "lab_short.fap.csv", "lab_short.json", "lab_short.wav"]
    assert json.loads((out / "corpus.json").read_text())["utterances"] == 2
    assert len(read_fap_csv(out / "lab_short.fap.csv")[0]) == 30
    printed = capsys.readouterr()
    assert "2 utterances" in printed.out and f"summary written to {out / 'corpus.json'}" in printed.out
    assert "long.avi: ok" in printed.err and "short.avi: ok" in printed.err
    # nothing built: exit status 1, the summary still written with the reason
    assert main(["corpus", "build", str(tmp_path / "nowhere"), "-o", str(tmp_path / "empty")]) == 1
    assert json.loads((tmp_path / "empty" / "corpus.json").read_text())["failures"] == [
        {"source": str(tmp_path / "nowhere"), "reason": "no such file or folder"}]
    # a bad option value: a one-line error, exit status 2
    assert main(["corpus", "build", str(lab), "-o", str(out), "--faps", "51,99"]) == 2
    assert capsys.readouterr().err.startswith("mouthpiece corpus: error:")


def test_language_style_and_sex_are_inputs_of_the_build(marker_lab, tmp_path: Path, capsys) -> None:
    """Flags set them for the build, a folder's metadata.json overrides them for its recordings, and the
    corpus reader and `mouthpiece experiment`'s grouping see the values."""
    import shutil

    from mouthpiece.eval.experiments import by_meta

    lab, _ = marker_lab
    src = tmp_path / "src"
    for folder, clip in (("lab", "long.avi"), ("zh", "short.avi")):
        (src / folder).mkdir(parents=True)
        shutil.copy(lab / clip, src / folder / clip)
    (src / "zh" / "metadata.json").write_text(json.dumps({"language": "zh", "sex": "f"}))
    out = tmp_path / "corpus"
    assert main(["corpus", "build", str(src), "-o", str(out), "--tracker", "markers", "--sync", "off",
                 "--language", "fr", "--style", "singing", "--sex", "m"]) == 0
    meta = {name: json.loads((out / f"{name}.json").read_text()) for name in ("lab_long", "zh_short")}
    assert [meta["lab_long"][k] for k in ("language", "style", "sex")] == ["fr", "singing", "m"]
    assert [meta["zh_short"][k] for k in ("language", "style", "sex")] == ["zh", "singing", "f"]
    observations = [load_observations(u, FeatureConfig.paper(), [51, 52]) for u in list_corpus(out)]
    assert {k: sorted(o.name for o in v) for k, v in by_meta(observations, "language").items()} == {
        "fr": ["lab_long"], "zh": ["zh_short"]}
    assert sorted(by_meta(observations, "sex")) == ["f", "m"]
    # without any input: the old defaults, and no sex key at all
    build_corpus([src / "lab"], tmp_path / "plain", tracker="markers", sync="off")
    plain = json.loads((tmp_path / "plain" / "lab_long.json").read_text())
    assert plain["language"] == "en" and plain["style"] == "speaking" and "sex" not in plain
    # a bad metadata.json fails its folder's recordings with the reason, the others are still built
    (src / "zh" / "metadata.json").write_text(json.dumps({"language": "zh", "accent": "north"}))
    summary = build_corpus([src], tmp_path / "bad", tracker="markers", sync="off")
    assert [u.name for u in summary.utterances] == ["lab_long"]
    assert summary.failures == [{"source": str((src / "zh" / "short.avi").resolve()),
                                 "reason": f"{(src / 'zh' / 'metadata.json').resolve()}: unknown key(s) accent; "
                                           "allowed: language, style, sex"}]
    capsys.readouterr()
    # an empty value on the command line: a one-line error, exit status 2
    assert main(["corpus", "build", str(src), "-o", str(tmp_path / "x"), "--language", " "]) == 2
    assert "language must be a non-empty string" in capsys.readouterr().err


def test_corpus_command_says_what_is_missing_when_it_cannot_load(monkeypatch, capsys) -> None:
    monkeypatch.setitem(sys.modules, "mouthpiece.video.corpus", None)  # as if the module could not be imported
    assert main(["corpus", "build", "src", "-o", "out"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("mouthpiece corpus: error: the corpus command cannot be loaded:")
    assert "mouthpiece.video.corpus" in err
    assert build_parser().parse_args(["export", "m", "-o", "x"]).command == "export"  # the others still work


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


HASKINS_F01 = Path("haskins") / "F01_B01_S01_R01_N.mat"


def test_ema_neutral_first_by_default_chosen_frame_and_most_closed(shared_data: Path, tmp_path: Path) -> None:
    source = shared_data / "ema" / HASKINS_F01
    written = {}
    for label, neutral in (("default", None), ("chosen", 100), ("closed", "most-closed")):
        options = {} if neutral is None else {"neutral": neutral}
        build_corpus([source], tmp_path / label, **options)
        meta = json.loads((tmp_path / label / "haskins_F01_B01_S01_R01_N.json").read_text())
        written[label] = meta["neutral_frame"], tmp_path / label / "haskins_F01_B01_S01_R01_N.fap.csv"
    frame, csv = written["default"]
    assert frame == 0 and np.all(read_fap_csv(csv)[1][0] == 0.0)
    frame, csv = written["chosen"]
    assert frame == 100 and np.all(read_fap_csv(csv)[1][100] == 0.0) and not np.all(read_fap_csv(csv)[1][0] == 0.0)
    frame, csv = written["closed"]
    coils = read_haskins(source).tracks
    assert frame == int(np.argmin(coils["8.1"][:, 1] - coils["8.2"][:, 1]))  # lips' vertical gap, y up
    assert np.all(closing_beyond_neutral(csv) <= 1e-3) and np.all(read_fap_csv(csv)[1][frame] == 0.0)


def test_ema_neutral_index_outside_one_recording_fails_only_that_one(shared_data: Path, tmp_path: Path) -> None:
    # F01 has 262 coil frames, M01 270, MOCHA fsew0_001 966
    summary = build_corpus([shared_data / "ema"], tmp_path, neutral=265)
    assert [(Path(f["source"]).name, f["reason"]) for f in summary.failures] == [
        ("F01_B01_S01_R01_N.mat", "F01_B01_S01_R01_N.mat: neutral frame 265 is outside the recording's frames 0..261")]
    assert sorted(u.name for u in summary.utterances) == ["haskins_M01_B01_S01_R01_N", "mocha_fsew0_001"]
    assert json.loads((tmp_path / "corpus.json").read_text())["failures"] == summary.failures


CAPTURE_OK, CAPTURE_WHY = capture_available()


@pytest.fixture(scope="module")
def landmark_cache(tmp_path_factory) -> Path:
    """One MediaPipe landmark cache for this module's tests: each clip is tracked once."""
    return tmp_path_factory.mktemp("landmarks")


def mouth_closure_ratio(landmarks: np.ndarray) -> np.ndarray:
    """Inner-lip gap |14 - 13| over mouth width |291 - 61| per frame, from raw 3-D landmarks (a
    ratio of 3-D distances: the same in the picture as after frontalisation)."""
    gap = np.linalg.norm(landmarks[:, 14] - landmarks[:, 13], axis=1)
    return gap / np.linalg.norm(landmarks[:, 291] - landmarks[:, 61], axis=1)


@pytest.mark.skipif(not CAPTURE_OK, reason=CAPTURE_WHY)
def test_mediapipe_neutral_first_by_default_chosen_frame_and_most_closed(shared_data: Path, tmp_path: Path,
                                                                         landmark_cache: Path) -> None:
    source = shared_data / "av" / "grid" / "lwbsza.mpg"
    metas, faps = {}, {}
    for label, neutral in (("default", None), ("chosen", 30), ("closed", "most-closed")):
        options = {} if neutral is None else {"neutral": neutral}
        summary = build_corpus([source], tmp_path / label, sync="off", landmark_cache=landmark_cache, **options)
        assert not summary.failures, summary.failures
        metas[label] = json.loads((tmp_path / label / "grid_lwbsza.json").read_text())
        faps[label] = read_fap_csv(tmp_path / label / "grid_lwbsza.fap.csv")[1]
    with np.load(landmark_cache / "grid_lwbsza.npz") as cached:
        raw = cached["landmarks"].astype(np.float64)
    assert np.all(np.isfinite(raw[0]))  # a face in the first frame: the paper's neutral
    assert metas["default"]["neutral_frame"] == 0 and metas["default"]["neutral_scope"] == "speaker"
    assert metas["default"]["neutral_clip"] == "grid_lwbsza" and np.all(faps["default"][0] == 0.0)
    assert metas["chosen"]["neutral_frame"] == 30 and metas["chosen"]["neutral_scope"] == "clip"
    assert np.all(faps["chosen"][30] == 0.0) and not np.all(faps["chosen"][0] == 0.0)
    closed = metas["closed"]["neutral_frame"]
    ratio = mouth_closure_ratio(raw)
    assert closed == int(np.argmin(ratio)) and ratio[closed] < 0.5 * np.median(ratio)
    assert np.all(faps["closed"][closed] == 0.0)


@pytest.mark.skipif(not CAPTURE_OK, reason=CAPTURE_WHY)
def test_mediapipe_neutral_index_outside_one_clip_fails_only_that_clip(shared_data: Path, tmp_path: Path,
                                                                        landmark_cache: Path) -> None:
    grid, lrs2 = shared_data / "av" / "grid" / "lwbsza.mpg", shared_data / "av" / "lrs2" / "00001.mp4"  # 75, 120 frames
    summary = build_corpus([grid, lrs2], tmp_path / "one", neutral=100, sync="off", landmark_cache=landmark_cache)
    assert [(Path(f["source"]).name, f["reason"]) for f in summary.failures] == [
        ("lwbsza.mpg", "lwbsza.mpg: neutral frame 100 is outside the recording's frames 0..74")]
    assert [u.name for u in summary.utterances] == ["lrs2_00001"]
    assert json.loads((tmp_path / "one" / "lrs2_00001.json").read_text())["neutral_frame"] == 100
    assert np.all(read_fap_csv(tmp_path / "one" / "lrs2_00001.fap.csv")[1][100] == 0.0)
    assert json.loads((tmp_path / "one" / "corpus.json").read_text())["failures"] == summary.failures
    # every clip too short: each listed, and the summary still written
    summary = build_corpus([grid, lrs2], tmp_path / "none", neutral=500, landmark_cache=landmark_cache)
    assert not summary.utterances
    assert [f["reason"] for f in summary.failures] == [
        "lwbsza.mpg: neutral frame 500 is outside the recording's frames 0..74",
        "00001.mp4: neutral frame 500 is outside the recording's frames 0..119"]
    assert len(json.loads((tmp_path / "none" / "corpus.json").read_text())["failures"]) == 2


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
