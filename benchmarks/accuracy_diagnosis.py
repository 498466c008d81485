"""Why the HMM's held-out NMSE is worse than the frame-wise GMM's at a similar r, and what moves it.

Run:  .venv/bin/python benchmarks/accuracy_diagnosis.py [--corpus data/corpus]

Speaker-dependent held-out folds exactly as `mouthpiece experiment` (paper preset, 16 full-covariance states,
posterior decoding, sigma 2), one HMM fit per fold reused for every variant. Prints per speaker NMSE / r of:

- the error decomposition of the product HMM and the GMM: NMSE = (1 - r^2) + (s - r)^2 + bias^2, with
  s = std(prediction) / std(truth) (the middle term is the cost of a prediction scaled away from the
  MSE-optimal s = r);
- gain shrinkage: the per-state audio->visual regression scaled by lambda (lambda 0 = state means only);
- posterior tempering: the audio log-likelihoods scaled by kappa before decoding (softer state posteriors);
- calibration: a per-FAP affine map of the predictions fitted on out-of-fold predictions of 3 inner folds
  of each training set (slope clipped to [0, 1]), i.e. shrinkage toward the mean by what the audio supports.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "server"))

LAMBDAS = (1.0, 0.5, 0.0)
KAPPAS = (1.0, 0.3, 0.1)


def decomposition(truths, preds) -> tuple[float, float, float, float]:
    """Mean over FAPs of (1 - r^2, (s - r)^2, bias^2 / var) and s, on pooled frames."""
    T, P = np.vstack(truths), np.vstack(preds)
    out = []
    for f in range(T.shape[1]):
        t, p = T[:, f], P[:, f]
        sd = t.std()
        r = float(np.corrcoef(t, p)[0, 1]) if p.std() > 0 else 0.0
        s = p.std() / sd
        out.append((1 - r * r, (s - r) ** 2, ((p.mean() - t.mean()) / sd) ** 2, s))
    return tuple(float(np.mean([o[i] for o in out])) for i in range(4))


def shrink_gains(avmap, lam: float):
    from mouthpiece.hmm.mapping import AudioVisualMap

    mu_a = avmap.audio_hmm.means_
    mu_v = avmap.offsets_ + np.einsum("nmva,nma->nmv", avmap.gains_, mu_a)
    gains = lam * avmap.gains_
    return AudioVisualMap(avmap.audio_hmm, gains, mu_v - np.einsum("nmva,nma->nmv", gains, mu_a))


def temper(avmap, kappa: float):
    """The same map whose audio HMM scores frames with kappa * log b (the instance's method only)."""
    from mouthpiece.hmm.mapping import AudioVisualMap

    audio = type(avmap.audio_hmm).from_params(
        avmap.audio_hmm.startprob_, avmap.audio_hmm.transmat_, avmap.audio_hmm.means_, avmap.audio_hmm.covars_,
        avmap.audio_hmm.weights_, covariance_type=avmap.audio_hmm.covariance_type,
        covar_floor=avmap.audio_hmm.covar_floor)
    audio.ref_var_ = avmap.audio_hmm.ref_var_
    plain = type(audio)._log_frame_prob

    def scaled(X):
        log_b, log_resp = plain(audio, X)
        return kappa * log_b, log_resp

    audio._log_frame_prob = scaled
    return AudioVisualMap(audio, avmap.gains_, avmap.offsets_)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--corpus", default=str(REPO / "data" / "corpus"))
    args = p.parse_args(argv)

    from mouthpiece.eval.experiments import ExperimentConfig, _baseline_predict, folds_of
    from mouthpiece.eval.metrics import pooled
    from mouthpiece.eval.report import _speakers
    from mouthpiece.features import FeatureConfig
    from mouthpiece.synth.offline import synthesize_visual
    from mouthpiece.training import fit_hmm

    corpus = Path(args.corpus)
    if not (corpus / "corpus.json").is_file():
        raise SystemExit(f"no corpus at {corpus}: build it with `make default-model` (needs ../shared/data)")
    paper = FeatureConfig.paper()
    config = ExperimentConfig(n_iter=30, frame_rate=paper.frame_rate, method="posterior")
    speakers, _ = _speakers(corpus, paper, config)
    variants = ["hmm", *(f"gain x{x:g}" for x in LAMBDAS[1:]), *(f"kappa {k:g}" for k in KAPPAS[1:]),
                "calibrated", "gmm"]
    totals = {v: [] for v in variants}
    t0 = time.perf_counter()

    def fit_map(train):
        return fit_hmm(train, config.train_options()).split(train[0].audio.shape[1])

    def run(avmap, test):
        return [synthesize_visual(avmap, o.audio, config.synthesis()) for o in test]

    print(f"{len(speakers)} speakers; {config.folds} folds each; NMSE / r per variant", flush=True)
    for speaker, segs in speakers.items():
        truths, preds = [], {v: [] for v in variants}
        for train, test in folds_of(segs, config.folds):
            truths += [o.visual for o in test]
            avmap = fit_map(train)
            raw = run(avmap, test)
            preds["hmm"] += raw
            for lam in LAMBDAS[1:]:
                preds[f"gain x{lam:g}"] += run(shrink_gains(avmap, lam), test)
            for kappa in KAPPAS[1:]:
                preds[f"kappa {kappa:g}"] += run(temper(avmap, kappa), test)
            inner_t, inner_p = [], []
            for itrain, itest in folds_of(train, 3):
                inner_t += [o.visual for o in itest]
                inner_p += run(fit_map(itrain), itest)
            T, P = np.vstack(inner_t), np.vstack(inner_p)
            slope = np.clip([np.polyfit(P[:, f], T[:, f], 1)[0] for f in range(T.shape[1])], 0.0, 1.0)
            preds["calibrated"] += [T.mean(0) + slope * (x - P.mean(0)) for x in raw]
            preds["gmm"] += _baseline_predict("gmm", train, test, config.sigma_frames)
        fap_ids = segs[0].fap_ids
        cells = []
        for v in variants:
            r = pooled(truths, preds[v], fap_ids)
            totals[v].append((r["nmse"], r["r"]))
            cells.append(f"{v} {r['nmse']:.3f}/{r['r']:.3f}")
        print(f"{speaker}: " + " | ".join(cells), flush=True)
        for v in ("hmm", "gmm"):
            noise, scale, bias, s = decomposition(truths, preds[v])
            print(f"    {v}: 1-r^2 {noise:.3f} + scale (s-r)^2 {scale:.3f} + bias^2 {bias:.3f}; s = {s:.2f}", flush=True)
    print("\nmean over speakers (NMSE / r):")
    for v in variants:
        print(f"  {v:>12}: {np.mean([x[0] for x in totals[v]]):.3f} / {np.mean([x[1] for x in totals[v]]):.3f}")
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
