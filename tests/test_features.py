"""The librosa reference features: configuration, shapes, the absolute dB floor, resampling, errors."""

from __future__ import annotations

import librosa
import numpy as np
import pytest

from mouthpiece.errors import AudioError, InputError
from mouthpiece.features import FeatureConfig, load_audio, mfcc, n_frames, save_wav


def tone(seconds: float = 1.0, sr: int = 16000, freq: float = 440.0, amp: float = 0.3) -> np.ndarray:
    t = np.arange(int(seconds * sr)) / sr
    return (amp * np.sin(2 * np.pi * freq * t)).astype(np.float32)


def test_paper_preset_is_log_energy_plus_three_cepstra():
    config = FeatureConfig.paper()
    assert config.n_features == 4
    assert config.feature_names() == ["log_energy", "c1", "c2", "c3"]
    assert config.frame_rate == 100.0


def test_rich_preset_has_deltas():
    config = FeatureConfig.rich()
    assert config.n_features == 26
    assert config.feature_names()[13] == "d1_log_energy"


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"deltas": 3}, "deltas must be 0, 1 or 2, got 3"),
        ({"hop_length": 0}, "hop_length"),
        ({"win_length": 1024}, "win_length"),
        ({"n_cepstra": 40}, "n_cepstra"),
        ({"energy": "loud"}, "energy must be"),
        ({"delta_width": 4}, "delta_width must be odd"),
        ({"energy": "none", "n_cepstra": 0}, "no features"),
        ({"fmax": 9000.0}, "fmax"),
    ],
)
def test_bad_config_is_refused_with_the_value(kwargs, message):
    with pytest.raises(InputError, match=message):
        FeatureConfig(**kwargs)


def test_config_round_trips_through_a_dict():
    config = FeatureConfig.rich()
    assert FeatureConfig.from_dict(config.to_dict()) == config
    with pytest.raises(InputError, match="unknown FeatureConfig fields"):
        FeatureConfig.from_dict({**config.to_dict(), "colour": "red"})


def test_cepstra_equal_librosa_mfcc_with_an_absolute_floor(rng):
    y = (0.1 * rng.standard_normal(16000)).astype(np.float32)
    config = FeatureConfig(n_cepstra=12, energy="c0")
    ours = mfcc(y, 16000, config)
    mel = librosa.feature.melspectrogram(
        y=y.astype(np.float64), sr=16000, n_fft=512, hop_length=160, win_length=400, n_mels=40, pad_mode="constant"
    )
    ref = librosa.feature.mfcc(S=librosa.power_to_db(mel, ref=1.0, amin=1e-10, top_db=None), n_mfcc=13).T
    assert ours.shape == (n_frames(16000, config), 13)
    np.testing.assert_allclose(ours, ref, atol=2e-3)


def test_log_energy_is_the_frame_energy_in_db():
    y = tone(amp=0.5)
    feats = mfcc(y, 16000, FeatureConfig.paper())
    # A steady sine of amplitude a under the Hann window w: energy = sum(w^2) a^2 / 2.
    window = librosa.filters.get_window("hann", 400, fftbins=True)
    expected = 10 * np.log10(np.sum(window**2) * 0.5**2 / 2)
    np.testing.assert_allclose(feats[20:-20, 0], expected, atol=0.05)


def test_floor_is_absolute_so_a_loud_burst_does_not_change_quiet_frames():
    quiet = tone(amp=1e-3)
    loud = np.concatenate([quiet, tone(amp=0.9, freq=1000.0)])
    config = FeatureConfig.paper()
    a = mfcc(quiet, 16000, config)
    b = mfcc(loud, 16000, config)
    np.testing.assert_allclose(b[: len(a) - 3], a[:-3], atol=1e-4)


def test_silence_sits_on_the_floor():
    feats = mfcc(np.zeros(8000, np.float32), 16000, FeatureConfig.paper())
    assert np.all(np.isfinite(feats))
    np.testing.assert_allclose(feats[:, 0], -100.0)


def test_any_input_rate_is_resampled_to_the_model_rate():
    config = FeatureConfig.paper()
    a = mfcc(tone(sr=16000), 16000, config)
    y44 = tone(sr=44100)
    b = mfcc(y44, 44100, config)
    assert abs(len(a) - len(b)) <= 1
    np.testing.assert_allclose(b[5:90, 0], a[5:90, 0], atol=0.2)


def test_int16_and_stereo_input(rng):
    y = (0.1 * rng.standard_normal(16000)).astype(np.float32)
    pcm = (y * 32767).astype(np.int16)
    stereo = np.stack([y, y], axis=1)
    config = FeatureConfig.paper()
    np.testing.assert_allclose(mfcc(pcm, 16000, config), mfcc(y, 16000, config), atol=2e-2)
    np.testing.assert_allclose(mfcc(stereo, 16000, config), mfcc(y, 16000, config), atol=1e-5)


@pytest.mark.parametrize(
    "samples, message",
    [
        (np.zeros(0, np.float32), "empty"),
        (np.array([0.0, np.nan, 0.1], np.float32), "non-finite"),
        (np.zeros(10, np.float32), "too short"),
        (np.zeros((2, 2, 2), np.float32), "1-D"),
        (np.array(["a", "b"]), "dtype"),
    ],
)
def test_bad_audio_is_refused(samples, message):
    with pytest.raises(AudioError, match=message):
        mfcc(samples, 16000, FeatureConfig.paper())


def test_load_audio_reports_bad_files(tmp_path):
    with pytest.raises(AudioError, match="not found"):
        load_audio(tmp_path / "nope.wav")
    garbage = tmp_path / "garbage.wav"
    garbage.write_bytes(b"RIFF this is not audio at all")
    with pytest.raises(AudioError, match="cannot read"):
        load_audio(garbage)
    empty = tmp_path / "empty.wav"
    save_wav(empty, np.zeros(0, np.int16), 16000)
    with pytest.raises(AudioError, match="empty"):
        load_audio(empty)


def test_real_speech(shared_data):
    y, sr = load_audio(shared_data / "speech" / "english" / "arctic_a0007.wav")
    feats = mfcc(y, sr, FeatureConfig.rich())
    assert feats.shape == (n_frames(len(y), FeatureConfig.rich()), 26)
    assert np.all(np.isfinite(feats))
    # Speech has much more energy than its pauses.
    assert np.percentile(feats[:, 0], 95) - np.percentile(feats[:, 0], 5) > 30
