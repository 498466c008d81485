"""Does MAP adaptation of a speaker-independent HMM beat the speaker-dependent HMM and the GMM?

For each target speaker (>= 15 s in >= 2 segments, as in ``report._speakers``):

1. a speaker-independent (SI) joint HMM is trained on every segment of every *other* speaker
   (leave-that-speaker-out; the product defaults: 16 states, full covariances);
2. the target's segments are split into the same k contiguous folds as ``experiments.py``;
   for each fold the SI model is MAP-adapted (:func:`mouthpiece.hmm.adapt.map_adapt`) on the
   training segments and scored on the held-out ones, next to:

   - ``si``: the SI model unadapted;
   - ``sd-hmm``: a speaker-dependent HMM trained on the training segments only;
   - ``sd-gmm``: the GMM baseline trained on the training segments only;
   - ``pooled-gmm``: the GMM baseline trained on the SI data plus the training segments;
   - ``map-<what>-tau<r>``: the adapted models, for each relevance r and each parameter set.

All HMMs decode with the config's method (posterior by default) and all outputs are smoothed
with the same Gaussian.  Metrics are pooled over the folds of a speaker (as ``cross_validate``).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from ..corpus import Observations, stack
from ..errors import InputError
from ..hmm.adapt import map_adapt
from ..synth import synthesize_visual
from ..training import fit_hmm
from .experiments import ExperimentConfig, _baseline_predict, _summary, folds_of
from .metrics import pooled

ADAPT_SETS = {"means": ("means",), "all": ("means", "covars", "transmat")}


@dataclass(frozen=True)
class AdaptationConfig:
    experiment: ExperimentConfig = field(default_factory=lambda: ExperimentConfig(method="posterior"))
    relevances: tuple[float, ...] = (4.0, 16.0, 64.0)
    adapt_sets: tuple[str, ...] = ("means", "all")
    adapt_iter: int = 5
    pooled_gmm: bool = True

    def systems(self) -> list[str]:
        out = ["si", "sd-hmm", "sd-gmm"] + (["pooled-gmm"] if self.pooled_gmm else [])
        return out + [map_name(a, r) for a in self.adapt_sets for r in self.relevances]


def map_name(adapt_set: str, relevance: float) -> str:
    return f"map-{adapt_set}-tau{relevance:g}"


def _predict(model, test: Sequence[Observations], config: ExperimentConfig) -> list[np.ndarray]:
    avmap = model.split(test[0].audio.shape[1])
    return [synthesize_visual(avmap, o.audio, config.synthesis()) for o in test]


def adaptation_speaker(
    target: Sequence[Observations], others: Sequence[Observations], config: AdaptationConfig
) -> dict:
    """Pooled held-out metrics of every system for one target speaker (see module doc)."""
    if not others:
        raise InputError("no other speakers' data to train the speaker-independent model on")
    for a in config.adapt_sets:
        if a not in ADAPT_SETS:
            raise InputError(f"adapt set must be one of {sorted(ADAPT_SETS)}, got {a!r}")
    ec = config.experiment
    systems = config.systems()
    si = fit_hmm(others, ec.train_options())
    truths, preds = [], defaultdict(list)
    for train, test in folds_of(target, ec.folds):
        truths += [o.visual for o in test]
        preds["si"] += _predict(si, test, ec)
        preds["sd-hmm"] += _predict(fit_hmm(train, ec.train_options()), test, ec)
        preds["sd-gmm"] += _baseline_predict("gmm", train, test, ec.sigma_frames)
        if config.pooled_gmm:
            preds["pooled-gmm"] += _baseline_predict("gmm", list(others) + list(train), test, ec.sigma_frames)
        X, lengths = stack(train)
        for a in config.adapt_sets:
            for r in config.relevances:
                adapted = map_adapt(si, X, lengths, relevance=r, n_iter=config.adapt_iter, adapt=ADAPT_SETS[a])
                preds[map_name(a, r)] += _predict(adapted, test, ec)
    fap_ids = target[0].fap_ids
    out = {s: _summary(pooled(truths, preds[s], fap_ids)) for s in systems}
    folds = folds_of(target, ec.folds)
    out["train_seconds"] = round(float(np.mean([sum(len(o) for o in tr) for tr, _ in folds])) / ec.frame_rate, 1)
    out["si_seconds"] = round(sum(len(o) for o in others) / ec.frame_rate, 1)
    return out


def run_adaptation(
    speakers: dict[str, list[Observations]],
    targets: Sequence[str],
    config: AdaptationConfig = AdaptationConfig(),
    log: Callable[[str], None] = print,
) -> dict:
    """``{speaker: {system: metrics}, "mean": {system: {nmse, r, paper_mse}}}`` over ``targets``."""
    missing = [t for t in targets if t not in speakers]
    if missing:
        raise InputError(f"target speakers {missing} are not in the corpus (have {sorted(speakers)})")
    results: dict = {}
    for t in targets:
        t0 = time.perf_counter()
        others = [o for s, segs in speakers.items() if s != t for o in segs]
        results[t] = adaptation_speaker(speakers[t], others, config)
        best = min((s for s in config.systems() if s.startswith("map-")), key=lambda s: results[t][s]["nmse"])
        log(f"{t}: si {results[t]['si']['nmse']:.3f} sd-hmm {results[t]['sd-hmm']['nmse']:.3f} "
            f"sd-gmm {results[t]['sd-gmm']['nmse']:.3f} best map {best} {results[t][best]['nmse']:.3f} "
            f"({time.perf_counter() - t0:.1f} s)")
    results["mean"] = {
        s: {m: round(float(np.mean([results[t][s][m] for t in targets])), 4) for m in ("nmse", "r", "paper_mse")}
        for s in config.systems()
    }
    return results


def render_table(results: dict, targets: Sequence[str], systems: Sequence[str]) -> str:
    """Markdown table: one row per system, NMSE / r per speaker and the mean."""
    head = "| system | " + " | ".join(f"{t} NMSE / r" for t in targets) + " | mean NMSE | mean r |"
    rule = "|---" * (len(targets) + 3) + "|"
    rows = [head, rule]
    for s in systems:
        cells = [f"{results[t][s]['nmse']:.3f} / {results[t][s]['r']:.3f}" for t in targets]
        m = results["mean"][s]
        rows.append(f"| {s} | " + " | ".join(cells) + f" | {m['nmse']:.3f} | {m['r']:.3f} |")
    return "\n".join(rows)
