"""Per-hop cost of a StreamSession and streams per core, against recomputing with librosa per hop.

    .venv/bin/python benchmarks/stream_session.py [--seconds 10] [--streams 50,100,200]

Prints, side by side:
- per 10 ms hop: the session (features + fixed-lag decode + map + smooth) vs librosa MFCC plus
  offline decoding recomputed on the last 2 s of audio at every hop (what a naive live system does);
- streams per core: many sessions fed 20 ms chunks in round robin in one thread; CPU seconds per
  second of audio per stream, and the number of streams one core keeps in real time.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse
import time

import numpy as np

from _common import load_model, load_speech


def per_hop_session(model, audio, method, backend, chunk=160):
    from mouthpiece.synth import StreamSession

    session = StreamSession(model, method=method, backend=backend)
    session.push(audio[:1600])  # warm-up (numba, onnxruntime)
    session = StreamSession(model, method=method, backend=backend)
    times = []
    for start in range(0, len(audio), chunk):
        t = time.perf_counter()
        session.push(audio[start : start + chunk])
        times.append(time.perf_counter() - t)
    session.flush()
    return np.array(times) * 1e6


def per_hop_librosa(model, audio, method, window_s=2.0, hops=300):
    from mouthpiece.features import mfcc
    from mouthpiece.synth import SynthesisOptions, synthesize_visual

    config = model.feature_config
    options = SynthesisOptions(method, model.defaults.sigma_frames)
    window = int(window_s * config.sr)
    times = []
    for k in range(hops):
        end = window + k * config.hop_length
        if end > len(audio):
            break
        t = time.perf_counter()
        feats = mfcc(audio[end - window : end], config.sr, config)
        synthesize_visual(model.avmap, feats, options)
        times.append(time.perf_counter() - t)
    return np.array(times) * 1e6


def streams_per_core(model, audio, n_streams, method, backend, chunk=320, seconds=5.0):
    from mouthpiece.synth import StreamSession

    sessions = [StreamSession(model, method=method, backend=backend) for _ in range(n_streams)]
    n = int(seconds * model.feature_config.sr)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for start in range(0, n, chunk):
        piece = audio[start : start + chunk]
        for s in sessions:
            s.push(piece)
    cpu = time.process_time() - cpu0
    wall = time.perf_counter() - wall0
    per_stream = cpu / (n_streams * seconds)  # CPU seconds per audio second per stream
    return per_stream, wall / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--streams", default="50,100")
    args = parser.parse_args()
    model, model_name = load_model()
    audio, audio_name = load_speech(args.seconds)
    print(f"model: {model_name} ({len(model.avmap.audio_hmm.startprob_)} states, {model.feature_config.n_features} audio dims); audio: {audio_name}")
    print()
    print("per 10 ms hop (us)                         p50      p99   speed-up (p50)")
    for method in ("viterbi", "posterior"):
        ref = per_hop_librosa(model, audio, method)
        print(f"  librosa + offline on last 2 s, {method:<9} {np.median(ref):8.0f} {np.percentile(ref, 99):8.0f}        1.0x")
        for backend in ("numpy", "onnx"):
            t = per_hop_session(model, audio, method, backend)
            print(f"  StreamSession {backend:<5} {method:<9}           {np.median(t):8.0f} {np.percentile(t, 99):8.0f} {np.median(ref) / np.median(t):10.1f}x")
    print()
    print("streams per core (one thread, 20 ms chunks)   CPU s per audio s per stream   streams that keep real time")
    for method in ("viterbi", "posterior"):
        for backend in ("numpy", "onnx"):
            for n in [int(x) for x in args.streams.split(",")]:
                per_stream, wall_rtf = streams_per_core(model, audio, n, method, backend)
                print(f"  {method:<9} {backend:<5} {n:>4} streams                 {per_stream * 1000:8.2f} ms          {1 / per_stream:8.0f}")


if __name__ == "__main__":
    main()
