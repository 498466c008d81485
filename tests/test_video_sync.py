"""A/V sync: the lag estimator recovers an injected lag, the decision rule, shifting a track."""

from __future__ import annotations

import numpy as np
import pytest

from mouthpiece.video.sync import clip_lag, estimate_lag, log_energy, shift_track

RATE = 100.0


def smooth_noise(rng: np.random.Generator, n: int, width: int = 8) -> np.ndarray:
    kernel = np.exp(-0.5 * (np.arange(-3 * width, 3 * width + 1) / width) ** 2)
    return np.convolve(rng.normal(size=n + len(kernel)), kernel, mode="same")[: n]


@pytest.mark.parametrize("lag_frames", [-15, -4, 0, 7, 17])
def test_estimator_recovers_an_injected_lag(rng: np.random.Generator, lag_frames: int) -> None:
    opening = smooth_noise(rng, 1200)
    energy = np.roll(opening, lag_frames) + 0.3 * rng.normal(size=1200)  # audio lag_frames later
    est = estimate_lag(opening, energy, RATE)
    assert est.lag_s == pytest.approx(lag_frames / RATE, abs=1e-9)
    assert est.r > 0.8 and est.is_confident() == (lag_frames != 0)  # lag 0 has no margin over itself


def test_no_relation_is_not_confident(rng: np.random.Generator) -> None:
    est = estimate_lag(smooth_noise(rng, 600), smooth_noise(rng, 600), RATE)
    assert not est.is_confident()


def test_clip_lag_on_a_synthetic_fap_track_and_audio(rng: np.random.Generator) -> None:
    """25 fps lips, 16 kHz audio whose loudness follows the opening 120 ms later."""
    fps, sr, seconds, lag = 25.0, 16000, 12.0, 0.12
    t = np.arange(int(seconds * fps)) / fps
    opening = np.clip(smooth_noise(rng, len(t), 2), 0, None)
    faps = np.column_stack([-0.3 * opening, -opening]) * 100  # FAP 51, 52: opening = -(51 + 52)
    ts = np.arange(int(seconds * sr)) / sr
    loud = np.interp(ts - lag, t, opening)
    audio = rng.normal(size=len(ts)) * (0.01 + loud)
    est = clip_lag(faps, [51, 52], fps, audio, sr)
    assert est.lag_s == pytest.approx(lag, abs=0.015) and est.is_confident()
    assert len(log_energy(audio, sr)) == int(seconds * 100)


def test_shift_track_delays_and_reports_the_span() -> None:
    values = np.arange(20.0)[:, None] * np.array([1.0, -2.0])
    out, start, stop = shift_track(values, 10.0, 0.3)  # 3 frames later
    assert (start, stop) == (3, 20)
    np.testing.assert_allclose(out, values[:17])
    out, start, stop = shift_track(values, 10.0, -0.25)  # earlier, fractional
    assert (start, stop) == (0, 17)
    np.testing.assert_allclose(out[:, 0], np.arange(17) + 2.5)
