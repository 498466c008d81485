"""JointHMM against hmmlearn, parameter recovery, covariance floor, monitor, validation, persistence."""

from __future__ import annotations

import io
import itertools
import warnings

import numpy as np
import pytest

from mouthpiece.errors import InputError, ModelError, NotFittedError
from mouthpiece.hmm import ConvergenceMonitor, ConvergenceWarning, JointHMM

hmmlearn_hmm = pytest.importorskip("hmmlearn.hmm")


def known_model(rng, N=4, D=3, sep=3.0, stay=0.8, covariance_type="full"):
    means = rng.normal(0, sep, size=(N, D))
    A = rng.normal(size=(N, D, D)) * 0.4
    covars = A @ A.transpose(0, 2, 1) + 0.5 * np.eye(D)
    if covariance_type == "diag":
        covars = np.diagonal(covars, axis1=1, axis2=2)[..., None] * np.eye(D)
    transmat = np.full((N, N), (1 - stay) / (N - 1))
    np.fill_diagonal(transmat, stay)
    return JointHMM.from_params(np.full(N, 1 / N), transmat, means, covars,
                                covariance_type=covariance_type)


def sample_sequences(model, rng, n_seq, length):
    seqs = [model.sample(length, rng) for _ in range(n_seq)]
    return (np.concatenate([x for x, _ in seqs]), np.full(n_seq, length),
            np.concatenate([s for _, s in seqs]))


def perturbed_start(truth, rng):
    """Starting parameters near (not at) the truth, identical for both libraries."""
    N, D = truth.state_means_.shape
    startprob = rng.dirichlet(np.ones(N) * 5)
    transmat = rng.dirichlet(np.ones(N) * 5, size=N)
    means = truth.state_means_ + rng.normal(0, 0.5, size=(N, D))
    covars = truth.state_covars_ * rng.uniform(0.7, 1.5, size=(N, 1, 1))
    return startprob, transmat, means, covars


def hmmlearn_ml(covariance_type, implementation, n_iter=1):
    """hmmlearn GaussianHMM configured so that its M-step is plain maximum likelihood."""
    return hmmlearn_hmm.GaussianHMM(
        n_components=1,  # replaced below
        covariance_type=covariance_type,
        n_iter=n_iter,
        tol=-np.inf,
        min_covar=1e-300,  # only used if a covariance is not PD, which does not happen here
        startprob_prior=1.0,  # Dirichlet(1): no pseudo-counts
        transmat_prior=1.0,
        means_prior=0.0,
        means_weight=0.0,
        covars_prior=0.0,
        # full: denominator max(covars_weight - D, 0) + post ; diag: max(covars_weight - 1, 0) + post
        covars_weight=0.0 if covariance_type == "full" else 1.0,
        params="stmc",
        init_params="",
        implementation=implementation,
    )


@pytest.mark.parametrize("covariance_type", ["full", "diag"])
@pytest.mark.parametrize("implementation", ["log", "scaling"])
def test_one_em_iteration_equals_hmmlearn(rng, covariance_type, implementation):
    truth = known_model(rng, covariance_type=covariance_type)
    X, lengths, _ = sample_sequences(truth, rng, 6, 150)
    sp, tm, mu, cv = perturbed_start(truth, rng)
    ours = JointHMM.from_params(sp, tm, mu, cv, covariance_type=covariance_type, n_iter=1)
    ours.fit(X, lengths)
    ref = hmmlearn_ml(covariance_type, implementation)
    ref.n_components = len(sp)
    ref.startprob_, ref.transmat_, ref.means_ = sp, tm, mu
    ref.covars_ = cv if covariance_type == "full" else np.diagonal(cv, axis1=1, axis2=2)
    ref.fit(X, lengths)
    rel = dict(rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(ours.startprob_, ref.startprob_, **rel)
    np.testing.assert_allclose(ours.transmat_, ref.transmat_, **rel)
    np.testing.assert_allclose(ours.state_means_, ref.means_, **rel)
    np.testing.assert_allclose(ours.state_covars_, ref.covars_, **rel)
    np.testing.assert_allclose(ours.monitor_.history[0], ref.monitor_.history[0], rtol=1e-9)
    # the updated models agree on scoring and decoding too
    np.testing.assert_allclose(ours.score(X, lengths), ref.score(X, lengths), rtol=1e-9)
    lp, states = ours.decode(X, lengths)
    ref_lp, ref_states = ref.decode(X, lengths)
    np.testing.assert_allclose(lp, ref_lp, rtol=1e-9)
    np.testing.assert_array_equal(states, ref_states)
    np.testing.assert_allclose(ours.predict_proba(X, lengths), ref.predict_proba(X, lengths), atol=1e-8)


def test_several_iterations_track_hmmlearn(rng):
    truth = known_model(rng, N=3, D=2)
    X, lengths, _ = sample_sequences(truth, rng, 5, 100)
    sp, tm, mu, cv = perturbed_start(truth, rng)
    ours = JointHMM.from_params(sp, tm, mu, cv, n_iter=8, tol=-1.0).fit(X, lengths)
    ref = hmmlearn_ml("full", "scaling", n_iter=8)
    ref.n_components = 3
    ref.startprob_, ref.transmat_, ref.means_, ref.covars_ = sp, tm, mu, cv
    ref.fit(X, lengths)
    assert len(ours.monitor_.history) == 8
    np.testing.assert_allclose(ours.monitor_.history, ref.monitor_.history, rtol=1e-9)
    np.testing.assert_allclose(ours.state_covars_, ref.covars_, rtol=1e-5, atol=1e-10)


def best_permutation(true_means, est_means):
    n = len(true_means)
    perms = list(itertools.permutations(range(n)))
    cost = [np.sum((true_means - est_means[list(p)]) ** 2) for p in perms]
    return list(perms[int(np.argmin(cost))])


@pytest.mark.parametrize("covariance_type", ["full", "diag"])
def test_recovers_known_model(rng, covariance_type):
    truth = JointHMM.from_params(
        np.array([0.5, 0.3, 0.2]),
        np.array([[0.9, 0.05, 0.05], [0.1, 0.8, 0.1], [0.05, 0.15, 0.8]]),
        np.array([[0.0, 0.0], [6.0, 0.0], [0.0, 6.0]]),
        np.array([[[1.0, 0.3], [0.3, 0.5]], [[0.6, 0.0], [0.0, 0.6]], [[0.8, -0.2], [-0.2, 1.2]]])
        if covariance_type == "full" else np.array([[1.0, 0.5], [0.6, 0.6], [0.8, 1.2]]),
        covariance_type=covariance_type,
    )
    X, lengths, states = sample_sequences(truth, rng, 40, 150)
    model = JointHMM(3, covariance_type=covariance_type, n_iter=50, random_state=3).fit(X, lengths)
    p = best_permutation(truth.state_means_, model.state_means_)
    np.testing.assert_allclose(model.state_means_[p], truth.state_means_, atol=0.1)
    np.testing.assert_allclose(model.state_covars_[p], truth.state_covars_, atol=0.15)
    # well separated states: the estimate is the sample covariance given the true states
    for i in range(3):
        emp = np.cov(X[states == i].T, bias=True)
        if covariance_type == "diag":
            emp = np.diag(np.diag(emp))
        np.testing.assert_allclose(model.state_covars_[p][i], emp, atol=0.03)
    np.testing.assert_allclose(model.transmat_[np.ix_(p, p)], truth.transmat_, atol=0.03)
    np.testing.assert_allclose(model.startprob_[p], truth.startprob_, atol=0.2)
    hist = np.array(model.monitor_.history)
    assert np.all(np.diff(hist) >= -1e-8 * np.abs(hist[1:]))
    assert model.score(X, lengths) >= truth.score(X, lengths) - 1e-6 * abs(truth.score(X, lengths))


def test_gaussian_mixture_states_fit_better_than_single(rng):
    # each state emits a two-component mixture
    N, D = 2, 2
    comp_means = np.array([[[0, 0], [4, 0]], [[0, 8], [4, 8]]], dtype=float)
    truth = JointHMM.from_params(
        np.array([0.5, 0.5]), np.array([[0.9, 0.1], [0.1, 0.9]]), comp_means,
        np.broadcast_to(0.3 * np.eye(D), (N, 2, D, D)), np.full((N, 2), 0.5),
    )
    X, lengths, _ = sample_sequences(truth, rng, 10, 100)
    mix = JointHMM(2, n_mix=2, n_iter=30, random_state=0).fit(X, lengths)
    single = JointHMM(2, n_mix=1, n_iter=30, random_state=0).fit(X, lengths)
    assert mix.means_.shape == (2, 2, 2) and mix.covars_.shape == (2, 2, 2, 2)
    np.testing.assert_allclose(mix.weights_.sum(axis=1), 1.0)
    assert mix.score(X, lengths) > single.score(X, lengths) + 100
    hist = np.array(mix.monitor_.history)
    assert np.all(np.diff(hist) >= -1e-8 * np.abs(hist[1:]))
    found = np.sort(mix.means_.reshape(4, 2), axis=0)
    np.testing.assert_allclose(found, np.sort(comp_means.reshape(4, 2), axis=0), atol=0.15)
    with pytest.raises(ModelError, match="n_mix == 1"):
        mix.state_means_


# ---------------------------------------------------------------------------- covariance floor


def degenerate_data(rng):
    base = rng.normal(size=(30, 3))
    X = np.repeat(base, 4, axis=0)  # every frame duplicated 4 times
    X = np.column_stack([X, np.full(len(X), 5.0)])  # a constant feature
    X[:7] = X[0]  # a block of identical frames
    return X


@pytest.mark.parametrize("covariance_type", ["full", "diag"])
def test_covariance_floor_keeps_degenerate_data_positive_definite(rng, covariance_type):
    X = degenerate_data(rng)
    model = JointHMM(12, covariance_type=covariance_type, n_iter=15, random_state=0).fit(X)
    covs = model.covars_.reshape(-1, 4, 4)
    assert np.all(np.isfinite(covs)) and np.all(np.isfinite(model.means_))
    np.linalg.cholesky(covs)  # raises if any is not PD
    s = np.sqrt(model.ref_var_)
    lam = np.linalg.eigvalsh(covs / np.outer(s, s))
    assert lam.min() >= model.covar_floor * (1 - 1e-9)
    assert np.isfinite(model.score(X))
    assert np.isfinite(model.decode(X)[0])


def test_single_frame_states_stay_positive_definite():
    X = np.array([[0.0, 1.0], [5.0, 1.0], [10.0, 1.0], [15.0, 1.0]])
    model = JointHMM(4, n_iter=5, random_state=0).fit(X)
    np.linalg.cholesky(model.state_covars_)
    assert np.isfinite(model.score(X))


def test_hmmlearn_leaves_singular_covariances_on_the_same_data(rng):
    """Motivation for the floor: hmmlearn's plain-ML M-step is singular on a constant feature."""
    X = degenerate_data(rng)
    ours = JointHMM(12, n_iter=1, random_state=0).fit(X)
    ref = hmmlearn_ml("full", "log")
    ref.n_components = 12
    ref.startprob_, ref.transmat_ = ours.startprob_.copy(), ours.transmat_.copy()
    ref.means_, ref.covars_ = ours.state_means_.copy(), ours.state_covars_.copy()
    try:
        ref.fit(X)
        lam = np.linalg.eigvalsh(ref.covars_)
        singular = lam.min() <= 1e-12 * lam.max()
    except (ValueError, np.linalg.LinAlgError):
        singular = True
    assert singular


# ---------------------------------------------------------------------------- monitor


def test_monitor_warns_when_likelihood_falls():
    mon = ConvergenceMonitor(tol=1e-3, n_iter=10)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mon.report(-100.0)
        mon.report(-90.0)
        mon.report(-90.0 - 1e-12)  # round-off: no warning
    assert not mon.converged or mon.history[-1] - mon.history[-2] < 1e-3
    with pytest.warns(ConvergenceWarning, match=r"fell at EM iteration 4: -95\.0+ < -90\.0+"):
        mon.report(-95.0)
    assert mon.converged  # a fall also stops EM
    assert mon.history == [-100.0, -90.0, -90.0 - 1e-12, -95.0]


def test_monitor_convergence_rules():
    mon = ConvergenceMonitor(tol=0.5, n_iter=3)
    mon.report(-10.0)
    assert not mon.converged
    mon.report(-5.0)
    assert not mon.converged
    mon.report(-4.9)
    assert mon.converged
    mon = ConvergenceMonitor(tol=0.0, n_iter=2)
    mon.report(1.0)
    mon.report(2.0)
    assert mon.converged  # n_iter reached


def test_fit_reports_progress_and_stops_on_tol(rng):
    truth = known_model(rng, N=3, D=2)
    X, lengths, _ = sample_sequences(truth, rng, 4, 100)
    calls = []
    model = JointHMM(3, n_iter=200, tol=1e-2, random_state=0,
                     progress=lambda i, ll: calls.append((i, ll))).fit(X, lengths)
    assert [i for i, _ in calls] == list(range(1, len(calls) + 1))
    assert [ll for _, ll in calls] == model.monitor_.history
    assert len(calls) < 200
    assert model.monitor_.history[-1] - model.monitor_.history[-2] < 1e-2


def test_fit_is_reproducible_with_random_state(rng):
    truth = known_model(rng, N=3, D=2)
    X, lengths, _ = sample_sequences(truth, rng, 3, 80)
    a = JointHMM(3, n_iter=5, random_state=7).fit(X, lengths)
    b = JointHMM(3, n_iter=5, random_state=7).fit(X, lengths)
    np.testing.assert_array_equal(a.means_, b.means_)
    np.testing.assert_array_equal(a.covars_, b.covars_)


def test_sample_statistics(rng):
    truth = known_model(rng, N=2, D=2, stay=0.95)
    X, states = truth.sample(4000, random_state=1)
    assert X.shape == (4000, 2) and states.shape == (4000,)
    for i in range(2):
        np.testing.assert_allclose(X[states == i].mean(axis=0), truth.state_means_[i], atol=0.12)
    stays = np.mean(states[1:] == states[:-1])
    assert abs(stays - 0.95) < 0.02


# ---------------------------------------------------------------------------- persistence


@pytest.mark.parametrize("covariance_type", ["full", "diag"])
def test_to_arrays_round_trip_without_pickle(rng, covariance_type):
    truth = known_model(rng, N=3, D=2, covariance_type=covariance_type)
    X, lengths, _ = sample_sequences(truth, rng, 3, 60)
    model = JointHMM(3, covariance_type=covariance_type, n_iter=4, random_state=11).fit(X, lengths)
    buf = io.BytesIO()
    np.savez(buf, **model.to_arrays())
    buf.seek(0)
    with np.load(buf, allow_pickle=False) as d:
        back = JointHMM.from_arrays(d)
    assert (back.n_states, back.covariance_type, back.random_state) == (3, covariance_type, 11)
    for name in ("startprob_", "transmat_", "weights_", "means_", "covars_", "ref_var_"):
        np.testing.assert_array_equal(getattr(back, name), getattr(model, name))
    assert back.score(X, lengths) == model.score(X, lengths)
    assert back.monitor_.history == model.monitor_.history


def test_from_arrays_rejects_bad_models(rng):
    truth = known_model(rng, N=3, D=2)
    d = truth.to_arrays()
    bad = dict(d, transmat=d["transmat"] * 2)
    with pytest.raises(ModelError, match="transmat_ must sum to 1 along axis 1"):
        JointHMM.from_arrays(bad)
    bad = dict(d, covars=-d["covars"])
    with pytest.raises(ModelError, match="not symmetric positive-definite"):
        JointHMM.from_arrays(bad)
    bad = {k: v for k, v in d.items() if k != "means"}
    with pytest.raises(ModelError, match=r"missing keys \['means'\]"):
        JointHMM.from_arrays(bad)
    bad = dict(d, means=d["means"][:2])
    with pytest.raises(ModelError, match="means_ has N=2, expected 3"):
        JointHMM.from_arrays(bad)


# ---------------------------------------------------------------------------- validation


@pytest.fixture
def fitted(rng):
    truth = known_model(rng, N=3, D=2)
    X, lengths, _ = sample_sequences(truth, rng, 2, 50)
    return JointHMM(3, n_iter=2, random_state=0).fit(X, lengths)


def test_validation_messages(fitted):
    m = fitted
    with pytest.raises(InputError, match=r"X must be 2-D \(n_frames, n_features\), got shape \(10,\)"):
        m.score(np.zeros(10))
    with pytest.raises(InputError, match=r"X has 3 features, the model expects 2"):
        m.score(np.zeros((10, 3)))
    X = np.zeros((10, 2))
    X[4, 1] = np.nan
    with pytest.raises(InputError, match=r"X contains NaN at frame 4, feature 1"):
        m.decode(X)
    X[4, 1] = np.inf
    with pytest.raises(InputError, match=r"X contains inf at frame 4, feature 1"):
        m.fit(X)
    with pytest.raises(InputError, match=r"lengths sum to 9, but X has 10 frames"):
        m.score(np.zeros((10, 2)), [4, 5])
    with pytest.raises(InputError, match=r"lengths must be positive, got 0 at index 1"):
        m.score(np.zeros((10, 2)), [10, 0])
    with pytest.raises(InputError, match=r"X has no frames"):
        m.score(np.zeros((0, 2)))
    with pytest.raises(InputError, match=r"too few frames for the model: got 5 frames, need at least "
                                         r"n_states \* n_mix = 16"):
        JointHMM(8, n_mix=2).fit(np.random.default_rng(0).normal(size=(5, 2)))


@pytest.mark.parametrize("kwargs,message", [
    ({"n_states": 0}, r"n_states must be an integer >= 1, got 0"),
    ({"n_states": 2.5}, r"n_states must be an integer >= 1, got 2\.5"),
    ({"covariance_type": "tied"}, r"covariance_type must be one of \('full', 'diag'\), got 'tied'"),
    ({"n_mix": 0}, r"n_mix must be an integer >= 1, got 0"),
    ({"tol": float("nan")}, r"tol must be a finite number, got nan"),
    ({"covar_floor": 0.0}, r"covar_floor must be > 0, got 0\.0"),
    ({"init": "random"}, r"init must be one of \('kmeans', 'params'\), got 'random'"),
])
def test_hyperparameter_validation(kwargs, message):
    X = np.random.default_rng(0).normal(size=(50, 2))
    with pytest.raises(InputError, match=message):
        JointHMM(**{"n_states": 2, **kwargs}).fit(X)


def test_not_fitted():
    with pytest.raises(NotFittedError, match="not fitted yet"):
        JointHMM().score(np.zeros((4, 2)))


def test_scatter_fallback_for_large_inputs_gives_same_em_step(rng, monkeypatch):
    import mouthpiece.hmm.model as model_module

    truth = known_model(rng, N=3, D=3)
    X, lengths, _ = sample_sequences(truth, rng, 3, 80)
    a = JointHMM(3, n_iter=3, random_state=1).fit(X, lengths)
    monkeypatch.setattr(model_module, "_SCATTER_MAX_ELEMENTS", 10)
    b = JointHMM(3, n_iter=3, random_state=1).fit(X, lengths)
    np.testing.assert_allclose(b.covars_, a.covars_, rtol=1e-10)
    np.testing.assert_allclose(b.monitor_.history, a.monitor_.history, rtol=1e-12)


def test_log_parameter_views(fitted):
    np.testing.assert_allclose(np.exp(fitted.log_startprob_), fitted.startprob_, rtol=1e-13)
    np.testing.assert_allclose(np.exp(fitted.log_transmat_), fitted.transmat_, rtol=1e-13)
    np.testing.assert_array_equal(fitted.log_weights_, np.zeros((3, 1)))
