"""Experiment building blocks (segmentation, folds, cross-validation, sweeps), the report, and the
`mouthpiece experiment` command end to end on a synthetic two-speaker corpus."""

from __future__ import annotations

import json
from dataclasses import replace

import numpy as np
import pytest
from PIL import Image

from corpus_factory import make_corpus
from mouthpiece.cli import main
from mouthpiece.corpus import Observations
from mouthpiece.errors import InputError
from mouthpiece.eval.experiments import (
    ExperimentConfig,
    by_speaker,
    cross_validate,
    folds_of,
    by_meta,
    run_cross_condition,
    run_cross_speaker,
    run_sweep,
    segment,
)
from mouthpiece.eval.report import render_markdown, render_table, target_figures, target_verdict
from mouthpiece.features import FeatureConfig
from mouthpiece.training import load_corpus_observations

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PLOTS = ("heldout_fap51_52.png", "states.png", "learning_curve.png")


def quiet(message: str) -> None:
    """Progress messages are not under test."""


def obs(name, n, speaker="a"):
    return Observations(name, np.zeros((n, 4)), np.zeros((n, 4)), [51, 52, 59, 60], {"speaker": speaker})


def test_segments_cover_each_utterance_exactly():
    parts = segment([obs("u", 1250), obs("v", 300)], segment_s=6.0, frame_rate=100.0)
    assert [len(p) for p in parts] == [416, 417, 417, 300]
    assert parts[0].name == "u#0" and parts[0].meta["source"] == "u" and parts[3].name == "v"


def test_folds_partition_the_segments():
    items = [obs(f"s{k}", 10) for k in range(7)]
    folds = folds_of(items, 3)
    tested = [o.name for _, test in folds for o in test]
    assert sorted(tested) == sorted(o.name for o in items)
    for train, test in folds:
        assert not {o.name for o in train} & {o.name for o in test}
    with pytest.raises(InputError, match="at least 2 segments"):
        folds_of(items[:1], 3)


@pytest.fixture(scope="module")
def speakers(tmp_path_factory):
    """Two synthetic speakers, 18 s each, cut into 3 s segments."""
    root = tmp_path_factory.mktemp("exp")
    make_corpus(root, 3, seed=5, seconds=6.0, speaker="alice")
    make_corpus(root, 3, seed=6, seconds=6.0, speaker="bob")
    observations = load_corpus_observations(root, FeatureConfig.paper())
    return by_speaker(segment(observations, 3.0, 100.0))


def test_cross_validation_scores_every_system(speakers):
    config = ExperimentConfig(n_states=6, n_iter=10, folds=3)
    res = cross_validate(speakers["alice"], config, ("hmm", "hmm-posterior", "neutral", "gmm"))
    assert res["hmm"]["frames"] == sum(len(o) for o in speakers["alice"])
    assert res["neutral"]["r"] == 0.0 and res["neutral"]["nmse"] >= 1.0
    assert res["hmm"]["nmse"] < res["neutral"]["nmse"]


def test_viterbi_and_posterior_are_the_two_decoders_of_one_model(speakers):
    """'hmm' is the config's Viterbi run, 'hmm-posterior' what a posterior-decoding run gives; they differ."""
    config = ExperimentConfig(n_states=6, n_iter=10, folds=3, method="viterbi")
    both = cross_validate(speakers["alice"], config, ("hmm", "hmm-posterior"))
    viterbi_only = cross_validate(speakers["alice"], config, ("hmm",))["hmm"]
    posterior_only = cross_validate(speakers["alice"], replace(config, method="posterior"), ("hmm",))["hmm"]
    metrics = ("nmse", "r", "paper_mse")
    assert {m: both["hmm"][m] for m in metrics} == {m: viterbi_only[m] for m in metrics}
    assert {m: both["hmm-posterior"][m] for m in metrics} == {m: posterior_only[m] for m in metrics}
    assert both["hmm-posterior"]["nmse"] != both["hmm"]["nmse"]
    # the expected state mean is the lower-MSE estimate when the model fits the data (it does here)
    assert both["hmm-posterior"]["nmse"] < both["hmm"]["nmse"]
    assert both["hmm-posterior"]["r"] > 0.5 and both["hmm"]["r"] > 0.5


def test_state_sweep_trains_each_state_count_and_tables_it(speakers):
    config = ExperimentConfig(n_iter=8, folds=2)
    res = run_sweep(speakers, config, "n_states", (3, 6), log=quiet)
    assert list(res) == ["3", "6"]
    assert res["3"]["nmse"] != res["6"]["nmse"]  # the field was applied: different models, different errors
    for run in res.values():
        assert run["speakers"] == 2 and set(run["per_speaker"]) == {"alice", "bob"}
        assert run["nmse"] == pytest.approx(np.mean([s["nmse"] for s in run["per_speaker"].values()]), abs=1e-4)
    table = "\n".join(render_table("Number of states", res))
    for states, run in res.items():
        assert f"| {states} (2 speakers) | {run['paper_mse']:.3f} | {run['nmse']:.3f} | {run['r']:.3f} |" in table


def test_sweep_skips_speakers_too_small_for_the_state_count(speakers):
    config = ExperimentConfig(n_iter=5, folds=2)
    res = run_sweep(speakers, config, "n_states", (1000,), log=quiet)
    assert res["1000"]["speakers"] == 0 and res["1000"]["per_speaker"] == {} and np.isnan(res["1000"]["nmse"])


def test_cross_speaker_matrix_has_held_out_figures_on_its_diagonal(speakers):
    config = ExperimentConfig(n_states=4, n_iter=8, folds=2)
    matrix = run_cross_speaker(speakers, config, quiet)
    assert set(matrix) == {"alice", "bob"}
    assert all(set(row) == {"alice", "bob"} for row in matrix.values())
    for name in matrix:
        held_out = cross_validate(speakers[name], config)["hmm"]
        assert matrix[name][name] == {m: held_out[m] for m in ("nmse", "r", "paper_mse")}
    assert matrix["alice"]["bob"] != matrix["bob"]["bob"]  # scored by a model that never saw bob
    assert list(run_cross_speaker(speakers, config, quiet, max_speakers=1)) == [
        max(speakers, key=lambda s: sum(len(o) for o in speakers[s]))
    ]


def test_cross_condition_matrices_group_by_corpus_metadata(speakers):
    """Paper Tables 5-7: one matrix per NAME.json key with two values (here style: alice sings, bob speaks),
    the diagonal held out within the group; a key with one value (language) or none (sex) has no matrix."""
    config = ExperimentConfig(n_states=4, n_iter=8, folds=2)
    segments = [replace(o, meta={**o.meta, "style": "singing" if o.meta["speaker"] == "alice" else "speaking"})
                for segs in speakers.values() for o in segs]
    assert {g: len(v) for g, v in by_meta(segments, "style").items()} == {"singing": 6, "speaking": 6}
    assert by_meta(segments, "sex") == {}
    out = run_cross_condition(segments, config, quiet)
    assert out["language"] == {"values": ["en"], "matrix": None} and out["sex"] == {"values": [], "matrix": None}
    matrix = out["style"]["matrix"]
    assert out["style"]["values"] == ["singing", "speaking"] and set(matrix) == {"singing", "speaking"}
    held_out = cross_validate(by_meta(segments, "style")["singing"], config)["hmm"]
    assert matrix["singing"]["singing"] == {m: held_out[m] for m in ("nmse", "r", "paper_mse")}
    assert matrix["singing"]["speaking"] != matrix["speaking"]["speaking"]


# -- the report from hand-made results ------------------------------------------------------------
def summary(nmse, r, per_fap_r=None, per_fap_nmse=None, paper_mse=0.5):
    per_fap_r = per_fap_r or {f: r for f in ("51", "52", "59", "60")}
    per_fap_nmse = per_fap_nmse or {f: nmse for f in ("51", "52", "59", "60")}
    return {"paper_mse": paper_mse, "nmse": nmse, "r": r, "frames": 100,
            "per_fap": {f: {"mse": 1.0, "nmse": per_fap_nmse[f], "r": per_fap_r[f]} for f in per_fap_r}}


def pooled_run(nmse, r, per_speaker):
    return {"paper_mse": 0.5, "nmse": nmse, "r": r, "speakers": len(per_speaker),
            "per_speaker": {s: {"nmse": v, "r": r, "paper_mse": 0.5} for s, v in per_speaker.items()}}


def hand_made_results(a_r52=0.9):
    """Speaker a meets the target on FAP 51/52 (not on 59/60); speaker b meets none of it."""
    good = summary(0.6, 0.5, {"51": 0.85, "52": a_r52, "59": 0.1, "60": 0.15}, {"51": 0.3, "52": 0.2, "59": 1.0, "60": 1.0})
    return {
        "corpus": "c", "output": "out", "seconds": 1.0, "config": {"segment_s": 6.0, "folds": 4},
        "speakers": {"a": {"segments": 4, "minutes": 0.5}, "b": {"segments": 3, "minutes": 0.3}},
        "held_out": {
            "a": {"minutes": 0.5, "hmm": summary(0.7, 0.45), "hmm-posterior": good,
                  "gmm": summary(0.8, 0.4), "ridge": summary(0.8, 0.4), "neutral": summary(2.0, 0.0)},
            "b": {"minutes": 0.3, "hmm": summary(1.1, 0.2), "hmm-posterior": summary(1.2, 0.25),
                  "gmm": summary(0.8, 0.2), "ridge": summary(1.0, 0.2), "neutral": summary(2.0, 0.0)},
        },
        "cross_speaker": {"a": {"a": summary(0.7, 0.45), "b": summary(1.5, 0.1)},
                          "b": {"a": summary(1.4, 0.1), "b": summary(1.1, 0.2)}},
        "states": {"4": pooled_run(0.9, 0.3, {"a": 0.7, "b": 1.1}), "8": pooled_run(1.0, 0.35, {"a": 0.8, "b": 1.2})},
        "covariance": {"full": pooled_run(0.9, 0.3, {"a": 0.7, "b": 1.1}), "diag": pooled_run(1.0, 0.2, {"a": 0.8, "b": 1.0})},
        "decoder": {"viterbi, sigma=0.0": pooled_run(1.0, 0.3, {"a": 1, "b": 1}),
                    "viterbi, sigma=2.0": pooled_run(0.9, 0.3, {"a": 0.9, "b": 0.9})},
        "features": {"paper (4 dims)": {**pooled_run(0.9, 0.3, {"a": 0.7, "b": 1.1}), "dims": 4},
                     "rich (26 dims)": {**pooled_run(0.85, 0.3, {"a": 0.6, "b": 1.1}), "dims": 26}},
        "learning_curve": {"0.5": {"train_minutes": 0.1, "nmse": 1.0, "r": 0.2},
                           "1.0": {"train_minutes": 0.2, "nmse": 0.9, "r": 0.3}},
    }


def test_target_is_judged_on_faps_51_52_with_the_product_decoder():
    figures = target_figures(hand_made_results()["held_out"])
    a = figures["a"]
    assert a["system"] == "hmm-posterior"
    assert a["r"] == pytest.approx(0.875) and a["r_all_faps"] == 0.5  # 59/60 do not count
    assert a["nmse"] == pytest.approx(0.25) and a["gmm_nmse"] == pytest.approx(0.8)
    assert a["vs_gmm_percent"] == pytest.approx(100 * (0.25 / 0.8 - 1))
    verdict = target_verdict({"a": a})
    assert verdict["met"] == {"r": True, "nmse": True, "gmm": True}
    verdict = target_verdict(figures)  # the mean over both speakers misses all three
    assert verdict["means"]["r"] == pytest.approx((0.875 + 0.25) / 2)
    assert verdict["met"] == {"r": False, "nmse": False, "gmm": False}
    weaker_a = target_figures({"a": hand_made_results(a_r52=0.7)["held_out"]["a"]})  # r 0.775 on FAP 51/52
    assert target_verdict(weaker_a)["met"] == {"r": False, "nmse": True, "gmm": True}


def test_markdown_report_renders_the_target_and_computed_findings():
    text = render_markdown(hand_made_results())
    assert "| a | 0.5 | 0.850 | 0.900 | 0.875 | 0.500 | 0.250 | 0.800 | -69 % | 3 of 3 |" in text
    assert "| b | 0.3 | 0.250 | 0.250 | 0.250 | 0.250 | 1.200 | 0.800 | +50 % | 0 of 3 |" in text
    assert "- r >= 0.8 on FAP 51/52: **not met** (mean 0.562; per speaker 0.250 to 0.875)." in text
    assert "Posterior decoding beats the paper's Viterbi in NMSE for 1 of 2 speakers (NMSE change -14 % to +9 %)" in text
    assert "Full covariances beat diagonal ones in NMSE for 1 of 2 speakers" in text
    assert "rich (26 dims) beats paper (4 dims) in NMSE for 1 of 2 speakers" in text
    assert "lowest NMSE in 2 of 2 test-speaker columns" in text
    assert "NMSE from 1.000 to 0.900 (-10 %) and r from 0.200 to 0.300" in text and "from 6 to 12 s per speaker" in text
    assert "Why the target is missed: [`accuracy-analysis.md`](accuracy-analysis.md)" in text
    assert "HMM (posterior decoding) NMSE is 25 % lower than the GMM baseline's." in text
    assert "| hmm, Viterbi (paper) | 0.500 | 0.700 | 0.450 |" in text
    assert "`mouthpiece experiment --corpus c -o out`" in text


# -- the command end to end ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def experiment(tmp_path_factory):
    """`mouthpiece experiment --quick` on two synthetic speakers with 18 s each (enough for the
    speaker-dependent runs), written to a fresh folder."""
    root = tmp_path_factory.mktemp("experiment")
    corpus = root / "corpus"
    make_corpus(corpus, 3, seed=11, seconds=6.0, speaker="alice")
    make_corpus(corpus, 3, seed=12, seconds=6.0, speaker="bob", style="singing")  # two styles: Table 7
    out = root / "docs"
    assert main(["experiment", "--corpus", str(corpus), "-o", str(out), "--quick"]) == 0
    return out, json.loads((out / "results.json").read_text()), (out / "results.md").read_text()


SECTIONS = (
    "## Against the target",
    "### Computed from the tables below",
    "## Speakers",
    "## Held-out, speaker-dependent (paper Table 3), against the baselines",
    "## Cross-speaker (paper Table 4)",
    "## Across style (paper Table 7), all speakers",
    "## Across language, sex or style (paper Tables 5-7): too few groups in this corpus",
    "## Number of states (paper Table 8)",
    "## Covariance",
    "## Decoder and smoothing",
    "## Audio features",
    "## Learning curve",
)


def test_experiment_writes_every_section_in_order(experiment):
    _, results, text = experiment
    positions = [text.index(section) for section in SECTIONS]
    assert positions == sorted(positions)
    for speaker in ("alice", "bob"):
        assert f"### {speaker} (" in text and f"| {speaker} |" in text
    for states in ("4", "8", "16"):
        assert f"| {states} (2 speakers) |" in text
    for setting in ("viterbi, sigma=0.0", "posterior, sigma=4.0", "full", "diag"):
        assert f"| {setting} (2 speakers) |" in text
    assert text.count("**met**") + text.count("**not met**") == 3
    assert len(results["learning_curve"]) == 4 and "| training minutes per speaker | NMSE | r |" in text


def test_experiment_target_rows_quote_faps_51_52(experiment):
    _, results, text = experiment
    for speaker, res in results["held_out"].items():
        product = res["hmm-posterior"]["per_fap"]
        r = (product["51"]["r"] + product["52"]["r"]) / 2
        nmse = (product["51"]["nmse"] + product["52"]["nmse"]) / 2
        row = next(line for line in text.splitlines() if line.startswith(f"| {speaker} | {res['minutes']} | "))
        assert f"| {r:.3f} | {res['hmm-posterior']['r']:.3f} | {nmse:.3f} |" in row


def test_experiment_plots_are_valid_pngs(experiment):
    out, _, text = experiment
    for name in PLOTS:
        data = (out / name).read_bytes()
        assert data.startswith(PNG_SIGNATURE)
        with Image.open(out / name) as image:
            image.verify()
        with Image.open(out / name) as image:
            assert image.width >= 300 and image.height >= 200
        assert f"]({name})" in text


def test_results_md_is_rendered_from_results_json_alone(experiment):
    out, _, _ = experiment
    rendered = render_markdown(json.loads((out / "results.json").read_text()))
    assert rendered.encode() == (out / "results.md").read_bytes()


def test_feature_sets_are_evaluated_with_their_own_dimensions(experiment):
    _, results, text = experiment
    paper, rich = FeatureConfig.paper().n_features, FeatureConfig.rich().n_features
    assert paper != rich
    features = results["features"]
    assert list(features) == [f"paper ({paper} dims)", f"rich ({rich} dims)"]
    assert [run["dims"] for run in features.values()] == [paper, rich]
    assert all(run["speakers"] == 2 for run in features.values())
    assert features[f"paper ({paper} dims)"]["nmse"] != features[f"rich ({rich} dims)"]["nmse"]
    assert f"| rich ({rich} dims) (2 speakers) |" in text


def test_experiment_cross_speaker_diagonal_is_the_held_out_viterbi_figure(experiment):
    _, results, _ = experiment
    matrix = results["cross_speaker"]
    assert set(matrix) == set(results["held_out"]) == {"alice", "bob"}
    for speaker in matrix:
        assert set(matrix[speaker]) == {"alice", "bob"}
        assert matrix[speaker][speaker]["nmse"] == results["held_out"][speaker]["hmm"]["nmse"]


def test_experiment_refuses_a_corpus_without_enough_data_per_speaker(tmp_path, capsys):
    make_corpus(tmp_path / "c", 2, seed=1, seconds=3.0, speaker="carol")
    assert main(["experiment", "--corpus", str(tmp_path / "c"), "-o", str(tmp_path / "out"), "--quick"]) == 2
    assert "no speaker" in capsys.readouterr().err
