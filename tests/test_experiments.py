"""Experiment building blocks: segmentation, folds, cross-validation, sweeps, report rendering."""

from __future__ import annotations

import numpy as np
import pytest

from corpus_factory import make_corpus
from mouthpiece.corpus import Observations
from mouthpiece.errors import InputError
from mouthpiece.eval.experiments import ExperimentConfig, by_speaker, cross_validate, folds_of, run_sweep, segment
from mouthpiece.eval.report import render_markdown
from mouthpiece.features import FeatureConfig
from mouthpiece.training import load_corpus_observations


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
    root = tmp_path_factory.mktemp("exp")
    make_corpus(root, 3, seed=5, seconds=6.0, speaker="alice")
    observations = load_corpus_observations(root, FeatureConfig.paper())
    return by_speaker(segment(observations, 3.0, 100.0))


def test_cross_validation_scores_every_system(speakers):
    config = ExperimentConfig(n_states=6, n_iter=10, folds=3)
    res = cross_validate(speakers["alice"], config, ("hmm", "hmm-posterior", "neutral", "gmm"))
    assert res["hmm-posterior"]["frames"] == res["hmm"]["frames"]
    assert res["hmm"]["frames"] == sum(len(o) for o in speakers["alice"])
    assert res["neutral"]["r"] == 0.0 and res["neutral"]["nmse"] >= 1.0
    assert res["hmm"]["nmse"] < res["neutral"]["nmse"]


def test_sweep_reports_each_value(speakers):
    config = ExperimentConfig(n_states=4, n_iter=5, folds=2)
    res = run_sweep(speakers, config, "covariance_type", ("full", "diag"), log=lambda m: None)
    assert set(res) == {"full", "diag"} and all(0 <= v["nmse"] for v in res.values())


def test_markdown_report_renders():
    row = {"paper_mse": 0.1, "nmse": 0.3, "r": 0.8}
    results = {
        "corpus": "c", "seconds": 1.0, "speakers": {"a": {"segments": 2, "minutes": 0.1}},
        "held_out": {"a": {"minutes": 0.1, "hmm": row, "gmm": {**row, "nmse": 0.5}, "ridge": row, "neutral": row}},
        "cross_speaker": {"a": {"a": row}}, "states": {"4": row}, "covariance": {"full": row},
        "decoder": {"viterbi": row}, "features": {"paper": row}, "learning_curve": {"1.0": {"train_minutes": 1, "nmse": 0.3, "r": 0.8}},
    }
    text = render_markdown(results)
    assert "HMM (Viterbi decoding) NMSE is 40 % lower than the GMM baseline's." in text
    assert "| hmm, Viterbi (paper) | 0.100 | 0.300 | 0.800 |" in text
