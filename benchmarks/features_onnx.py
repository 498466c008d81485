"""Per-hop cost of streaming features vs recomputing librosa per hop; float64 vs float32 graph.

Usage:  .venv/bin/python benchmarks/features_onnx.py [--seconds 5] [--preset rich]

Prints, side by side, p50/p99 of the time to process one hop (160 samples = 10 ms of audio):
  * StreamingFeatures, onnx backend (onnxruntime, 1 thread, float64 frames graph)
  * StreamingFeatures, numpy backend
  * librosa reference (`mouthpiece.features.mfcc`) recomputed on the whole buffer so far, per hop
  * librosa recomputed on the last 1 s only, per hop (a cheaper, approximate peer)
and the offline graph's accuracy/speed in float64 and float32 on speech and a full-scale tone.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from mouthpiece.features import FeatureConfig, load_audio, mfcc, resample
from mouthpiece.features.onnx_graph import OnnxFeatureExtractor
from mouthpiece.features.streaming import StreamingFeatures

SPEECH = Path(__file__).resolve().parents[2] / "shared" / "data" / "speech" / "english" / "arctic_a0007.wav"


def speech(seconds: float, sr: int) -> np.ndarray:
    if SPEECH.is_file():
        y, s = load_audio(SPEECH)
        y = resample(y, s, sr)
    else:  # a fresh machine: chirp + noise
        t = np.arange(int(seconds * sr)) / sr
        y = (0.3 * np.sin(2 * np.pi * 200 * t * (1 + t)) + 0.02 * np.random.default_rng(0).standard_normal(t.size))
    n = int(seconds * sr)
    return np.resize(y, n).astype(np.float32)


def percentiles(times: list[float]) -> tuple[float, float]:
    a = np.asarray(times) * 1e6
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


def per_hop_stream(y: np.ndarray, config: FeatureConfig, backend: str) -> tuple[list[float], int]:
    stream = StreamingFeatures(config, backend=backend)
    hop = config.hop_length
    times, frames = [], 0
    for i in range(0, y.size, hop):
        t0 = time.perf_counter()
        frames += stream.push(y[i : i + hop]).shape[0]
        times.append(time.perf_counter() - t0)
    frames += stream.flush().shape[0]
    return times, frames


def per_hop_librosa(y: np.ndarray, config: FeatureConfig, window_s: float | None) -> list[float]:
    hop = config.hop_length
    times = []
    for end in range(hop, y.size + 1, hop):
        start = 0 if window_s is None else max(0, end - int(window_s * config.sr))
        t0 = time.perf_counter()
        mfcc(y[start:end], config.sr, config)
        times.append(time.perf_counter() - t0)
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=5.0)
    parser.add_argument("--preset", default="rich", choices=["paper", "rich"])
    args = parser.parse_args()
    config = FeatureConfig.preset(args.preset)
    y = speech(args.seconds, config.sr)
    mfcc(y[:4000], config.sr, config)  # numba warm-up

    print(f"per-hop cost, {args.preset} preset ({config.n_features} features), {args.seconds:g} s of "
          f"{'speech' if SPEECH.is_file() else 'chirp'}, hop {config.hop_length} samples; times in microseconds")
    rows = []
    for backend in ("onnx", "numpy"):
        times, frames = per_hop_stream(y, config, backend)
        rows.append((f"StreamingFeatures[{backend}]", *percentiles(times)))
    rows.append(("librosa, whole buffer / hop", *percentiles(per_hop_librosa(y, config, None))))
    rows.append(("librosa, last 1 s / hop", *percentiles(per_hop_librosa(y, config, 1.0))))
    base = rows[2][1]
    print(f"{'method':<32}{'p50':>10}{'p99':>10}{'x vs librosa-whole p50':>26}")
    for name, p50, p99 in rows:
        print(f"{name:<32}{p50:>10.1f}{p99:>10.1f}{base / p50:>26.1f}")

    print("\noffline graph precision (max abs error vs librosa; time for the signal)")
    t = np.arange(config.sr) / config.sr
    signals = {"speech": y, "tone 3 kHz full scale": (0.999 * np.sin(2 * np.pi * 3000 * t)).astype(np.float32)}
    print(f"{'compute dtype':<16}{'signal':<24}{'max abs err':>14}{'ms':>10}")
    for dtype in ("float64", "float32"):
        extractor = OnnxFeatureExtractor(config, compute_dtype=dtype)
        for name, sig in signals.items():
            ref = mfcc(sig, config.sr, config)
            extractor(sig)
            t0 = time.perf_counter()
            out = extractor(sig)
            ms = 1e3 * (time.perf_counter() - t0)
            print(f"{dtype:<16}{name:<24}{np.abs(out - ref).max():>14.2e}{ms:>10.2f}")


if __name__ == "__main__":
    main()
