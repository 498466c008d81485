"""Run the experiments on a corpus and write ``results.json``, ``results.md`` and PNG plots."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..features import FeatureConfig
from ..training import load_corpus_observations
from .experiments import (
    ExperimentConfig,
    by_speaker,
    cross_validate,
    learning_curve,
    run_cross_speaker,
    run_held_out,
    run_sweep,
    segment,
)


MIN_SPEAKER_MINUTES = 0.25
"""Speaker-dependent experiments use speakers with at least this much data (15 s)."""


def _speakers(corpus: Path, features: FeatureConfig, config: ExperimentConfig, min_segments: int = 2):
    obs = load_corpus_observations(corpus, features)
    speakers = by_speaker(segment(obs, config.segment_s, features.frame_rate))
    min_frames = MIN_SPEAKER_MINUTES * 60 * features.frame_rate
    dependent = {s: v for s, v in speakers.items() if len(v) >= min_segments and sum(len(o) for o in v) >= min_frames}
    return dependent, speakers


def run_experiments(corpus: str | Path, out_dir: str | Path, quick: bool = False, log=print) -> dict:
    corpus, out_dir = Path(corpus), Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paper = FeatureConfig.paper()
    config = ExperimentConfig(n_iter=15 if quick else 30, frame_rate=paper.frame_rate)
    t0 = time.perf_counter()
    dependent, everyone = _speakers(corpus, paper, config)
    log(f"{len(everyone)} speakers, {len(dependent)} with >= {MIN_SPEAKER_MINUTES * 60:g} s of data in >= 2 segments")
    results: dict = {"corpus": str(corpus), "config": config.__dict__, "speakers": {
        s: {"segments": len(v), "minutes": round(sum(len(o) for o in v) / paper.frame_rate / 60, 2)} for s, v in everyone.items()
    }}
    results["held_out"] = run_held_out(dependent, config, log)
    results["cross_speaker"] = run_cross_speaker(dependent, config, log, max_speakers=3 if quick else 5)
    results["states"] = run_sweep(dependent, config, "n_states", (4, 8, 16) if quick else (4, 8, 16, 32, 64), log)
    results["covariance"] = run_sweep(dependent, config, "covariance_type", ("full", "diag"), log)
    results["decoder"] = {
        f"{m}, sigma={s}": v
        for m in ("viterbi", "posterior")
        for s, v in run_sweep(dependent, replace(config, method=m), "sigma_frames", (0.0, 2.0, 4.0), log).items()
    }
    rich = FeatureConfig.rich()
    rich_dependent, _ = _speakers(corpus, rich, config)
    results["features"] = {
        "paper (4 dims)": run_sweep(dependent, config, "n_states", (16,), log)["16"],
        "rich (26 dims)": run_sweep(rich_dependent, config, "n_states", (16,), log)["16"],
    }
    results["learning_curve"] = learning_curve(dependent, config)
    results["seconds"] = round(time.perf_counter() - t0, 1)
    (out_dir / "results.json").write_text(json.dumps(results, indent=2))
    _plots(dependent, config, results, out_dir)
    (out_dir / "results.md").write_text(render_markdown(results))
    return results


def _plots(dependent, config, results, out_dir: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    # true vs synthesised FAP 51/52 for the first held-out segment of the largest speaker
    speaker = max(dependent, key=lambda s: sum(len(o) for o in dependent[s]))
    cv = cross_validate(dependent[speaker], config, ("hmm", "gmm"), keep_predictions=True)["_predictions"]
    k = int(np.argmax([len(t) for t in cv["truth"]]))
    truth, hmm, gmm = cv["truth"][k], cv["hmm"][k], cv["gmm"][k]
    t = np.arange(len(truth)) / config.frame_rate
    fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    for ax, j, name in zip(axes, (0, 1), ("FAP 51 (upper lip, + down)", "FAP 52 (lower lip, + up)")):
        ax.plot(t, truth[:, j], "k", label="truth (tracked)")
        ax.plot(t, hmm[:, j], "C0", label="HMM (held out)")
        ax.plot(t, gmm[:, j], "C1", alpha=0.6, label="GMM baseline")
        ax.set_ylabel(f"{name}\nMNS")
    axes[0].legend(loc="upper right", fontsize=8)
    axes[1].set_xlabel("time (s)")
    fig.suptitle(f"Held-out segment of speaker {speaker}")
    fig.tight_layout()
    fig.savefig(out_dir / "heldout_fap51_52.png", dpi=110)
    plt.close(fig)

    states = results["states"]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    xs = [int(s) for s in states]
    ax.plot(xs, [states[s]["nmse"] for s in states], "o-", label="NMSE")
    ax.plot(xs, [states[s]["r"] for s in states], "s-", label="r")
    ax.set_xscale("log", base=2)
    ax.set_xlabel("HMM states")
    ax.legend()
    ax.set_title("State-count sweep (paper Table 8)")
    fig.tight_layout()
    fig.savefig(out_dir / "states.png", dpi=110)
    plt.close(fig)

    curve = results["learning_curve"]
    fig, ax = plt.subplots(figsize=(5, 3.2))
    ax.plot([curve[f]["train_minutes"] for f in curve], [curve[f]["nmse"] for f in curve], "o-")
    ax.set_xlabel("training data per speaker (minutes)")
    ax.set_ylabel("held-out NMSE")
    ax.set_title("Learning curve")
    fig.tight_layout()
    fig.savefig(out_dir / "learning_curve.png", dpi=110)
    plt.close(fig)


def _row(name, r):
    note = f" ({r['speakers']} speakers)" if "speakers" in r else ""
    return f"| {name}{note} | {r['paper_mse']:.3f} | {r['nmse']:.3f} | {r['r']:.3f} |"


def render_markdown(results: dict) -> str:
    lines = [
        "# Results: the paper's experiments on real data",
        "",
        f"Corpus `{results['corpus']}`; regenerate with `mouthpiece experiment --corpus CORPUS -o docs` "
        f"({results['seconds']} s on this machine). Metrics: the paper's MSE (section 6, FAPs as fractions of "
        "MNS0, in %), NMSE (MSE / variance of the truth; the neutral face scores >= 1) and Pearson r, "
        "averaged over FAPs 51, 52, 59, 60; all on held-out segments.",
        "",
        "## Speakers",
        "",
        "| speaker | segments | minutes |",
        "|---|---|---|",
    ]
    for s, v in results["speakers"].items():
        lines.append(f"| {s} | {v['segments']} | {v['minutes']} |")
    lines += ["", "## Held-out, speaker-dependent (paper Table 3), against the baselines", ""]
    for speaker, res in results["held_out"].items():
        lines += [f"### {speaker} ({res['minutes']} min)", "", "| system | paper MSE | NMSE | r |", "|---|---|---|---|"]
        names = {"hmm": "hmm, Viterbi (paper)", "hmm-posterior": "hmm, posterior (product)"}
        lines += [_row(names.get(sys, sys), res[sys]) for sys in ("hmm", "hmm-posterior", "gmm", "ridge", "neutral") if sys in res]
        best = "hmm-posterior" if "hmm-posterior" in res else "hmm"
        gain = 100 * (1 - res[best]["nmse"] / res["gmm"]["nmse"])
        label = {"hmm": "Viterbi", "hmm-posterior": "posterior"}[best]
        lines += ["", f"HMM ({label} decoding) NMSE is {gain:.0f} % lower than the GMM baseline's." if gain >= 0 else
                  f"HMM ({label} decoding) NMSE is {-gain:.0f} % higher than the GMM baseline's.", ""]
    lines += ["## Cross-speaker (paper Table 4): NMSE, train speaker (rows) x test speaker (columns)", ""]
    matrix = results["cross_speaker"]
    names = list(matrix)
    lines += ["| train \\ test | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for a in names:
        cells = [f"{matrix[a][b]['nmse']:.3f}" if b in matrix[a] else "–" for b in names]
        lines.append(f"| {a} | " + " | ".join(cells) + " |")
    for title, key in (("Number of states (paper Table 8)", "states"), ("Covariance", "covariance"),
                       ("Decoder and smoothing", "decoder"), ("Audio features", "features")):
        lines += ["", f"## {title}", "", "| setting | paper MSE | NMSE | r |", "|---|---|---|---|"]
        lines += [_row(k, v) for k, v in results[key].items()]
    lines += ["", "## Learning curve", "", "| training minutes per speaker | NMSE | r |", "|---|---|---|"]
    lines += [f"| {v['train_minutes']} | {v['nmse']:.3f} | {v['r']:.3f} |" for v in results["learning_curve"].values()]
    lines += ["", "![held-out FAP 51/52](heldout_fap51_52.png)", "", "![states](states.png)", "",
              "![learning curve](learning_curve.png)", ""]
    return "\n".join(lines)
