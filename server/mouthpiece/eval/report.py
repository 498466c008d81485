"""Run the experiments on a corpus and write ``results.json``, ``results.md`` and PNG plots."""

from __future__ import annotations

import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import InputError
from ..features import FeatureConfig
from ..training import load_corpus_observations
from .experiments import (
    CONDITIONS,
    ExperimentConfig,
    by_speaker,
    cross_validate,
    learning_curve,
    run_cross_condition,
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
    if not dependent:
        raise InputError(
            f"no speaker in {corpus} has >= {MIN_SPEAKER_MINUTES * 60:g} s of data in >= 2 segments of <= "
            f"{config.segment_s:g} s; the speaker-dependent experiments need at least one"
        )
    results: dict = {"corpus": str(corpus), "config": config.__dict__, "speakers": {
        s: {"segments": len(v), "minutes": round(sum(len(o) for o in v) / paper.frame_rate / 60, 2)} for s, v in everyone.items()
    }}
    results["held_out"] = run_held_out(dependent, config, log)
    results["cross_speaker"] = run_cross_speaker(dependent, config, log, max_speakers=3 if quick else 5)
    results["conditions"] = run_cross_condition([o for segs in everyone.values() for o in segs], config, log)
    results["states"] = run_sweep(dependent, config, "n_states", (4, 8, 16) if quick else (4, 8, 16, 32, 64), log)
    results["covariance"] = run_sweep(dependent, config, "covariance_type", ("full", "diag"), log)
    results["decoder"] = {
        f"{m}, sigma={s}": v
        for m in ("viterbi", "posterior")
        for s, v in run_sweep(dependent, replace(config, method=m), "sigma_frames", (0.0, 2.0, 4.0), log).items()
    }
    results["features"] = compare_feature_sets(corpus, config, {"paper": paper, "rich": FeatureConfig.rich()}, log)
    results["learning_curve"] = learning_curve(dependent, config)
    results["seconds"] = round(time.perf_counter() - t0, 1)
    results["output"] = str(out_dir)
    written = json.dumps(results, indent=2)
    (out_dir / "results.json").write_text(written)
    _plots(dependent, config, results, out_dir)
    # rendered from the written JSON, so that ``render_markdown(json.load(results.json))`` is the same file
    (out_dir / "results.md").write_text(render_markdown(json.loads(written)))
    return results


def compare_feature_sets(corpus: Path, config: ExperimentConfig, feature_sets: dict[str, FeatureConfig], log) -> dict:
    """Speaker-dependent held-out figures of the default HMM for each audio front end.

    Each entry is labelled and tagged with the number of audio dimensions the models were trained on
    (read from the observations, not from the config), so the table says what was compared."""
    out = {}
    for name, features in feature_sets.items():
        dependent, _ = _speakers(corpus, features, config)
        dims = next(iter(dependent.values()))[0].audio.shape[1]
        res = run_sweep(dependent, config, "n_states", (config.n_states,), log)[str(config.n_states)]
        out[f"{name} ({dims} dims)"] = {**res, "dims": int(dims)}
    return out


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


# -- the report --------------------------------------------------------------------------------------
# results.md is generated from results.json alone, by the functions below; nothing in it is typed by
# hand. Interpretation (why, what to do about it) lives in ANALYSIS_DOC, which results.md points to.

TARGET_FAPS = ("51", "52")
TARGET_R = 0.8
TARGET_NMSE = 0.4
TARGET_GMM_GAIN_PERCENT = 20.0
TARGET_TEXT = (
    "on held-out utterances of a speaker seen in training, mean Pearson r >= 0.8 on FAP 51/52 and "
    "NMSE <= 0.4, and >= 20 % lower NMSE than the frame-wise GMM baseline"
)
PAPER_NATURAL_MSE = 3.0
"""The paper's section 6: synthesis is "natural" when its MSE is below 3."""
ANALYSIS_DOC = "accuracy-analysis.md"
SYSTEM_LABELS = {"hmm": "hmm, Viterbi (paper)", "hmm-posterior": "hmm, posterior (product)"}
DECODER_LABELS = {"hmm": "Viterbi", "hmm-posterior": "posterior"}


def fap_mean(summary: dict, metric: str, faps=TARGET_FAPS) -> float:
    """Mean of one metric over some FAPs of a system's summary (its ``per_fap`` figures)."""
    return float(np.mean([summary["per_fap"][f][metric] for f in faps]))


def product_system(held_out_speaker: dict) -> str:
    """The system the product ships: posterior decoding when it was scored, else the paper's Viterbi."""
    return "hmm-posterior" if "hmm-posterior" in held_out_speaker else "hmm"


def change_percent(value: float, reference: float) -> float:
    """Signed relative change of ``value`` against ``reference`` in % (negative = lower)."""
    return 100.0 * (value / reference - 1.0)


def target_figures(held_out: dict) -> dict:
    """Per speaker, the figures the target is stated in: r and NMSE on FAPs 51/52, and NMSE against the GMM."""
    out = {}
    for speaker, res in held_out.items():
        system = product_system(res)
        nmse, gmm_nmse = fap_mean(res[system], "nmse"), fap_mean(res["gmm"], "nmse")
        out[speaker] = {
            "system": system,
            "minutes": res["minutes"],
            "r_per_fap": {f: res[system]["per_fap"][f]["r"] for f in TARGET_FAPS},
            "r": fap_mean(res[system], "r"),
            "r_all_faps": res[system]["r"],
            "nmse": nmse,
            "gmm_nmse": gmm_nmse,
            "vs_gmm_percent": change_percent(nmse, gmm_nmse),
        }
    return out


def criteria_met(r: float, nmse: float, vs_gmm_percent: float) -> dict[str, bool]:
    return {
        "r": r >= TARGET_R,
        "nmse": nmse <= TARGET_NMSE,
        "gmm": vs_gmm_percent <= -TARGET_GMM_GAIN_PERCENT,
    }


def target_verdict(figures: dict) -> dict:
    """The target judged on the mean over speakers of each per-speaker figure."""
    means = {k: float(np.mean([f[k] for f in figures.values()])) for k in ("r", "nmse", "vs_gmm_percent")}
    return {"means": means, "met": criteria_met(means["r"], means["nmse"], means["vs_gmm_percent"])}


def _signed(value: float) -> str:
    return f"{value:+.0f} %"


def _span(values, fmt: str = "{:.3f}") -> str:
    """'a to b' over the values (one value: just it)."""
    lo, hi = fmt.format(min(values)), fmt.format(max(values))
    return lo if lo == hi else f"{lo} to {hi}"


def _verdict_word(met: bool) -> str:
    return "**met**" if met else "**not met**"


def render_target(results: dict) -> list[str]:
    figures = target_figures(results["held_out"])
    if not figures:
        return ["## Against the target", "", "No speaker had enough data for a held-out run.", ""]
    verdict = target_verdict(figures)
    means, met = verdict["means"], verdict["met"]
    systems = {f["system"] for f in figures.values()}
    decoder = ", ".join(SYSTEM_LABELS[s] for s in sorted(systems))
    config = results["config"]
    lines = [
        "## Against the target",
        "",
        f"Target (the issue): {TARGET_TEXT}. Measured with {decoder} on the held-out folds of the table below "
        f"(segments of at most {config['segment_s']:g} s, {config['folds']} folds or one per segment if fewer; "
        "segments of one recording can fall on both sides of a split). r and NMSE here are means over FAPs 51 and 52 only; the 4-FAP r of the "
        "other tables is shown next to it.",
        "",
        "| speaker | minutes | r FAP 51 | r FAP 52 | r FAP 51/52 | r 4-FAP mean | NMSE FAP 51/52 "
        "| GMM NMSE FAP 51/52 | HMM NMSE vs GMM | criteria met |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for speaker, f in figures.items():
        n_met = sum(criteria_met(f["r"], f["nmse"], f["vs_gmm_percent"]).values())
        lines.append(
            f"| {speaker} | {f['minutes']} | {f['r_per_fap']['51']:.3f} | {f['r_per_fap']['52']:.3f} | {f['r']:.3f} "
            f"| {f['r_all_faps']:.3f} | {f['nmse']:.3f} | {f['gmm_nmse']:.3f} | {_signed(f['vs_gmm_percent'])} "
            f"| {n_met} of 3 |"
        )
    mean_r_all = float(np.mean([f["r_all_faps"] for f in figures.values()]))
    mean_gmm = float(np.mean([f["gmm_nmse"] for f in figures.values()]))
    lines += [
        f"| **mean** | | | | **{means['r']:.3f}** | {mean_r_all:.3f} | **{means['nmse']:.3f}** | {mean_gmm:.3f} "
        f"| **{_signed(means['vs_gmm_percent'])}** | {sum(met.values())} of 3 |",
        "",
        f"- r >= {TARGET_R:g} on FAP 51/52: {_verdict_word(met['r'])} (mean {means['r']:.3f}; "
        f"per speaker {_span([f['r'] for f in figures.values()])}).",
        f"- NMSE <= {TARGET_NMSE:g} on FAP 51/52: {_verdict_word(met['nmse'])} (mean {means['nmse']:.3f}; "
        f"per speaker {_span([f['nmse'] for f in figures.values()])}).",
        f"- NMSE >= {TARGET_GMM_GAIN_PERCENT:g} % lower than the GMM's on FAP 51/52: {_verdict_word(met['gmm'])} "
        f"(mean change {_signed(means['vs_gmm_percent'])}; per speaker "
        f"{_span([f['vs_gmm_percent'] for f in figures.values()], '{:+.0f} %')}; negative = HMM better).",
        "",
    ]
    return lines


def _wins(better: dict, worse: dict, metric: str = "nmse", lower: bool = True) -> tuple[int, int]:
    """(speakers for which ``better`` beats ``worse`` on ``metric``, speakers compared): per-speaker dicts."""
    common = [s for s in better if s in worse]
    beats = [better[s][metric] < worse[s][metric] if lower else better[s][metric] > worse[s][metric] for s in common]
    return sum(beats), len(common)


def _changes(new: dict, reference: dict, metric: str = "nmse") -> list[float]:
    return [change_percent(new[s][metric], reference[s][metric]) for s in new if s in reference]


def finding_paper_yardstick(held_out: dict) -> str:
    mses = [res[product_system(res)]["paper_mse"] for res in held_out.values()]
    below = sum(m < PAPER_NATURAL_MSE for m in mses)
    return (f"By the paper's own yardstick (section 6: natural if MSE < {PAPER_NATURAL_MSE:g}) {below} of {len(mses)} "
            f"speaker-dependent models pass (paper MSE {_span(mses)}).")


def finding_decoders(held_out: dict) -> str:
    viterbi = {s: res["hmm"] for s, res in held_out.items() if "hmm-posterior" in res}
    posterior = {s: res["hmm-posterior"] for s, res in held_out.items() if "hmm-posterior" in res}
    k, n = _wins(posterior, viterbi)
    k_r, _ = _wins(posterior, viterbi, "r", lower=False)
    return (f"Posterior decoding beats the paper's Viterbi in NMSE for {k} of {n} speakers (NMSE change "
            f"{_span(_changes(posterior, viterbi), '{:+.0f} %')}); r is higher for {k_r} of {n}.")


def finding_covariance(covariance: dict) -> str:
    full, diag = covariance["full"], covariance["diag"]
    k, n = _wins(full["per_speaker"], diag["per_speaker"])
    return (f"Full covariances beat diagonal ones in NMSE for {k} of {n} speakers (mean NMSE {full['nmse']:.3f} "
            f"vs {diag['nmse']:.3f}, r {full['r']:.3f} vs {diag['r']:.3f}).")


def finding_smoothing(decoder: dict) -> str:
    by_method: dict[str, dict[float, dict]] = {}
    for key, res in decoder.items():
        method, sigma = key.split(", sigma=")
        by_method.setdefault(method, {})[float(sigma)] = res
    parts = []
    for method, runs in by_method.items():
        best = min(runs, key=lambda s: runs[s]["nmse"])
        parts.append(f"{method}: lowest NMSE at sigma {best:g} ({runs[best]['nmse']:.3f}; "
                     f"{runs[min(runs)]['nmse']:.3f} at sigma {min(runs):g})")
    return "Smoothing, in frames: " + "; ".join(parts) + "."


def finding_states(states: dict) -> str:
    best_nmse = min(states, key=lambda s: states[s]["nmse"])
    best_r = max(states, key=lambda s: states[s]["r"])
    return (f"State count ({', '.join(states)}): lowest mean NMSE with {best_nmse} states ({states[best_nmse]['nmse']:.3f}), "
            f"highest mean r with {best_r} ({states[best_r]['r']:.3f}); NMSE spans {_span([v['nmse'] for v in states.values()])}.")


def finding_features(features: dict) -> str:
    (base_name, base), *others = features.items()
    parts = []
    for name, res in others:
        k, n = _wins(res["per_speaker"], base["per_speaker"])
        parts.append(f"{name} beats {base_name} in NMSE for {k} of {n} speakers (mean NMSE {res['nmse']:.3f} vs "
                     f"{base['nmse']:.3f}, r {res['r']:.3f} vs {base['r']:.3f})")
    return "Audio features: " + "; ".join(parts) + "."


def finding_cross_speaker(matrix: dict) -> str:
    tests = [b for b in matrix if b in matrix[b]]
    best_is_diagonal = [min(matrix, key=lambda a: matrix[a].get(b, {"nmse": np.inf})["nmse"]) == b for b in tests]
    diagonal = [matrix[b][b]["nmse"] for b in tests]
    off = [matrix[a][b]["nmse"] for a in matrix for b in matrix[a] if a != b]
    mean_off = f"{np.mean(off):.3f}" if off else "–"
    return (f"Cross-speaker: the speaker-dependent (diagonal) model has the lowest NMSE in {sum(best_is_diagonal)} of "
            f"{len(tests)} test-speaker columns (mean NMSE {np.mean(diagonal):.3f} on the diagonal, {mean_off} off it).")


def finding_learning_curve(curve: dict) -> str:
    points = list(curve.values())
    first, last = points[0], points[-1]
    return (f"Learning curve: mean held-out NMSE from {first['nmse']:.3f} to {last['nmse']:.3f} "
            f"({_signed(change_percent(last['nmse'], first['nmse']))}) and r from {first['r']:.3f} to {last['r']:.3f} "
            f"as training grows from {60 * first['train_minutes']:.0f} to {60 * last['train_minutes']:.0f} s per speaker.")


def render_findings(results: dict) -> list[str]:
    findings = [
        finding_paper_yardstick(results["held_out"]),
        finding_decoders(results["held_out"]),
        finding_covariance(results["covariance"]),
        finding_smoothing(results["decoder"]),
        finding_states(results["states"]),
        finding_features(results["features"]),
        finding_cross_speaker(results["cross_speaker"]),
        finding_learning_curve(results["learning_curve"]),
    ]
    return ["### Computed from the tables below", ""] + [f"- {f}" for f in findings] + ["", analysis_pointer(results), ""]


def analysis_pointer(results: dict) -> str:
    figures = target_figures(results["held_out"])
    missed = not figures or not all(target_verdict(figures)["met"].values())
    topic = "Why the target is missed" if missed else "What the figures mean"
    return (f"{topic}: [`{ANALYSIS_DOC}`]({ANALYSIS_DOC}) (the error decomposition, what was tried, how much more "
            "data would help; written by hand, while this file is generated).")


def _row(name, r):
    note = f" ({r['speakers']} speakers)" if "speakers" in r else ""
    return f"| {name}{note} | {r['paper_mse']:.3f} | {r['nmse']:.3f} | {r['r']:.3f} |"


def render_table(title: str, runs: dict) -> list[str]:
    """One sweep (setting -> pooled figures) as a markdown section."""
    return [f"## {title}", "", "| setting | paper MSE | NMSE | r |", "|---|---|---|---|"] + [
        _row(k, v) for k, v in runs.items()
    ] + [""]


def _gmm_sentence(res: dict) -> str:
    best = product_system(res)
    gain = 100 * (1 - res[best]["nmse"] / res["gmm"]["nmse"])
    label = DECODER_LABELS[best]
    if gain >= 0:
        return f"HMM ({label} decoding) NMSE is {gain:.0f} % lower than the GMM baseline's."
    return f"HMM ({label} decoding) NMSE is {-gain:.0f} % higher than the GMM baseline's."


def render_held_out(held_out: dict) -> list[str]:
    lines = ["## Held-out, speaker-dependent (paper Table 3), against the baselines", ""]
    for speaker, res in held_out.items():
        lines += [f"### {speaker} ({res['minutes']} min)", "", "| system | paper MSE | NMSE | r |", "|---|---|---|---|"]
        lines += [_row(SYSTEM_LABELS.get(s, s), res[s]) for s in ("hmm", "hmm-posterior", "gmm", "ridge", "neutral") if s in res]
        lines += ["", _gmm_sentence(res), ""]
    return lines


def render_matrix(title: str, matrix: dict, what: str) -> list[str]:
    names = list(matrix)
    lines = [f"## {title}: NMSE, train {what} (rows) x test {what} (columns)", "",
             "| train \\ test | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for a in names:
        cells = [f"{matrix[a][b]['nmse']:.3f}" if b in matrix[a] else "–" for b in names]
        lines.append(f"| {a} | " + " | ".join(cells) + " |")
    return lines + [""]


def render_cross_speaker(matrix: dict) -> list[str]:
    return render_matrix("Cross-speaker (paper Table 4)", matrix, "speaker")


def render_conditions(conditions: dict) -> list[str]:
    """Paper Tables 5-7 where the corpus has two values of the key, else a line saying what is missing."""
    lines, missing = [], []
    for key, res in conditions.items():
        table = CONDITIONS.get(key, "")
        if res["matrix"] is None:
            seen = ", ".join(res["values"]) or "no value"
            missing.append(f"- {key} ({table}): {seen} in this corpus; a matrix needs two (`\"{key}\"` in each "
                           f"`NAME.json`)")
        else:
            lines += render_matrix(f"Across {key} (paper {table}), all speakers", res["matrix"], key)
    if missing:
        lines += ["## Across language, sex or style (paper Tables 5-7): too few groups in this corpus", "", *missing, ""]
    return lines


def _fap_list(results: dict) -> str:
    first = next(iter(results["held_out"].values()), None)
    faps = list(first["hmm"]["per_fap"]) if first else []
    return ", ".join(faps) if faps else "the corpus's FAPs"


def render_markdown(results: dict) -> str:
    """The whole of results.md, from the results alone (``render_markdown(json.load(results.json))``)."""
    corpus, output = results["corpus"], results.get("output", "docs")
    lines = [
        "# Results: the paper's experiments on real data",
        "",
        f"Corpus `{corpus}`. Generated by `mouthpiece experiment --corpus {corpus} -o {output}` "
        f"({results['seconds']} s on this machine) from `results.json`; do not edit by hand. Metrics: the paper's MSE "
        "(section 6, FAPs as fractions of MNS0, in %), NMSE (MSE / variance of the truth; the neutral face scores "
        f">= 1) and Pearson r, averaged over FAPs {_fap_list(results)} unless labelled otherwise; all on held-out "
        "segments.",
        "",
        "**These tables are the paper's model** (raw features, frame-wise baselines on the same features). The "
        "product's model (causal front-end with context and lead) against the strongest simple baselines (loudness "
        "envelope, context ridge), on GRID s1's 45 minutes, the StyleTalk speakers and leave-speakers-out folds, is "
        "in `docs/lipsync.md` (`benchmarks/accuracy.py`).",
        "",
    ]
    lines += render_target(results)
    lines += render_findings(results)
    lines += ["## Speakers", "", "| speaker | segments | minutes |", "|---|---|---|"]
    lines += [f"| {s} | {v['segments']} | {v['minutes']} |" for s, v in results["speakers"].items()]
    lines += [""]
    lines += render_held_out(results["held_out"])
    lines += render_cross_speaker(results["cross_speaker"])
    lines += render_conditions(results.get("conditions", {}))
    lines += render_table("Number of states (paper Table 8)", results["states"])
    lines += render_table("Covariance", results["covariance"])
    lines += render_table("Decoder and smoothing", results["decoder"])
    lines += render_table("Audio features", results["features"])
    lines += ["## Learning curve", "", "| training minutes per speaker | NMSE | r |", "|---|---|---|"]
    lines += [f"| {v['train_minutes']} | {v['nmse']:.3f} | {v['r']:.3f} |" for v in results["learning_curve"].values()]
    lines += ["", "![held-out FAP 51/52](heldout_fap51_52.png)", "", "![states](states.png)", "",
              "![learning curve](learning_curve.png)", ""]
    return "\n".join(lines)
