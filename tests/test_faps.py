"""The FAP table, FAPU, the paper's Table 2, frame-rate resampling and FAP file formats."""

from __future__ import annotations

import numpy as np
import pytest

from mouthpiece.errors import InputError
from mouthpiece.faps import (
    FAP_TABLE,
    PAPER_FAPS,
    Fapu,
    fap,
    fap_values,
    read_fap_csv,
    read_fap_file,
    resample_track,
    track_rate,
    write_fap_csv,
    write_fap_file,
)


def test_table_covers_paper_and_richer_faps():
    for i in (3, 4, 5, 51, 52, 53, 54, 55, 56, 57, 58, 59, 60):
        assert i in FAP_TABLE
    assert fap(51).feature_point == "8.1" and fap(51).positive == "down" and fap(51).unit == "MNS"
    assert fap(52).feature_point == "8.2" and fap(52).positive == "up"
    assert fap(59).feature_point == "8.4" and fap(60).feature_point == "8.3"  # paper Table 1
    assert fap(53).unit == "MW"
    with pytest.raises(InputError, match="FAP 99 is not supported"):
        fap(99)


def test_fapu_from_neutral_face():
    fapu = Fapu.from_neutral(corner_left=(130.0, 200.0), corner_right=(70.0, 202.0), nose_y=161.0)
    assert fapu.mw0 == pytest.approx(np.hypot(60, 2))
    assert fapu.mns0 == pytest.approx(40.0)
    assert fapu.mns == pytest.approx(40 / 1024)
    with pytest.raises(InputError, match="mns0 must be a positive"):
        Fapu(0.0, 1.0)


def paper_tracks(rng, n=30):
    base = {"8.1": (100.0, 180.0), "8.2": (100.0, 220.0), "8.3": (130.0, 200.0), "8.4": (70.0, 200.0)}
    return {p: np.array(xy) + rng.normal(0, 2, (n, 2)) for p, xy in base.items()}


def test_fap_values_follow_paper_table_2(rng):
    tracks = paper_tracks(rng)
    fapu = Fapu(mns0=40.0, mw0=60.0)
    values = fap_values(tracks, fapu, PAPER_FAPS)
    mns = 40.0 / 1024
    y = {p: tracks[p][:, 1] for p in tracks}
    np.testing.assert_allclose(values[:, 0], (y["8.1"] - y["8.1"][0]) / mns)
    np.testing.assert_allclose(values[:, 1], (y["8.2"][0] - y["8.2"]) / mns)
    np.testing.assert_allclose(values[:, 2], (y["8.4"][0] - y["8.4"]) / mns)
    np.testing.assert_allclose(values[:, 3], (y["8.3"][0] - y["8.3"]) / mns)
    assert np.all(values[0] == 0)


def test_neutral_frame_choice_and_y_up(rng):
    tracks = paper_tracks(rng)
    fapu = Fapu(mns0=40.0, mw0=60.0)
    at5 = fap_values(tracks, fapu, neutral=5)
    assert np.all(at5[5] == 0)
    flipped = {p: t * np.array([1.0, -1.0]) for p, t in tracks.items()}
    np.testing.assert_allclose(fap_values(flipped, fapu, y_down=False), fap_values(tracks, fapu))
    explicit = fap_values(tracks, fapu, neutral={p: t[5] for p, t in tracks.items()})
    np.testing.assert_allclose(explicit, at5)


def test_horizontal_faps_use_mouth_width(rng):
    tracks = paper_tracks(rng)
    values = fap_values(tracks, Fapu(40.0, 60.0), (53, 54))
    mw = 60.0 / 1024
    np.testing.assert_allclose(values[:, 0], (tracks["8.3"][:, 0] - tracks["8.3"][0, 0]) / mw)  # left = +x
    np.testing.assert_allclose(values[:, 1], (tracks["8.4"][0, 0] - tracks["8.4"][:, 0]) / mw)


def test_fap_values_errors(rng):
    tracks = paper_tracks(rng)
    del tracks["8.3"]
    with pytest.raises(InputError, match=r"missing for \['8.3'\]"):
        fap_values(tracks, Fapu(1.0, 1.0))
    with pytest.raises(InputError, match="neutral frame 99"):
        fap_values(paper_tracks(rng), Fapu(1.0, 1.0), neutral=99)


@pytest.mark.parametrize("fps", [15, 25, 30])
def test_video_tracks_resample_to_the_audio_rate(fps):
    seconds = 2.0
    t_video = np.arange(int(seconds * fps)) / fps
    track = np.sin(2 * np.pi * 1.5 * t_video)[:, None]
    up = resample_track(track, fps, 100.0)
    assert len(up) == int(seconds * 100)  # the same duration
    t_audio = np.arange(len(up)) / 100.0
    inside = t_audio <= t_video[-1]
    up, t_audio = up[inside], t_audio[inside]
    # 1.5 Hz at 15 fps is 10 frames a period: interpolation error at the peaks is ~(2 pi f / fps)^2 / 8.
    np.testing.assert_allclose(up[:, 0], np.sin(2 * np.pi * 1.5 * t_audio), atol=0.06)


def test_downsampling_low_passes_first():
    t = np.arange(400) / 100.0
    fast = np.sin(2 * np.pi * 20.0 * t)[:, None]  # above the 12.5 Hz Nyquist of 25 fps
    down = resample_track(fast, 100.0, 25.0)
    assert np.abs(down).max() < 0.2


def test_gaps_are_interpolated():
    track = np.array([[0.0], [np.nan], [2.0], [3.0]])
    np.testing.assert_allclose(resample_track(track, 25, 25), [[0.0], [1.0], [2.0], [3.0]])
    with pytest.raises(InputError, match="no finite value"):
        resample_track(np.full((3, 1), np.nan), 25, 25)


def test_csv_round_trip(tmp_path, rng):
    values = rng.normal(0, 100, (50, 4)).round(3)
    path = tmp_path / "a.fap.csv"
    write_fap_csv(path, values, PAPER_FAPS, 25.0)
    assert path.read_text().splitlines()[0] == "time_s,fap51,fap52,fap59,fap60"
    times, back, ids = read_fap_csv(path)
    assert ids == list(PAPER_FAPS)
    assert track_rate(times) == pytest.approx(25.0)
    np.testing.assert_allclose(back, values, rtol=1e-5)


@pytest.mark.parametrize(
    "text, message",
    [
        ("t,fap51\n0,1\n", "header must start with 'time_s'"),
        ("time_s,fap51,lips\n0,1,2\n", "every column after time_s"),
        ("time_s,fap99\n0,1\n", "FAP 99 is not supported"),
        ("time_s,fap51\n0,nan\n", "NaN or infinite"),
        ("time_s,fap51\n0,1,2\n", "columns"),
    ],
)
def test_csv_errors(tmp_path, text, message):
    path = tmp_path / "bad.fap.csv"
    path.write_text(text)
    with pytest.raises(InputError, match=message):
        read_fap_csv(path)


def test_mpeg4_fap_file(tmp_path, rng):
    values = rng.normal(0, 100, (10, 4))
    path = tmp_path / "a.fap"
    write_fap_file(path, values, [52, 51, 60, 59], 25.0, name="demo")
    lines = path.read_text().splitlines()
    assert lines[0] == "2.1 demo 25 10"
    mask = lines[1].split()
    assert len(mask) == 68 and [i + 1 for i, m in enumerate(mask) if m == "1"] == [51, 52, 59, 60]
    assert lines[2].split()[0] == "0"
    back, ids, fps = read_fap_file(path)
    assert ids == [51, 52, 59, 60] and fps == 25.0
    np.testing.assert_allclose(back, np.rint(values[:, [1, 0, 3, 2]]))
