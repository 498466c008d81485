"""The paper's experiments (Tables 3-8) on a user's own corpus, plus what the paper left out.

Every experiment trains on some utterances and scores on others it never saw:

- ``held_out``: per speaker, k-fold over that speaker's segments (speaker-dependent, Table 3),
  the HMM (paper's Viterbi decoding, and the product's posterior decoding) next to the neutral /
  ridge / GMM baselines (smoothed with the same Gaussian, so
  that the comparison is of the mappings alone);
- ``cross_speaker``: train on one speaker, test on another (Table 4);
- ``conditions``: train on one language / sex / style, test on each (Tables 5-7), from ``NAME.json``'s
  ``language``, ``sex`` and ``style``, over all speakers (a key with one value in the corpus has no matrix);
- ``states``: number of states 4..64 (Table 8);
- ``covariance``: full vs diagonal;
- ``features``: the paper's 4 dims vs 13 MFCC + deltas;
- ``decoder``: Viterbi (paper) vs posterior-weighted, and the smoothing sigma;
- ``learning_curve``: NMSE against minutes of training data, to say how much more data helps.

Long recordings are cut into segments of at most ``segment_s`` seconds so that speakers with
few, long clips still give several folds; folds keep whole segments apart.
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from ..corpus import Observations
from ..errors import InputError
from ..synth import SynthesisOptions, smooth, synthesize_visual
from ..training import TrainOptions, fit_hmm
from .baselines import BASELINES
from .metrics import pooled


@dataclass(frozen=True)
class ExperimentConfig:
    n_states: int = 16
    covariance_type: str = "full"
    n_iter: int = 30
    folds: int = 4
    segment_s: float = 6.0
    method: str = "viterbi"
    sigma_frames: float = 2.0
    seed: int = 0
    frame_rate: float = 100.0  # of the audio features, for minutes of data

    def train_options(self) -> TrainOptions:
        return TrainOptions(
            n_states=self.n_states, covariance_type=self.covariance_type, n_iter=self.n_iter, random_state=self.seed
        )

    def synthesis(self) -> SynthesisOptions:
        return SynthesisOptions(method=self.method, sigma_frames=self.sigma_frames)


def segment(observations: Sequence[Observations], segment_s: float, frame_rate: float) -> list[Observations]:
    """Cut each utterance into near-equal segments no longer than ``segment_s`` seconds."""
    out = []
    max_len = max(1, int(segment_s * frame_rate))
    for o in observations:
        n_parts = max(1, int(np.ceil(len(o) / max_len)))
        bounds = np.linspace(0, len(o), n_parts + 1).astype(int)
        for k, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            name = o.name if n_parts == 1 else f"{o.name}#{k}"
            out.append(Observations(name, o.audio[a:b], o.visual[a:b], o.fap_ids, {**o.meta, "source": o.name}))
    return out


def by_speaker(observations: Sequence[Observations]) -> dict[str, list[Observations]]:
    groups: dict[str, list[Observations]] = defaultdict(list)
    for o in observations:
        groups[str(o.meta.get("speaker", "unknown"))].append(o)
    return dict(groups)


def folds_of(items: Sequence[Observations], k: int) -> list[tuple[list[Observations], list[Observations]]]:
    """k contiguous folds (segments of one recording stay together as much as possible)."""
    k = min(k, len(items))
    if k < 2:
        raise InputError(f"need at least 2 segments for a held-out split, got {len(items)}")
    bounds = np.linspace(0, len(items), k + 1).astype(int)
    out = []
    for a, b in zip(bounds[:-1], bounds[1:]):
        test = list(items[a:b])
        train = list(items[:a]) + list(items[b:])
        out.append((train, test))
    return out


def _hmm_predict(train, test, config: ExperimentConfig, methods: Sequence[str] | None = None):
    """Predictions of one HMM trained on ``train``; one list per decoder method (default: the config's)."""
    n_audio = train[0].audio.shape[1]
    model = fit_hmm(train, config.train_options())
    avmap = model.split(n_audio)
    if methods is None:
        return [synthesize_visual(avmap, o.audio, config.synthesis()) for o in test]
    return {m: [synthesize_visual(avmap, o.audio, replace(config, method=m).synthesis()) for o in test] for m in methods}


def _baseline_predict(name: str, train, test, sigma_frames: float):
    """A frame-wise baseline, smoothed with the HMM's Gaussian so that only the mapping differs."""
    model = BASELINES[name]().fit(np.vstack([o.audio for o in train]), np.vstack([o.visual for o in train]))
    return [smooth(model.predict(o.audio), sigma_frames) for o in test]


def _summary(res: dict) -> dict:
    o = res
    return {
        "paper_mse": round(o["paper_mse"], 4),
        "nmse": round(o["nmse"], 4),
        "r": round(o["r"], 4),
        "frames": o["frames"],
        "per_fap": {k: {m: round(v, 4) for m, v in d.items()} for k, d in o["per_fap"].items()},
    }


def cross_validate(
    segments: Sequence[Observations],
    config: ExperimentConfig,
    systems: Sequence[str] = ("hmm",),
    keep_predictions: bool = False,
) -> dict:
    """Pooled held-out metrics of each system over the k folds of ``segments``."""
    truths, preds = [], defaultdict(list)
    hmm_methods = {"hmm": config.method, "hmm-posterior": "posterior"}
    for train, test in folds_of(segments, config.folds):
        truths += [o.visual for o in test]
        wanted = sorted({hmm_methods[s] for s in systems if s in hmm_methods})
        hmm = _hmm_predict(train, test, config, wanted) if wanted else {}
        for system in systems:
            predicted = hmm[hmm_methods[system]] if system in hmm_methods else _baseline_predict(system, train, test, config.sigma_frames)
            preds[system] += predicted
    fap_ids = segments[0].fap_ids
    out = {s: _summary(pooled(truths, preds[s], fap_ids)) for s in systems}
    if keep_predictions:
        out["_predictions"] = {"truth": truths, **{s: preds[s] for s in systems}}
    return out


ProgressFn = Callable[[str], None]


def run_held_out(speakers: dict[str, list[Observations]], config: ExperimentConfig, log: ProgressFn) -> dict:
    results = {}
    for speaker, segs in speakers.items():
        if len(segs) < 2:
            log(f"held-out: speaker {speaker} skipped (one segment)")
            continue
        t0 = time.perf_counter()
        results[speaker] = cross_validate(segs, config, ("hmm", "hmm-posterior", "neutral", "ridge", "gmm"))
        results[speaker]["minutes"] = round(sum(len(o) for o in segs) / config.frame_rate / 60.0, 2)
        log(f"held-out {speaker}: hmm NMSE {results[speaker]['hmm']['nmse']:.3f} r {results[speaker]['hmm']['r']:.3f}, "
            f"posterior NMSE {results[speaker]['hmm-posterior']['nmse']:.3f} "
            f"({time.perf_counter() - t0:.1f} s)")
    return results


def cross_matrix(groups: dict[str, list[Observations]], config: ExperimentConfig, log: ProgressFn,
                 max_groups: int = 5, what: str = "speaker") -> dict:
    """Matrix train-group x test-group of pooled NMSE / r / paper MSE (the largest ``max_groups`` groups);
    the diagonal is held out (k-fold within the group; left out for a group of one segment)."""
    ranked = sorted(groups, key=lambda g: -sum(len(o) for o in groups[g]))[:max_groups]
    matrix: dict[str, dict[str, dict]] = {}
    for a in ranked:
        matrix[a] = {}
        for b in ranked:
            if a == b:
                if len(groups[a]) < 2:
                    continue
                res = cross_validate(groups[a], config)["hmm"]
            else:
                preds = _hmm_predict(groups[a], groups[b], config)
                res = _summary(pooled([o.visual for o in groups[b]], preds, groups[b][0].fap_ids))
            matrix[a][b] = {"nmse": res["nmse"], "r": res["r"], "paper_mse": res["paper_mse"]}
        log(f"cross-{what}: trained on {a}")
    return matrix


def run_cross_speaker(speakers: dict[str, list[Observations]], config: ExperimentConfig, log: ProgressFn, max_speakers: int = 5) -> dict:
    """Matrix train-speaker x test-speaker of pooled NMSE / r; the diagonal is held-out (paper Table 4)."""
    return cross_matrix(speakers, config, log, max_speakers, "speaker")


CONDITIONS = {"language": "Table 5", "sex": "Table 6", "style": "Table 7"}
"""Corpus metadata (``NAME.json``) the paper compares models across, and the paper's table for each."""


def by_meta(observations: Sequence[Observations], key: str) -> dict[str, list[Observations]]:
    """Observations grouped by the value of ``meta[key]``; those without it are left out."""
    groups: dict[str, list[Observations]] = defaultdict(list)
    for o in observations:
        value = o.meta.get(key)
        if value not in (None, ""):
            groups[str(value)].append(o)
    return dict(groups)


def run_cross_condition(segments: Sequence[Observations], config: ExperimentConfig, log: ProgressFn,
                        keys: Sequence[str] = tuple(CONDITIONS)) -> dict:
    """Per metadata key (language, sex, style: paper Tables 5-7), the train-group x test-group matrix over all
    speakers' segments; a key with fewer than two values in the corpus gets the values seen and no matrix."""
    out = {}
    for key in keys:
        present = by_meta(segments, key)
        values = sorted(present)
        groups = {g: segs for g, segs in present.items() if trainable(segs, config)}
        if len(groups) < 2:
            log(f"cross-{key}: {len(values)} value(s) in the corpus ({', '.join(values) or 'none'}); needs two")
            out[key] = {"values": values, "matrix": None}
            continue
        out[key] = {"values": values, "matrix": cross_matrix(groups, config, log, len(groups), key)}
    return out


def trainable(segments: Sequence[Observations], config: ExperimentConfig) -> bool:
    """Whether every training fold has enough frames for ``config.n_states`` states."""
    if len(segments) < 2:
        return False
    return all(sum(len(o) for o in train) >= 5 * config.n_states for train, _ in folds_of(segments, config.folds))


def pooled_speaker_cv(speakers: dict[str, list[Observations]], config: ExperimentConfig, systems=("hmm",)) -> dict:
    """Speaker-dependent held-out figures pooled over speakers: mean of per-speaker metrics.

    Speakers with too little data for the number of states are left out (and counted); each
    system's ``per_speaker`` holds the figures the means are taken over."""
    usable = {name: segs for name, segs in speakers.items() if trainable(segs, config)}
    if not usable:
        nan = float("nan")
        return {s: {"nmse": nan, "r": nan, "paper_mse": nan, "speakers": 0, "per_speaker": {}} for s in systems}
    per = {name: cross_validate(segs, config, systems) for name, segs in usable.items()}
    metrics = ("nmse", "r", "paper_mse")
    out = {}
    for s in systems:
        out[s] = {m: round(float(np.mean([p[s][m] for p in per.values()])), 4) for m in metrics}
        out[s]["speakers"] = len(per)
        out[s]["per_speaker"] = {name: {m: p[s][m] for m in metrics} for name, p in per.items()}
    return out


def run_sweep(speakers, config: ExperimentConfig, field: str, values: Sequence, log: ProgressFn) -> dict:
    out = {}
    for v in values:
        t0 = time.perf_counter()
        out[str(v)] = pooled_speaker_cv(speakers, replace(config, **{field: v}))["hmm"]
        log(f"{field}={v}: NMSE {out[str(v)]['nmse']:.3f} r {out[str(v)]['r']:.3f} ({time.perf_counter() - t0:.1f} s)")
    return out


def learning_curve(speakers, config: ExperimentConfig, fractions=(0.25, 0.5, 0.75, 1.0)) -> dict:
    """Held-out NMSE when only a fraction of each training fold is used."""
    out = {}
    for frac in fractions:
        nmses, rs, minutes = [], [], []
        for segs in speakers.values():
            if len(segs) < 2:
                continue
            truths, preds = [], []
            for train, test in folds_of(segs, config.folds):
                n = max(1, int(round(frac * len(train))))
                sub = train[:n]
                truths += [o.visual for o in test]
                preds += _hmm_predict(sub, test, config)
                minutes.append(sum(len(o) for o in sub) / config.frame_rate / 60.0)
            res = pooled(truths, preds, segs[0].fap_ids)
            nmses.append(res["nmse"])
            rs.append(res["r"])
        out[str(frac)] = {"train_minutes": round(float(np.mean(minutes)), 3), "nmse": round(float(np.mean(nmses)), 4), "r": round(float(np.mean(rs)), 4)}
    return out
