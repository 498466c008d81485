"""Write models/MODEL_CARD.md: what the default model is, what it was trained on, how well it does.

    .venv/bin/python models/make_card.py [--corpus data/corpus]

The figures are speaker-independent, which is how the default model is used: the speakers with
the most data are held out two folds at a time, the model (same configuration as the default)
is trained on everyone else, and scored on the held-out speakers, next to the baselines.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from mouthpiece.bundle import load_bundle
from mouthpiece.eval.baselines import BASELINES
from mouthpiece.eval.metrics import pooled
from mouthpiece.eval.strong_baselines import STRONG_BASELINES
from mouthpiece.synth import SynthesisOptions, smooth, synthesize_visual
from mouthpiece.training import FrontEndOptions, TrainOptions, balance_speakers, fit_model, load_corpus_observations

HERE = Path(__file__).resolve().parent


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--corpus", default=str(HERE.parent / "data" / "corpus"))
    parser.add_argument("--model", default=str(HERE / "default"))
    args = parser.parse_args()
    bundle = load_bundle(Path(args.model))
    manifest = bundle.manifest
    config = bundle.feature_config
    options = manifest["training"]["options"]
    decoder, smoothing = manifest["decoder"], manifest["smoothing"]
    synth = SynthesisOptions(decoder["method"], float(smoothing["sigma_frames"]))
    obs = balance_speakers(load_corpus_observations(args.corpus, config, bundle.fap_ids))
    frontend_options = manifest["training"].get("frontend")
    frontend = None if frontend_options is None else FrontEndOptions(**frontend_options)
    minutes: dict[str, float] = {}
    for o in obs:
        s = str(o.meta.get("speaker"))
        minutes[s] = minutes.get(s, 0.0) + len(o) / config.frame_rate / 60
    held = sorted(minutes, key=lambda s: -minutes[s])[:6]
    folds = [set(held[0::2]), set(held[1::2])]
    truth, preds = [], {"hmm": [], **{b: [] for b in STRONG_BASELINES}, **{b: [] for b in BASELINES}}
    for fold in folds:
        train = [o for o in obs if o.meta.get("speaker") not in fold]
        test = [o for o in obs if o.meta.get("speaker") in fold]
        model = fit_model(train, TrainOptions(**{**options, "n_iter": min(int(options["n_iter"]), 60)}), frontend)
        avmap = model.split()
        truth += [o.visual for o in test]
        preds["hmm"] += [synthesize_visual(avmap, o.audio, synth, frontend=model.frontend) for o in test]
        for name, cls in STRONG_BASELINES.items():
            baseline = cls().fit([o.audio for o in train], [o.visual for o in train])
            preds[name] += [baseline.predict(o.audio) for o in test]
        audio, visual = np.vstack([o.audio for o in train]), np.vstack([o.visual for o in train])
        for name, cls in BASELINES.items():
            baseline = cls().fit(audio, visual)
            preds[name] += [smooth(baseline.predict(o.audio), synth.sigma_frames) for o in test]
    results = {name: pooled(truth, p, bundle.fap_ids) for name, p in preds.items()}
    training = manifest["training"]
    def lip_r(r):
        return (r["per_fap"]["51"]["r"] + r["per_fap"]["52"]["r"]) / 2

    rows = "\n".join(
        f"| {name} | {lip_r(r):.3f} | {r['paper_mse']:.3f} | {r['nmse']:.3f} | {r['r']:.3f} | {r['per_fap']['52']['r']:.3f} |"
        for name, r in results.items()
    )
    fe = manifest.get("frontend")
    frontend_text = ("no front-end: the HMM reads the raw features (the paper)" if fe is None else
                     f"a causal front-end (running mean/variance normalisation warm-started from the training data, "
                     f"context frames {fe['offsets']} i.e. {10 * fe['offsets'][0]}..+{10 * fe['offsets'][-1]} ms, "
                     f"projected to {fe['n_outputs']} dimensions: the ridge map of the lips plus principal components)")
    speakers = ", ".join(f"{s} ({m:.2f} min)" for s, m in sorted(minutes.items(), key=lambda kv: -kv[1])[:8])
    text = f"""# Model card: `default`

**What it is.** A speaker-independent joint audio-visual HMM (Wang et al. 2006): {options['n_states']} states,
{options['covariance_type']} covariances, {options['n_mix']} Gaussian per state; audio = {', '.join(config.feature_names())}
at {config.frame_rate:g} frames/s ({config.sr} Hz audio) through {frontend_text};
visual = FAPs {', '.join(map(str, bundle.fap_ids))} in MNS units.
Streaming defaults: {decoder['method']} decoding with a look-ahead of {decoder['lag_frames']} frames, Gaussian smoothing
sigma {smoothing['sigma_frames']} frames.

**Trained on.** {training['utterances']} utterances, {training['minutes']} minutes, {len(training['speakers'])} speakers of
the real talking-face samples in `../shared/data/av` (GRID, GRID s1, styletalk, VoxCeleb2, LRS2), speakers balanced
(`train --balance`: GRID s1's 44 minutes are cut to the second-largest speaker's duration), lips tracked with
MediaPipe face mesh, frontalised, speaker-level neutral (most-closed frame), A/V sync corrected
(`docs/capture.md`). English only. Largest speakers: {speakers}.
The articulography in `../shared/data/ema` (Haskins, MOCHA: three sentences) is not in it: its lip coils give
2-3 of the 4 FAPs (MOCHA has no mouth-corner coil) in millimetres scaled by an assumed MNS0 (there is no face
to measure it on), so they live in another visual space; `mouthpiece corpus build ../shared/data/ema/...` makes a corpus of them.

**How well it does on a new voice** (speaker-independent: the 6 speakers with the most data held out in 2 folds,
trained on all others; `python models/make_card.py`). Paper MSE (section 6, FAPs as fractions of MNS0, %), NMSE
(MSE / variance of the truth; 1 = no better than the truth's own mean) and Pearson r over FAPs
{', '.join(map(str, bundle.fap_ids))}; "r 51/52" is the lips' figure (mean r of FAPs 51 and 52). The strong baselines
(`mouthpiece.eval.strong_baselines`: loudness envelope, context ridge and context GMM over +-200 ms of cepstra
normalised per utterance, i.e. non-causal) come first, then the frame-wise ones (smoothed with the same Gaussian):

| system | r 51/52 | paper MSE | NMSE | r | r (FAP 52) |
|---|---|---|---|---|---|
{rows}

**Read this honestly.** On a few minutes of mostly low-resolution web video from ~40 speakers, a voice predicts
a new speaker's lips only moderately (r well below the 0.7-0.8 of a speaker-dependent model trained on minutes of
their own video, `docs/lipsync.md`); NMSE near or above 1 means the predicted amplitude is wrong for a speaker the
model never saw (different mouths open differently). For good lips, train on your own recordings (`mouthpiece
corpus build` + `mouthpiece train`; `docs/lipsync.md` has the speaker-dependent learning curve).

**Limits.** English speech only (no singing, no Mandarin video in the data); frontal faces; 4 lip FAPs (no jaw or
inner lip in this model); data licences: GRID CC BY 4.0, styletalk MIT, VoxCeleb2 CC BY 4.0, LRS2 BBC
research-only — do not ship this model commercially without retraining on data you may use.

Regenerate: `make default-model` (corpus build, training and this card).
"""
    (HERE / "MODEL_CARD.md").write_text(text)
    evaluation = {k: {"r_lips": round(lip_r(v), 6), **{m: v[m] for m in ("paper_mse", "nmse", "r")}}
                  for k, v in results.items()}
    (HERE / "default_evaluation.json").write_text(json.dumps(evaluation, indent=2) + "\n")
    print(text)


if __name__ == "__main__":
    main()
