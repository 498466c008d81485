"""Corpus -> training -> synthesis -> evaluation on a synthetic corpus with a known relation."""

from __future__ import annotations

import numpy as np
import pytest

from corpus_factory import make_corpus
from mouthpiece.corpus import align, list_corpus, load_observations
from mouthpiece.errors import InputError
from mouthpiece.eval import evaluate_baselines, evaluate_hmm, nmse, paper_mse, pearson
from mouthpiece.features import FeatureConfig
from mouthpiece.synth import SynthesisOptions, gaussian_kernel, smooth
from mouthpiece.training import TrainOptions, fit_hmm, load_corpus_observations


@pytest.fixture(scope="module")
def corpora(tmp_path_factory):
    root = tmp_path_factory.mktemp("corpus")
    return make_corpus(root / "train", 8, seed=1), make_corpus(root / "test", 3, seed=2)


@pytest.fixture(scope="module")
def trained(corpora):
    config = FeatureConfig.paper()
    train = load_corpus_observations(corpora[0], config)
    test = load_corpus_observations(corpora[1], config)
    hmm = fit_hmm(train, TrainOptions(n_states=8, n_iter=30, random_state=0))
    return config, train, test, hmm


def test_corpus_listing_and_alignment(corpora):
    utterances = list_corpus(corpora[0])
    assert len(utterances) == 8 and utterances[0].speaker == "synth"
    obs = load_observations(utterances[0], FeatureConfig.paper())
    assert obs.audio.shape[1] == 4 and obs.visual.shape[1] == 4
    assert abs(len(obs) - 300) <= 1  # 3 s at 100 frames/s
    assert obs.joint.shape == (len(obs), 8)


def test_length_mismatch_is_refused():
    config = FeatureConfig.paper()
    with pytest.raises(InputError, match="audio lasts 3.00 s but the FAP track 2.00 s"):
        align(np.zeros((300, 4)), np.zeros((50, 4)), 25.0, config, "u1")


def test_corpus_errors(tmp_path):
    with pytest.raises(InputError, match="not found"):
        list_corpus(tmp_path / "missing")
    with pytest.raises(InputError, match="holds no utterances"):
        list_corpus(tmp_path)
    (tmp_path / "a.fap.csv").write_text("time_s,fap51\n0,0\n")
    with pytest.raises(InputError, match="has no audio a.wav"):
        list_corpus(tmp_path)


def test_too_few_frames_for_the_states(trained):
    _, train, _, _ = trained
    short = [train[0]]
    with pytest.raises(InputError, match="too few to train 512 states"):
        fit_hmm(short, TrainOptions(n_states=512))


def test_hmm_learns_the_mapping_and_beats_the_baselines(trained):
    _, train, test, hmm = trained
    avmap = hmm.split(4)
    results = {m: evaluate_hmm(avmap, test, SynthesisOptions(method=m)) for m in ("viterbi", "posterior")}
    baselines = evaluate_baselines(train, test)
    for method, res in results.items():
        overall = res["overall"]
        assert overall["r"] > 0.8, (method, overall)
        assert overall["nmse"] < baselines["neutral"]["overall"]["nmse"]
        assert overall["nmse"] < baselines["ridge"]["overall"]["nmse"]
    assert baselines["neutral"]["overall"]["nmse"] >= 1.0
    # every utterance is reported
    assert set(results["viterbi"]["utterances"]) == {o.name for o in test}


def test_metrics_on_known_values():
    truth = np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]])
    assert paper_mse(truth, truth) == 0
    np.testing.assert_allclose(pearson(truth, 2 * truth + 1), [1.0, 1.0])
    np.testing.assert_allclose(nmse(truth, np.zeros_like(truth)), (truth**2).mean(0) / truth.var(0))
    assert paper_mse(truth, truth + 1024) == pytest.approx(100.0)


def test_smoothing_kernel_is_bounded_and_normalised():
    k = gaussian_kernel(2.0)
    assert len(k) == 11 and k.sum() == pytest.approx(1.0) and k.argmax() == 5
    x = np.zeros((21, 1))
    x[10] = 1
    np.testing.assert_allclose(smooth(x, 2.0)[5:16, 0], k)
    np.testing.assert_allclose(smooth(np.ones((7, 2)), 3.0), 1.0)
    np.testing.assert_allclose(smooth(x, 0.0), x)
