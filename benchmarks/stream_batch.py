"""Streams per core: one StreamBatch per model against one StreamSession per stream, same run.

    .venv/bin/python benchmarks/stream_batch.py [--seconds 4] [--streams 100,250,500,1000]

Every stream gets its own slice of the speech (different offsets) in 20 ms chunks; per 20 ms tick
the batch gets one push per stream and one tick(); the per-stream sessions get one push each in
round robin.  One thread.  Prints CPU seconds per audio second per stream and the streams one core
keeps in real time, plus the batch's p50 / p99 tick time.
"""

from __future__ import annotations

import os

for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(var, "1")

import argparse
import time

import numpy as np

from _common import load_model, load_speech


def stream_audio(audio, n_streams, n_samples):
    offsets = (np.arange(n_streams) * 7919) % max(1, len(audio) - n_samples)
    return [audio[o : o + n_samples] for o in offsets]


def run_batch(model, audio, n_streams, method, seconds, chunk=320):
    from mouthpiece.synth.batch import StreamBatch

    n = int(seconds * model.feature_config.sr)
    streams = stream_audio(audio, n_streams, n)
    warm = StreamBatch(model, method=method)
    warm.push(warm.add(), audio[:3200])
    warm.tick()  # warm-up (numba)
    batch = StreamBatch(model, method=method, capacity=n_streams)
    ids = [batch.add() for _ in range(n_streams)]
    ticks = []
    cpu0 = time.process_time()
    for start in range(0, n, chunk):
        t = time.perf_counter()
        for sid, y in zip(ids, streams):
            batch.push(sid, y[start : start + chunk])
        batch.tick()
        ticks.append(time.perf_counter() - t)
    cpu = time.process_time() - cpu0
    return cpu / (n_streams * seconds), np.array(ticks) * 1e3


def run_sessions(model, audio, n_streams, method, seconds, chunk=320):
    from mouthpiece.synth import StreamSession

    n = int(seconds * model.feature_config.sr)
    streams = stream_audio(audio, n_streams, n)
    StreamSession(model, method=method, backend="numpy").push(audio[:3200])  # warm-up
    sessions = [StreamSession(model, method=method, backend="numpy") for _ in range(n_streams)]
    cpu0 = time.process_time()
    for start in range(0, n, chunk):
        for s, y in zip(sessions, streams):
            s.push(y[start : start + chunk])
    cpu = time.process_time() - cpu0
    return cpu / (n_streams * seconds)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=4.0)
    parser.add_argument("--streams", default="100,250,500,1000")
    parser.add_argument("--session-streams", default="100", help="stream counts for the per-stream baseline")
    args = parser.parse_args()
    model, model_name = load_model()
    audio, audio_name = load_speech(30.0)
    print(f"model: {model_name} ({len(model.avmap.audio_hmm.startprob_)} states, {model.feature_config.n_features} audio dims, "
          f"lag {model.lag_frames}); audio: {audio_name}; {args.seconds:g} s per stream, 20 ms chunks, one thread; "
          f"load average {os.getloadavg()[0]:.1f}")
    print()
    print("method     engine               streams   CPU per audio s per stream   streams/core   tick p50 / p99 (ms)")
    for method in ("viterbi", "posterior"):
        for n in [int(x) for x in args.session_streams.split(",") if x]:
            per = run_sessions(model, audio, n, method, args.seconds)
            print(f"{method:<10} StreamSession numpy {n:>8}   {per * 1e3:10.2f} ms               {1 / per:8.0f}")
        for n in [int(x) for x in args.streams.split(",")]:
            per, ticks = run_batch(model, audio, n, method, args.seconds)
            print(f"{method:<10} StreamBatch numpy   {n:>8}   {per * 1e3:10.2f} ms               {1 / per:8.0f}"
                  f"        {np.median(ticks):6.2f} / {np.percentile(ticks, 99):6.2f}")
    print(f"\nload average at the end {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
