"""Audio sub-HMM and the conditional-mean (state -> FAP) mapping, paper Fig. 4-5."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.stats import multivariate_normal

from mouthpiece.errors import InputError
from mouthpiece.hmm import AudioVisualMap, JointHMM, conditional_gains, conditional_mean, kernels


def random_spd(rng, d):
    a = rng.normal(size=(d, d))
    return a @ a.T + 0.3 * np.eye(d)


def test_conditional_mean_closed_form_2d():
    mean = np.array([1.0, 2.0])
    cov = np.array([[2.0, 0.6], [0.6, 1.0]])
    a = np.array([[1.0], [3.0], [-1.0]])
    v = conditional_mean(a, mean, cov)
    np.testing.assert_allclose(v[:, 0], 2.0 + 0.3 * (a[:, 0] - 1.0), rtol=1e-14)
    np.testing.assert_allclose(conditional_mean(np.array([3.0]), mean, cov), [2.6], rtol=1e-14)


def test_conditional_mean_is_argmax_of_joint_density_slice(rng):
    """Paper: o_v = argmax_v N(a, v; mu, U | a = o_a); checked by numerical optimisation."""
    na, nv = 3, 2
    mean = rng.normal(size=na + nv)
    cov = random_spd(rng, na + nv)
    dist = multivariate_normal(mean, cov)
    for _ in range(3):
        a = rng.normal(size=na) * 2
        res = minimize(lambda v: -dist.logpdf(np.concatenate([a, v])), x0=np.zeros(nv),
                       method="BFGS", options={"gtol": 1e-10})
        np.testing.assert_allclose(conditional_mean(a, mean, cov), res.x, atol=1e-5)


def test_conditional_gains_batch_matches_single(rng):
    means = rng.normal(size=(4, 5))
    covs = np.stack([random_spd(rng, 5) for _ in range(4)])
    gains, offsets = conditional_gains(means, covs, 2)
    assert gains.shape == (4, 3, 2) and offsets.shape == (4, 3)
    a = rng.normal(size=(6, 2))
    for k in range(4):
        np.testing.assert_allclose(offsets[k] + a @ gains[k].T, conditional_mean(a, means[k], covs[k]),
                                   rtol=1e-12)


def joint_model(rng, N=3, na=2, nv=2, covariance_type="full"):
    D = na + nv
    means = rng.normal(0, 3, size=(N, D))
    covs = np.stack([random_spd(rng, D) for _ in range(N)])
    transmat = np.full((N, N), 0.1 / (N - 1))
    np.fill_diagonal(transmat, 0.9)
    return JointHMM.from_params(np.full(N, 1 / N), transmat, means, covs, covariance_type=covariance_type)


def test_split_extracts_audio_block_with_same_structure(rng):
    model = joint_model(rng)
    av = model.split(2)
    assert isinstance(av, AudioVisualMap) and (av.n_audio, av.n_visual) == (2, 2)
    a = av.audio_hmm
    np.testing.assert_array_equal(a.startprob_, model.startprob_)
    np.testing.assert_array_equal(a.transmat_, model.transmat_)
    np.testing.assert_array_equal(a.means_, model.means_[:, :, :2])
    np.testing.assert_array_equal(a.covars_, model.covars_[:, :, :2, :2])
    # the audio HMM's likelihood is the joint density marginalised over the visual block
    A = rng.normal(size=(5, 2))
    lp = kernels.log_gaussian_full(A, a.state_means_, a.state_covars_)
    for i in range(3):
        ref = multivariate_normal(model.state_means_[i, :2], model.state_covars_[i, :2, :2]).logpdf(A)
        np.testing.assert_allclose(lp[:, i], ref, rtol=1e-12)


def test_viterbi_prediction_is_conditional_mean_of_decoded_state(rng):
    model = joint_model(rng)
    av = model.split(2)
    X, _ = model.sample(60, rng)
    A = X[:, :2]
    _, states = av.decode_audio(A)
    V = av.predict(A, method="viterbi")
    ref = np.stack([conditional_mean(A[t], model.state_means_[s], model.state_covars_[s])
                    for t, s in enumerate(states)])
    np.testing.assert_allclose(V, ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(av.visual_for_states(A, states), V, rtol=1e-12)


def test_posterior_prediction_weights_state_conditional_means(rng):
    model = joint_model(rng)
    av = model.split(2)
    X, _ = model.sample(40, rng)
    A = X[:, :2]
    gamma = av.posteriors_audio(A)
    np.testing.assert_allclose(gamma, av.audio_hmm.predict_proba(A), rtol=1e-12)
    V = av.predict(A, method="posterior")
    ref = sum(gamma[:, [i]] * conditional_mean(A, model.state_means_[i], model.state_covars_[i])
              for i in range(3))
    np.testing.assert_allclose(V, ref, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(av.visual_for_posteriors(A, gamma), V, rtol=1e-12)


def test_posterior_decoder_equals_viterbi_when_posteriors_are_one_hot(rng):
    # far-apart states and sticky transitions: posteriors are one-hot to machine precision
    model = joint_model(rng)
    model.means_ = model.means_ * 50
    av = model.split(2)
    X, _ = model.sample(50, rng)
    A = X[:, :2]
    gamma = av.posteriors_audio(A)
    assert np.all(gamma.max(axis=1) > 1 - 1e-12)
    np.testing.assert_allclose(av.predict(A, method="posterior"), av.predict(A, method="viterbi"),
                               rtol=1e-9, atol=1e-9)
    # and by construction for any A: one-hot weights reproduce the Viterbi decoder
    _, states = av.decode_audio(A)
    onehot = np.eye(3)[states]
    np.testing.assert_allclose(av.visual_for_posteriors(A, onehot), av.visual_for_states(A, states),
                               rtol=1e-12)


def test_diag_model_maps_to_visual_means(rng):
    model = joint_model(rng, covariance_type="diag")
    av = model.split(2)
    A = rng.normal(size=(10, 2))
    _, states = av.decode_audio(A)
    np.testing.assert_allclose(av.predict(A), model.state_means_[states, 2:], rtol=1e-12)


def test_mixture_mapping_weights_components_by_audio_responsibility(rng):
    N, M, na, nv = 2, 2, 2, 1
    D = na + nv
    means = rng.normal(0, 3, size=(N, M, D))
    covs = np.stack([np.stack([random_spd(rng, D) for _ in range(M)]) for _ in range(N)])
    weights = np.array([[0.3, 0.7], [0.6, 0.4]])
    model = JointHMM.from_params(np.array([0.5, 0.5]), np.array([[0.8, 0.2], [0.3, 0.7]]),
                                 means, covs, weights)
    av = model.split(na)
    A = rng.normal(0, 3, size=(20, na))
    _, states = av.decode_audio(A)
    V = av.predict(A, method="viterbi")
    for t, s in enumerate(states):
        dens = np.array([weights[s, m] * multivariate_normal(means[s, m, :na], covs[s, m, :na, :na]).pdf(A[t])
                         for m in range(M)])
        r = dens / dens.sum()
        ref = sum(r[m] * conditional_mean(A[t], means[s, m], covs[s, m]) for m in range(M))
        np.testing.assert_allclose(V[t], ref, rtol=1e-9)
    Vp = av.predict(A, method="posterior")
    assert Vp.shape == (20, nv) and np.all(np.isfinite(Vp))


def test_fitted_model_maps_audio_to_visual(rng):
    """End to end on synthetic data: visual = linear function of audio within each state."""
    N, T = 3, 3000
    truth = joint_model(rng, N=N, na=2, nv=2)
    X, _ = truth.sample(T, rng)
    model = JointHMM(N, n_iter=30, random_state=0).fit(X)
    av = model.split(2)
    V_true = X[:, 2:]
    for method in ("viterbi", "posterior"):
        V = av.predict(X[:, :2], method=method)
        err = np.mean((V - V_true) ** 2) / np.var(V_true)
        assert err < 0.5, (method, err)


def test_mapping_validation(rng):
    model = joint_model(rng)
    with pytest.raises(InputError, match=r"n_audio must be an integer in \[1, 3\] for 4 features, got 4"):
        model.split(4)
    av = model.split(2)
    with pytest.raises(InputError, match=r"audio features has 3 features, the model expects 2"):
        av.predict(np.zeros((5, 3)))
    with pytest.raises(InputError, match=r"method must be one of \('viterbi', 'posterior'\), got 'mean'"):
        av.predict(np.zeros((5, 2)), method="mean")
    with pytest.raises(InputError, match=r"states must be in \[0, 2\], got range \[0, 3\]"):
        av.visual_for_states(np.zeros((2, 2)), [0, 3])
