"""MAP adaptation of a joint HMM (mouthpiece.hmm.adapt.map_adapt)."""

from __future__ import annotations

import numpy as np
import pytest

from mouthpiece.errors import InputError, NotFittedError
from mouthpiece.hmm import JointHMM
from mouthpiece.hmm.adapt import map_adapt

N, D = 3, 4
ALL = ("means", "covars", "transmat")


def _true_model(shift: float = 0.0, seed: int = 0) -> JointHMM:
    rng = np.random.default_rng(seed)
    means = rng.normal(size=(N, D)) * 3.0 + shift
    covars = np.stack([np.eye(D) * 0.5 + 0.1] * N)
    transmat = np.full((N, N), 0.1) + np.eye(N) * 0.7
    return JointHMM.from_params(np.full(N, 1.0 / N), transmat, means, covars)


@pytest.fixture(scope="module")
def prior() -> JointHMM:
    X, _ = _true_model().sample(600, random_state=1)
    return JointHMM(n_states=N, n_iter=20, random_state=0).fit(X, [300, 300])


@pytest.fixture(scope="module")
def shifted() -> np.ndarray:
    return _true_model(shift=1.0).sample(400, random_state=2)[0]


def _params(m: JointHMM) -> dict:
    return {a: getattr(m, a) for a in ("startprob_", "transmat_", "weights_", "means_", "covars_")}


def test_infinite_relevance_returns_the_prior(prior, shifted):
    out = map_adapt(prior, shifted, relevance=np.inf, n_iter=3, adapt=ALL)
    for name, value in _params(prior).items():
        np.testing.assert_array_equal(getattr(out, name), value, err_msg=name)
    big = map_adapt(prior, shifted, relevance=1e12, n_iter=3, adapt=ALL)
    for name, value in _params(prior).items():
        np.testing.assert_allclose(getattr(big, name), value, atol=1e-8, err_msg=name)
    assert out is not prior and out.means_ is not prior.means_


def test_zero_relevance_one_iteration_is_one_ml_em_step(prior, shifted):
    out = map_adapt(prior, shifted, [150, 250], relevance=0.0, n_iter=1, adapt=ALL)
    ml = JointHMM(n_states=N, init="params", n_iter=1, tol=-1.0)
    for name, value in _params(prior).items():
        setattr(ml, name, value.copy())
    ml.fit(shifted, [150, 250])
    for name in ("startprob_", "transmat_", "means_", "covars_"):
        np.testing.assert_allclose(getattr(out, name), getattr(ml, name), rtol=1e-10, atol=1e-12, err_msg=name)
    assert not np.allclose(out.means_, prior.means_)  # the step did move something
    assert out.monitor_.history == pytest.approx([prior.score(shifted, [150, 250])])


def test_means_move_toward_the_shift_and_more_with_less_relevance(prior, shifted):
    moves = {}
    for tau in (0.0, 4.0, 64.0, 1024.0):
        out = map_adapt(prior, shifted, relevance=tau, n_iter=5, adapt=("means",))
        moves[tau] = float((out.means_ - prior.means_).mean())
        np.testing.assert_array_equal(out.covars_, prior.covars_)
        np.testing.assert_array_equal(out.transmat_, prior.transmat_)
    assert 0.8 < moves[0.0] < 1.2  # the data are shifted by +1 in every dimension
    assert moves[0.0] > moves[4.0] > moves[64.0] > moves[1024.0] > 0.0


def test_output_covariances_positive_definite_and_floored(prior, shifted):
    # a few duplicated frames: ML would give near-singular covariances
    few = np.repeat(shifted[:6], 5, axis=0)
    for tau in (0.0, 1.0, 16.0):
        out = map_adapt(prior, few, relevance=tau, n_iter=4, adapt=ALL)
        cov = out.covars_.reshape(-1, D, D)
        np.testing.assert_allclose(cov, cov.transpose(0, 2, 1), atol=1e-12)
        s = np.sqrt(out.ref_var_)
        lam = np.linalg.eigvalsh(cov / np.outer(s, s))
        assert lam.min() >= prior.covar_floor * (1 - 1e-9)
        np.testing.assert_allclose(out.transmat_.sum(axis=1), 1.0)
        np.testing.assert_allclose(out.startprob_.sum(), 1.0)
        np.testing.assert_array_equal(out.ref_var_, prior.ref_var_)


def test_adapted_model_is_a_usable_joint_hmm(prior, shifted):
    out = map_adapt(prior, shifted, relevance=16.0, n_iter=3, adapt=ALL)
    assert out.means_.shape == prior.means_.shape and out.n_states == prior.n_states
    assert out.score(shifted) > prior.score(shifted)  # adapted to these data
    avmap = out.split(2)
    assert avmap.predict(shifted[:, :2], method="posterior").shape == (len(shifted), D - 2)


def test_transitions_interpolate_between_prior_and_counts(prior, shifted):
    lo = map_adapt(prior, shifted, relevance=1.0, n_iter=2, adapt=("transmat",))
    hi = map_adapt(prior, shifted, relevance=1e4, n_iter=2, adapt=("transmat",))
    assert np.abs(hi.transmat_ - prior.transmat_).max() < np.abs(lo.transmat_ - prior.transmat_).max()
    np.testing.assert_array_equal(lo.means_, prior.means_)


def test_diag_model(shifted):
    X, _ = _true_model().sample(500, random_state=3)
    prior = JointHMM(n_states=N, covariance_type="diag", n_iter=10, random_state=0).fit(X)
    out = map_adapt(prior, shifted, relevance=8.0, n_iter=3, adapt=ALL)
    off = out.covars_.reshape(-1, D, D) * (1 - np.eye(D))
    assert np.all(off == 0) and out.covariance_type == "diag"
    assert (out.means_ - prior.means_).mean() > 0.3


def test_bad_arguments(prior, shifted):
    with pytest.raises(NotFittedError):
        map_adapt(JointHMM(n_states=N), shifted)
    with pytest.raises(InputError, match="relevance"):
        map_adapt(prior, shifted, relevance=-1.0)
    with pytest.raises(InputError, match="adapt"):
        map_adapt(prior, shifted, adapt=("mean",))
    with pytest.raises(InputError, match="n_iter"):
        map_adapt(prior, shifted, n_iter=-2)
    with pytest.raises(InputError, match="features"):
        map_adapt(prior, shifted[:, :3])


# ------------------------------------------------------------------ the leave-speaker-out evaluation


def test_leave_speaker_out_evaluation_scores_every_system(tmp_path):
    from corpus_factory import make_corpus

    from mouthpiece.eval.adaptation import AdaptationConfig, render_table, run_adaptation
    from mouthpiece.eval.experiments import ExperimentConfig, by_speaker, segment
    from mouthpiece.features import FeatureConfig
    from mouthpiece.training import load_corpus_observations

    make_corpus(tmp_path, 2, seed=5, seconds=6.0, speaker="alice")
    make_corpus(tmp_path, 2, seed=6, seconds=6.0, speaker="bob")
    speakers = by_speaker(segment(load_corpus_observations(tmp_path, FeatureConfig.paper()), 3.0, 100.0))
    config = AdaptationConfig(
        experiment=ExperimentConfig(n_states=4, n_iter=5, folds=2, method="posterior"),
        relevances=(0.0, np.inf), adapt_iter=2, pooled_gmm=False,
    )
    res = run_adaptation(speakers, ["alice"], config, log=lambda m: None)
    systems = config.systems()
    assert systems == ["si", "sd-hmm", "sd-gmm", "map-means-tau0", "map-means-tauinf", "map-all-tau0", "map-all-tauinf"]
    frames = sum(len(o) for o in speakers["alice"])
    assert all(res["alice"][s]["frames"] == frames for s in systems)
    # infinite relevance is the SI model itself
    assert res["alice"]["map-all-tauinf"]["nmse"] == pytest.approx(res["alice"]["si"]["nmse"])
    assert res["mean"]["si"]["nmse"] == res["alice"]["si"]["nmse"]
    assert "| map-all-tau0 |" in render_table(res, ["alice"], systems)
    with pytest.raises(InputError, match="carol"):
        run_adaptation(speakers, ["carol"], config)
