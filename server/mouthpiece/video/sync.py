"""Audio/video sync: the lag between lip opening and audio log-energy, and shifting a track by it.

Web video (styletalk, VoxCeleb2) is often muxed with its sound 40-170 ms late or early; a
frame-wise audio->lips mapping trained on such clips learns blurred lips.  ``estimate_lag``
cross-correlates lip opening (``-(FAP 51 + FAP 52)``: upper lip up plus lower lip down) with the
audio log-energy, both at ``rate`` (100 frames/s; the FAP track is resampled with
``mouthpiece.faps.resample_track``), over lags
within +-``max_lag_s``.  Positive lag = the audio comes *later* than the lips.

Decision rule (``is_confident``): the lag is applied only when the correlation at the peak is at
least ``min_r`` (0.3), beats the correlation at lag 0 by at least ``min_margin`` (0.05), and the
peak is not at the edge of the search window (an edge peak means the true lag is outside it or
there is no peak).  Otherwise the clip is left as it is.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError
from ..faps import resample_track

SYNC_RATE = 100.0
MAX_LAG_S = 0.2
MIN_R = 0.3
MIN_MARGIN = 0.05


@dataclass(frozen=True)
class LagEstimate:
    lag_s: float  # positive: audio later than the lips
    r: float  # correlation at the lag
    r_zero: float  # correlation at lag 0
    at_edge: bool  # peak on the boundary of the search window

    def is_confident(self, min_r: float = MIN_R, min_margin: float = MIN_MARGIN) -> bool:
        return bool(self.r >= min_r and self.r - self.r_zero >= min_margin and not self.at_edge)

    def to_dict(self) -> dict:
        return {"lag_s": round(self.lag_s, 3), "r": round(self.r, 3), "r_zero": round(self.r_zero, 3),
                "at_edge": self.at_edge}


def log_energy(audio: np.ndarray, sr: int, rate: float = SYNC_RATE, win_s: float = 0.025) -> np.ndarray:
    """Log mean-square energy per frame, frames centred at ``k / rate`` (window ``win_s``)."""
    audio = np.asarray(audio, dtype=float)
    hop, win = sr / rate, max(1, int(round(win_s * sr)))
    n = int(len(audio) / hop)
    power = np.concatenate([[0.0], np.cumsum(audio**2)])
    centres = (np.arange(n) * hop).astype(int)
    lo = np.clip(centres - win // 2, 0, len(audio))
    hi = np.clip(centres + win - win // 2, 0, len(audio))
    mean = (power[hi] - power[lo]) / np.maximum(hi - lo, 1)
    return np.log(mean + 1e-10)


def lip_opening(faps: np.ndarray, fap_ids) -> np.ndarray | None:
    """``-(FAP 51 + FAP 52)`` per frame, or None without both FAPs."""
    ids = list(fap_ids)
    if 51 not in ids or 52 not in ids:
        return None
    return -(faps[:, ids.index(51)] + faps[:, ids.index(52)])


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    ok = np.isfinite(a) & np.isfinite(b)
    if ok.sum() < 10:
        return np.nan
    a, b = a[ok] - a[ok].mean(), b[ok] - b[ok].mean()
    den = np.sqrt((a * a).sum() * (b * b).sum())
    return float((a * b).sum() / den) if den > 0 else np.nan


def estimate_lag(opening: np.ndarray, energy: np.ndarray, rate: float = SYNC_RATE,
                 max_lag_s: float = MAX_LAG_S) -> LagEstimate | None:
    """The lag (s) maximising corr(opening[t], energy[t + lag]); both series at ``rate``."""
    opening, energy = np.asarray(opening, float), np.asarray(energy, float)
    if opening.ndim != 1 or energy.ndim != 1:
        raise InputError(f"opening and energy must be 1-D, got {opening.shape} and {energy.shape}")
    n = min(len(opening), len(energy))
    max_lag = int(round(max_lag_s * rate))
    if n < 2 * max_lag + 20:
        return None
    lags = np.arange(-max_lag, max_lag + 1)
    rs = np.array([_corr(opening[max(0, -k): n - max(0, k)], energy[max(0, k): n - max(0, -k)]) for k in lags])
    if not np.isfinite(rs).any():
        return None
    best = int(np.nanargmax(rs))
    return LagEstimate(float(lags[best] / rate), float(rs[best]), float(rs[max_lag]),
                       bool(best in (0, len(lags) - 1)))


def clip_lag(faps: np.ndarray, fap_ids, fps: float, audio: np.ndarray, sr: int,
             max_lag_s: float = MAX_LAG_S) -> LagEstimate | None:
    """``estimate_lag`` of one clip: its FAP track (at ``fps``) resampled to 100 fps, and its audio."""
    opening = lip_opening(faps, fap_ids)
    if opening is None:
        return None
    energy = log_energy(audio, sr)
    opening = resample_track(opening[:, None], fps, SYNC_RATE, len(energy))[:, 0]
    return estimate_lag(opening, energy, SYNC_RATE, max_lag_s)


def shift_track(values: np.ndarray, rate: float, lag_s: float) -> tuple[np.ndarray, int, int]:
    """Delay a track by ``lag_s``: ``out[k] = values(k / rate - lag_s)`` (linear interpolation).

    Returns ``(out[start:stop], start, stop)``: the frames ``start..stop-1`` (of the original
    timeline) where the shifted track is defined; the caller trims the audio to the same span.
    """
    values = np.asarray(values, dtype=float)
    n = len(values)
    times = np.arange(n) / rate
    source = times - lag_s
    valid = (source >= -1e-9) & (source <= times[-1] + 1e-9)
    if not valid.any():
        raise InputError(f"a lag of {lag_s} s leaves nothing of a {n}-frame track")
    start, stop = int(np.argmax(valid)), int(n - np.argmax(valid[::-1]))
    src = np.clip(source[start:stop], 0.0, times[-1])
    out = np.column_stack([np.interp(src, times, values[:, j]) for j in range(values.shape[1])])
    # NaN (long gaps) stays NaN around where it was
    nan = ~np.isfinite(values).all(axis=1)
    if nan.any():
        near = np.clip(np.round(src * rate).astype(int), 0, n - 1)
        out[nan[near]] = np.nan
    return out, start, stop
