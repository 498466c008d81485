"""Every lip-sync system side by side on the project's held-out folds, in one run (issue 11).

Run:  .venv/bin/python benchmarks/accuracy.py [--grid data/corpus_grid_s1] [--others data/corpus_others]
                                              [--only grid,styletalk,si,sweeps] [--json docs/accuracy.json]

Corpora: `mouthpiece corpus build ../shared/data/av/grid_s1 -o data/corpus_grid_s1 --neutral most-closed --sync auto`
and the same for grid, styletalk, voxceleb2, lrs2 into data/corpus_others (see docs/lipsync.md; ~25 min of
tracking on this 2-core machine, landmarks cached with --landmark-cache).

The figure is r, the Pearson correlation of synthesised and tracked FAPs 51 and 52 (upper and lower mid-lip)
on held-out frames at 100 frames/s, averaged over the two FAPs; NMSE over the four lip FAPs beside it.

Systems
- loudness: log-energy, standardised per utterance, smoothed, least squares to each FAP;
- context-ridge: log-energy + 20 cepstra (the product's features) standardised per utterance (whole-utterance statistics: non-causal), stacked over
  +-200 ms, ridge with GCV; context-gmm: 16 PCA dims of the same, 16-component joint GMM;
- hmm-paper: the paper's model (4 raw features, 16 full-covariance states, Viterbi, sigma 2) = the old product;
- hmm: the product (cepstra preset, causal front-end -100..+60 ms, 24 dims, states auto (2/4/8 by inner
  cross-validation below 10 minutes of training data, else 8), posterior, sigma 1.6);
- hmm-stream: the same model decoded as a live stream (fixed-lag posterior with lag 2), to show the
  streaming cost.

Folds
- grid: GRID s1 (44 min of one speaker): 100 test clips (every 9th by name), training on the first 1, 2, 5, 10,
  20 minutes of the rest (fixed random order) and on all of it;
- styletalk: each StyleTalk speaker with >= 15 s of video, 6 s segments in 4 contiguous folds (speaker-dependent);
- si: speaker-independent, 5 folds of whole speakers over every speaker in the two corpora, GRID s1 capped at
  the longest other speaker's duration so that it does not dominate;
- sweeps (GRID s1, 10 minutes of training): states 4..64, lead (future context) 0..4 video frames,
  Viterbi vs posterior.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "server"))

from mouthpiece.eval.experiments import by_speaker, folds_of, segment  # noqa: E402
from mouthpiece.eval.strong_baselines import STRONG_BASELINES  # noqa: E402
from mouthpiece.faps import PAPER_FAPS  # noqa: E402
from mouthpiece.features import FeatureConfig  # noqa: E402
from mouthpiece.hmm.streaming import FixedLagSmoother  # noqa: E402
from mouthpiece.synth import SynthesisOptions, synthesize_visual  # noqa: E402
from mouthpiece.synth.smoothing import smooth  # noqa: E402
from mouthpiece.training import (  # noqa: E402
    FrontEndOptions,
    TrainOptions,
    balance_speakers,
    fit_model,
    load_corpus_observations,
    select_states,
)

PRODUCT = dict(states="auto", frontend=FrontEndOptions(), method="posterior", sigma=1.6, lag=2)
PAPER = dict(states=16, frontend=None, method="viterbi", sigma=2.0)
SYSTEMS = ("loudness", "context-ridge", "context-gmm", "hmm-paper", "hmm", "hmm-stream")
CURVE_MINUTES = (1, 2, 5, 10, 20, None)


def lip_r(truths, preds) -> float:
    T, P = np.vstack(truths), np.vstack(preds)
    return float(np.mean([np.corrcoef(T[:, j], P[:, j])[0, 1] for j in (0, 1)]))


def nmse(truths, preds) -> float:
    T, P = np.vstack(truths), np.vstack(preds)
    return float(np.mean(((T - P) ** 2).mean(axis=0) / T.var(axis=0)))


def hmm_predict(train, test, states, frontend, method, sigma, lag=None, n_iter=30, stream=False):
    if states == "auto":
        states = select_states(train, TrainOptions(n_iter=n_iter), frontend)[0]
    model = fit_model(train, TrainOptions(n_states=states, n_iter=n_iter), frontend)
    avmap = model.split()
    options = SynthesisOptions(method=method, sigma_frames=sigma)
    offline = [synthesize_visual(avmap, o.audio, options, frontend=model.frontend) for o in test]
    if not stream:
        return offline, None
    live = []
    hmm = avmap.audio_hmm
    for o in test:
        y = o.audio if model.frontend is None else model.frontend.transform(o.audio)  # causal: = the stream's
        log_b, _ = avmap.audio_log_frame_prob(y)
        decoder = FixedLagSmoother(hmm.log_startprob_, hmm.log_transmat_, lag)
        gamma = np.vstack([decoder.push(log_b), decoder.flush()])
        live.append(smooth(avmap.visual_for_posteriors(y, gamma), sigma))
    return offline, live


def run_systems(train, test, systems=SYSTEMS, gmm_max_frames=60_000) -> dict[str, list[np.ndarray]]:
    preds: dict[str, list[np.ndarray]] = {}
    for name in systems:
        if name in STRONG_BASELINES:
            fit_on = train
            if name == "context-gmm" and sum(len(o) for o in train) > gmm_max_frames:
                step = int(np.ceil(sum(len(o) for o in train) / gmm_max_frames))
                fit_on = train[::step]
            model = STRONG_BASELINES[name]().fit([o.audio for o in fit_on], [o.visual for o in fit_on])
            preds[name] = [model.predict(o.audio) for o in test]
    if "hmm-paper" in systems:
        tr = [o.paper for o in train]
        te = [o.paper for o in test]
        preds["hmm-paper"] = hmm_predict(tr, te, **PAPER)[0]
    if "hmm" in systems:
        offline, live = hmm_predict(train, test, **PRODUCT, stream="hmm-stream" in systems)
        preds["hmm"] = offline
        if live is not None:
            preds["hmm-stream"] = live
    return preds


def score(test, preds) -> dict:
    truths = [o.visual for o in test]
    return {name: {"r": round(lip_r(truths, p), 4), "nmse": round(nmse(truths, p), 4)} for name, p in preds.items()}


def pooled_folds(folds, systems=SYSTEMS) -> dict:
    """Pooled held-out figures over folds [(train, test)]."""
    truths, preds = [], {}
    for train, test in folds:
        truths += [o.visual for o in test]
        for name, p in run_systems(train, test, systems).items():
            preds.setdefault(name, []).extend(p)
    return {name: {"r": round(lip_r(truths, p), 4), "nmse": round(nmse(truths, p), 4)} for name, p in preds.items()}


# -- data ---------------------------------------------------------------------------------------------

def load(corpus: Path) -> list:
    """The corpus with the product's features; each utterance carries its paper-feature twin (``.paper``),
    both trimmed to the same frames."""
    from mouthpiece.corpus import Observations

    product = load_corpus_observations(corpus, FeatureConfig.cepstra(), PAPER_FAPS)
    paper = load_corpus_observations(corpus, FeatureConfig.paper(), PAPER_FAPS)
    out = []
    for a, b in zip(product, paper):
        n = min(len(a), len(b))
        o = Observations(a.name, a.audio[:n], a.visual[:n], a.fap_ids, a.meta)
        o.paper = Observations(b.name, b.audio[:n], b.visual[:n], b.fap_ids, b.meta)
        out.append(o)
    return out


def cut(observations, segment_s=6.0):
    """Segments of <= segment_s seconds, each carrying its paper-feature twin."""
    from mouthpiece.corpus import Observations

    out = []
    for o in observations:
        segs = segment([o], segment_s, 100.0)
        psegs = segment([o.paper], segment_s, 100.0)
        for s, p in zip(segs, psegs):
            seg = Observations(s.name, s.audio, s.visual, s.fap_ids, s.meta)
            seg.paper = p
            out.append(seg)
    return out


# -- studies ------------------------------------------------------------------------------------------

def grid_study(grid, log) -> dict:
    test = grid[::9]
    rest = [o for k, o in enumerate(grid) if k % 9]
    order = np.random.default_rng(0).permutation(len(rest))
    rest = [rest[i] for i in order]
    out = {"test_clips": len(test), "curve": {}}
    for minutes in CURVE_MINUTES:
        if minutes is None:
            train = rest
        else:
            n, total = 0, 0
            while n < len(rest) and total < minutes * 6000:
                total += len(rest[n])
                n += 1
            train = rest[:n]
        t0 = time.process_time()
        res = score(test, run_systems(train, test))
        key = f"{sum(len(o) for o in train) / 6000:.1f}"
        out["curve"][key] = res
        log(f"grid {key} min: " + "  ".join(f"{k} {v['r']:.3f}" for k, v in res.items())
            + f"  ({time.process_time() - t0:.0f} s CPU)")
    return out


def grid_sweeps(grid, log, minutes=10) -> dict:
    test = grid[::9]
    rest = [o for k, o in enumerate(grid) if k % 9]
    order = np.random.default_rng(0).permutation(len(rest))
    train, total = [], 0
    for i in order:
        if total >= minutes * 6000:
            break
        train.append(rest[i])
        total += len(rest[i])
    truths = [o.visual for o in test]
    out = {"states": {}, "lead": {}, "decoder": {}}

    def run(**kw):
        cfg = {**PRODUCT, **kw}
        p = hmm_predict(train, test, cfg["states"], cfg["frontend"], cfg["method"], cfg["sigma"])[0]
        return {"r": round(lip_r(truths, p), 4), "nmse": round(nmse(truths, p), 4)}

    for n in (4, 8, 16, 32, 64):
        out["states"][str(n)] = run(states=n)
        log(f"sweep states {n}: {out['states'][str(n)]}")
    for lead in range(5):
        fe = replace(PRODUCT["frontend"], future=4 * lead, past=PRODUCT["frontend"].past + max(0, 6 - 4 * lead))
        out["lead"][str(lead)] = {**run(frontend=fe), "future_ms": 40 * lead}
        log(f"sweep lead {lead} video frames: {out['lead'][str(lead)]}")
    for method in ("viterbi", "posterior"):
        out["decoder"][method] = run(method=method)
        log(f"sweep decoder {method}: {out['decoder'][method]}")
    ridge = STRONG_BASELINES["context-ridge"]().fit([o.audio for o in train], [o.visual for o in train])
    p = [ridge.predict(o.audio) for o in test]
    out["context-ridge"] = {"r": round(lip_r(truths, p), 4), "nmse": round(nmse(truths, p), 4)}
    out["train_minutes"] = round(total / 6000, 2)
    return out


def styletalk_study(others, log) -> dict:
    speakers = by_speaker([o for o in others if o.name.startswith("styletalk_")])
    out = {}
    for name, utts in sorted(speakers.items()):
        seconds = sum(len(o) for o in utts) / 100
        if seconds < 15:
            continue
        folds = folds_of(cut(utts), 4)
        out[name] = {"seconds": round(seconds, 1), **pooled_folds(folds)}
        log(f"styletalk {name} ({seconds:.0f} s): " + "  ".join(f"{k} {v['r']:.3f}" for k, v in out[name].items()
                                                              if isinstance(v, dict)))
    return out


def si_study(grid, others, log, n_folds=5) -> dict:
    pooled = balance_speakers(grid + others, by="speaker")
    speakers = by_speaker(pooled)
    names = sorted(speakers, key=lambda s: -sum(len(o) for o in speakers[s]))
    groups = [names[k::n_folds] for k in range(n_folds)]
    folds = []
    for g in groups:
        test = [o for s in g for o in speakers[s]]
        train = [o for s in names if s not in g for o in speakers[s]]
        folds.append((train, test))
    res = pooled_folds(folds)
    res["speakers"] = len(names)
    res["minutes"] = round(sum(len(o) for o in pooled) / 6000, 2)
    log("speaker-independent: " + "  ".join(f"{k} {v['r']:.3f}" for k, v in res.items() if isinstance(v, dict)))
    return res


def markdown(results: dict) -> str:
    """The tables of docs/lipsync.md from the JSON (``--tables``)."""
    lines = []

    def table(title, rows, systems):
        lines.extend([f"### {title}", "", "| | " + " | ".join(systems) + " |", "|---" * (len(systems) + 1) + "|"])
        for label, res in rows:
            cells = []
            for s in systems:
                cells.append(f"{res[s]['r']:.3f} / {res[s]['nmse']:.2f}" if s in res else "")
            lines.append(f"| {label} | " + " | ".join(cells) + " |")
        lines.append("")

    if "grid" in results:
        table("GRID s1, speaker-dependent: r (FAPs 51/52) / NMSE on 100 unseen clips, by minutes of training",
              [(f"{k} min", v) for k, v in results["grid"]["curve"].items()], SYSTEMS)
    if "styletalk" in results:
        table("StyleTalk speakers, speaker-dependent (4 folds of 6 s segments)",
              [(f"{k} ({v['seconds']:.0f} s)", v) for k, v in results["styletalk"].items()], SYSTEMS)
    if "si" in results:
        si = results["si"]
        table(f"Speaker-independent: 5 folds of whole speakers ({si['speakers']} speakers, {si['minutes']} min, "
              "GRID s1 capped)", [("all held-out speakers", si)], SYSTEMS)
    if "sweeps" in results:
        sw = results["sweeps"]
        lines.append(f"### Sweeps on GRID s1 ({sw['train_minutes']} min of training; context ridge "
                     f"{sw['context-ridge']['r']:.3f} / {sw['context-ridge']['nmse']:.2f})")
        lines.append("")
        lines.append("| sweep | value | r / NMSE |")
        lines.append("|---|---|---|")
        for k, v in sw["states"].items():
            lines.append(f"| states | {k} | {v['r']:.3f} / {v['nmse']:.2f} |")
        for k, v in sw["lead"].items():
            lines.append(f"| lead (future context) | {k} video frames = {v['future_ms']} ms | {v['r']:.3f} / {v['nmse']:.2f} |")
        for k, v in sw["decoder"].items():
            lines.append(f"| decoder | {k} | {v['r']:.3f} / {v['nmse']:.2f} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--grid", default=str(REPO / "data" / "corpus_grid_s1"))
    p.add_argument("--others", default=str(REPO / "data" / "corpus_others"))
    p.add_argument("--only", default="grid,styletalk,si,sweeps")
    p.add_argument("--json", default=str(REPO / "docs" / "accuracy.json"))
    p.add_argument("--tables", action="store_true", help="print the markdown tables of the cached JSON and exit")
    args = p.parse_args(argv)
    if args.tables:
        print(markdown(json.loads(Path(args.json).read_text())))
        return 0
    studies = set(args.only.split(","))

    def log(message):
        print(message, flush=True)

    t0, c0 = time.perf_counter(), time.process_time()
    grid = load(Path(args.grid)) if studies & {"grid", "sweeps", "si"} else []
    others = load(Path(args.others)) if studies & {"styletalk", "si"} else []
    path = Path(args.json)
    results = json.loads(path.read_text()) if path.is_file() else {}
    if "grid" in studies:
        results["grid"] = grid_study(grid, log)
    if "styletalk" in studies:
        results["styletalk"] = styletalk_study(others, log)
    if "si" in studies:
        results["si"] = si_study(grid, others, log)
    if "sweeps" in studies:
        results["sweeps"] = grid_sweeps(grid, log)
    results["product"] = {"states": PRODUCT["states"], "frontend": PRODUCT["frontend"].__dict__,
                          "method": PRODUCT["method"], "sigma": PRODUCT["sigma"], "lag": PRODUCT["lag"]}
    path.write_text(json.dumps(results, indent=1) + "\n")
    log(f"wrote {path} ({time.perf_counter() - t0:.0f} s wall, {time.process_time() - c0:.0f} s CPU)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
