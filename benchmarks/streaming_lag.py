"""Streaming accuracy against decoder look-ahead: what a lag of L frames costs.

    .venv/bin/python benchmarks/streaming_lag.py [--corpus data/corpus] [--speakers grid,obama] [--out docs/streaming_lag.json]

For each speaker with at least two utterances, utterances are held out in k folds; an HMM is
trained on the rest and the *real* StreamSession (numpy feature backend, 20 ms chunks) streams
the held-out audio with lag L = 0, 2, 5, 10, 20, 40 and an unbounded lag (= offline decoding).
Prints, per decoder: NMSE and r against the tracked truth, the deviation from offline (RMS in
FAPU, and relative NMSE change) and the algorithmic latency in ms.
"""

from __future__ import annotations

import argparse
import json
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np

from _common import REPO

LAGS = (0, 2, 5, 10, 20, 40)
UNBOUNDED = 100_000


def main() -> None:
    from mouthpiece.bundle import load_bundle, write_bundle
    from mouthpiece.corpus import list_corpus, load_observations
    from mouthpiece.eval.experiments import by_speaker, folds_of
    from mouthpiece.eval.metrics import pooled
    from mouthpiece.features import FeatureConfig, load_audio, resample
    from mouthpiece.synth import StreamSession, SynthesisModel
    from mouthpiece.training import TrainOptions, fit_hmm

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--corpus", default=str(REPO / "data" / "corpus"))
    parser.add_argument("--speakers", default="")
    parser.add_argument("--states", type=int, default=16)
    parser.add_argument("--sigma", type=float, default=2.0)
    parser.add_argument("--out", default="")
    args = parser.parse_args()
    config = FeatureConfig.paper()
    utterances = list_corpus(args.corpus)
    observations = {u.name: load_observations(u, config) for u in utterances}
    wavs = {u.name: u.wav_path for u in utterances}
    speakers = by_speaker(list(observations.values()))
    wanted = [s for s in args.speakers.split(",") if s] or [s for s, v in speakers.items() if len(v) >= 2]
    fap_ids = next(iter(observations.values())).fap_ids
    truths: dict = defaultdict(list)
    preds: dict = defaultdict(list)
    tmp = Path(tempfile.mkdtemp())
    for speaker in wanted:
        for k, (train, test) in enumerate(folds_of(speakers[speaker], 4)):
            hmm = fit_hmm(train, TrainOptions(n_states=args.states, n_iter=30))
            path = write_bundle(tmp / f"{speaker}{k}.zip", hmm=hmm, feature_config=config, fap_ids=fap_ids,
                                n_audio=config.n_features, name=f"{speaker}{k}")
            model = SynthesisModel.from_bundle(load_bundle(path))
            for obs in test:
                y, sr = load_audio(wavs[obs.name])
                y = resample(y, sr, config.sr)
                for method in ("viterbi", "posterior"):
                    for lag in LAGS + (UNBOUNDED,):
                        session = StreamSession(model, method=method, lag_frames=lag, sigma_frames=args.sigma, backend="numpy")
                        blocks = [session.push(y[i : i + 320]) for i in range(0, len(y), 320)] + [session.flush()]
                        values = np.vstack([b.values for b in blocks])
                        n = min(len(values), len(obs.visual))
                        preds[(method, lag)].append(values[:n])
                        truths[(method, lag)].append(obs.visual[:n])
        print(f"{speaker}: {len(speakers[speaker])} utterances done")
    session = StreamSession(model, lag_frames=0, sigma_frames=args.sigma)
    rows = {}
    print()
    print(f"{'decoder':<10} {'lag':>6} {'latency ms':>10} {'NMSE':>7} {'r':>6} {'RMS vs offline':>15} {'NMSE vs offline':>16}")
    for method in ("viterbi", "posterior"):
        offline = pooled(truths[(method, UNBOUNDED)], preds[(method, UNBOUNDED)], fap_ids)
        for lag in LAGS + (UNBOUNDED,):
            res = pooled(truths[(method, lag)], preds[(method, lag)], fap_ids)
            dev = np.sqrt(np.mean((np.vstack(preds[(method, lag)]) - np.vstack(preds[(method, UNBOUNDED)])) ** 2))
            latency = (config.lookahead_samples + ((lag if lag != UNBOUNDED else 0) + session._fir.radius) * config.hop_length) / config.sr * 1000
            label = "offline" if lag == UNBOUNDED else str(lag)
            change = 100 * (res["nmse"] / offline["nmse"] - 1)
            rows[f"{method}/{label}"] = {"latency_ms": latency if lag != UNBOUNDED else None, "nmse": res["nmse"], "r": res["r"],
                                         "rms_vs_offline": float(dev), "nmse_change_pct": change}
            print(f"{method:<10} {label:>6} {latency if lag != UNBOUNDED else float('nan'):>10.0f} {res['nmse']:>7.3f} {res['r']:>6.3f} {dev:>15.2f} {change:>15.1f}%")
    if args.out:
        Path(args.out).write_text(json.dumps(rows, indent=2))


if __name__ == "__main__":
    main()
