"""HMM kernels against brute-force enumeration, and the fixed-lag (streaming) decoders."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from mouthpiece.errors import InputError
from mouthpiece.hmm import FixedLagSmoother, FixedLagViterbi, kernels


def random_model(rng, n):
    startprob = rng.dirichlet(np.ones(n))
    transmat = rng.dirichlet(np.ones(n), size=n)
    return startprob, transmat


def brute_force(log_b, startprob, transmat):
    """Enumerate every path: (logprob, gamma, xi_sum, best_logprob, best_path)."""
    T, n = log_b.shape
    log_pi, log_A = np.log(startprob), np.log(transmat)
    paths = np.array(list(itertools.product(range(n), repeat=T)))
    lp = log_pi[paths[:, 0]] + log_b[0, paths[:, 0]]
    for t in range(1, T):
        lp = lp + log_A[paths[:, t - 1], paths[:, t]] + log_b[t, paths[:, t]]
    total = logsumexp(lp)
    w = np.exp(lp - total)
    gamma = np.zeros((T, n))
    xi = np.zeros((n, n))
    for t in range(T):
        np.add.at(gamma[t], paths[:, t], w)
        if t:
            np.add.at(xi, (paths[:, t - 1], paths[:, t]), w)
    best = int(np.argmax(lp))
    return total, gamma, xi, lp[best], paths[best]


@pytest.mark.parametrize("n,T", [(2, 1), (2, 6), (3, 5), (3, 2)])
def test_forward_backward_and_viterbi_match_enumeration(rng, n, T):
    for _ in range(3):
        startprob, transmat = random_model(rng, n)
        log_b = rng.normal(0, 2, size=(T, n))
        total, gamma, xi, best_lp, best_path = brute_force(log_b, startprob, transmat)
        lengths = np.array([T])
        lp, g, x, start = kernels.forward_backward(log_b, startprob, transmat, lengths)
        np.testing.assert_allclose(lp, total, rtol=1e-12)
        np.testing.assert_allclose(g, gamma, atol=1e-12)
        np.testing.assert_allclose(x, xi, atol=1e-12)
        np.testing.assert_allclose(start, gamma[0], atol=1e-12)
        lp2, g2, x2 = kernels.forward_backward_log(log_b, np.log(startprob), np.log(transmat), lengths)
        np.testing.assert_allclose([lp2], [total], rtol=1e-12)
        np.testing.assert_allclose(g2, gamma, atol=1e-12)
        np.testing.assert_allclose(x2, xi, atol=1e-12)
        vlp, path = kernels.viterbi(log_b, np.log(startprob), np.log(transmat), lengths)
        np.testing.assert_allclose(vlp, best_lp, rtol=1e-12)
        np.testing.assert_array_equal(path, best_path)


def test_concatenated_sequences_are_independent(rng):
    n = 3
    startprob, transmat = random_model(rng, n)
    lengths = np.array([4, 1, 5, 2])
    log_b = rng.normal(0, 2, size=(lengths.sum(), n))
    lp, gamma, xi, start = kernels.forward_backward(log_b, startprob, transmat, lengths)
    vlp, path = kernels.viterbi(log_b, np.log(startprob), np.log(transmat), lengths)
    pos, tot, xi_tot, vtot, start_tot = 0, 0.0, np.zeros((n, n)), 0.0, np.zeros(n)
    for L in lengths:
        t_lp, t_g, t_xi, b_lp, b_path = brute_force(log_b[pos : pos + L], startprob, transmat)
        tot += t_lp
        xi_tot += t_xi
        vtot += b_lp
        start_tot += t_g[0]
        np.testing.assert_allclose(gamma[pos : pos + L], t_g, atol=1e-12)
        np.testing.assert_array_equal(path[pos : pos + L], b_path)
        pos += L
    np.testing.assert_allclose(lp, tot, rtol=1e-12)
    np.testing.assert_allclose(xi, xi_tot, atol=1e-12)
    np.testing.assert_allclose(vlp, vtot, rtol=1e-12)
    np.testing.assert_allclose(start, start_tot, atol=1e-12)


def test_scaled_recursion_falls_back_to_log_domain_on_underflow(rng):
    # state 1 is unreachable after state 0 (zero transition) and frame 2 is 1000 nats less likely
    # under state 0 than under state 1: the scaled forward variable underflows to exactly 0.
    startprob = np.array([0.999, 0.001])
    transmat = np.array([[1.0, 0.0], [0.5, 0.5]])
    log_b = np.array([[0.0, 0.0], [0.0, -1.0], [-1000.0, 0.0], [0.0, -2.0]])
    lengths = np.array([2, 4])
    log_b = np.concatenate([rng.normal(size=(2, 2)), log_b])
    lp, gamma, xi, _ = kernels.forward_backward(log_b, startprob, transmat, lengths)
    with np.errstate(divide="ignore"):
        ref = [brute_force(log_b[:2], startprob, transmat), brute_force(log_b[2:], startprob, transmat)]
    assert np.isfinite(lp)
    np.testing.assert_allclose(lp, ref[0][0] + ref[1][0], rtol=1e-12)
    np.testing.assert_allclose(gamma, np.concatenate([ref[0][1], ref[1][1]]), atol=1e-12)
    np.testing.assert_allclose(xi, ref[0][2] + ref[1][2], atol=1e-12)


def test_gaussian_log_densities_match_scipy(rng):
    K, D, T = 4, 5, 50
    X = rng.normal(size=(T, D))
    means = rng.normal(size=(K, D))
    A = rng.normal(size=(K, D, D))
    covars = A @ A.transpose(0, 2, 1) + 0.5 * np.eye(D)
    full = kernels.log_gaussian_full(X, means, covars)
    ref = np.stack([multivariate_normal(means[k], covars[k]).logpdf(X) for k in range(K)], axis=1)
    np.testing.assert_allclose(full, ref, rtol=1e-10)
    var = rng.uniform(0.2, 3.0, size=(K, D))
    diag = kernels.log_gaussian_diag(X, means, var)
    ref = np.stack([multivariate_normal(means[k], np.diag(var[k])).logpdf(X) for k in range(K)], axis=1)
    np.testing.assert_allclose(diag, ref, rtol=1e-10)


def test_mixture_frame_prob(rng):
    log_comp = rng.normal(size=(7, 3, 2))
    w = rng.dirichlet(np.ones(2), size=3)
    log_b, log_resp = kernels.log_mixture_frame_prob(log_comp, np.log(w))
    np.testing.assert_allclose(log_b, np.log((np.exp(log_comp) * w).sum(axis=2)), rtol=1e-12)
    np.testing.assert_allclose(np.exp(log_resp).sum(axis=2), 1.0, rtol=1e-12)


def test_forward_step_filters_like_offline(rng):
    n, T = 3, 12
    startprob, transmat = random_model(rng, n)
    log_b = rng.normal(0, 2, size=(T, n))
    log_alpha, total = None, 0.0
    for t in range(T):
        log_alpha, log_c = kernels.forward_step(log_alpha, np.log(transmat), log_b[t], np.log(startprob))
        total += log_c
        # the filter at t equals the offline posterior of the last frame of the prefix
        _, g, _, _ = kernels.forward_backward(log_b[: t + 1], startprob, transmat, np.array([t + 1]))
        np.testing.assert_allclose(np.exp(log_alpha), g[-1], atol=1e-12)
    lp = kernels.forward_backward(log_b, startprob, transmat, np.array([T]))[0]
    np.testing.assert_allclose(total, lp, rtol=1e-12)


# ---------------------------------------------------------------------------- fixed lag


def _stream_viterbi(dec, log_b, cuts):
    out = []
    for chunk in np.split(log_b, cuts):
        out += dec.push(chunk)
    return out + dec.flush()


@pytest.mark.parametrize("lag", [0, 1, 3, 7])
def test_fixed_lag_viterbi_commits_best_prefix_path(rng, lag):
    n, T = 4, 30
    startprob, transmat = random_model(rng, n)
    log_b = rng.normal(0, 1.5, size=(T, n))
    ls, lt = np.log(startprob), np.log(transmat)
    dec = FixedLagViterbi(ls, lt, lag)
    committed = []
    for t in range(T):
        got = dec.push(log_b[t])
        committed += got
        if t >= lag:
            _, prefix_path = kernels.viterbi(log_b[: t + 1], ls, lt, np.array([t + 1]))
            assert got == [(t - lag, int(prefix_path[t - lag]))]
        else:
            assert got == []
    rest = dec.flush()
    _, full = kernels.viterbi(log_b, ls, lt, np.array([T]))
    # the frames pending at the end are the tail of the offline path
    assert rest == [(t, int(full[t])) for t in range(T - min(lag, T), T)]
    assert [t for t, _ in committed + rest] == list(range(T))


@settings(max_examples=30, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    T=st.integers(1, 40),
    lag=st.integers(0, 45),
    cuts=st.lists(st.integers(0, 40), max_size=6),
)
def test_fixed_lag_viterbi_chunk_independent_and_offline_when_lag_covers(seed, T, lag, cuts):
    rng = np.random.default_rng(seed)
    n = 3
    startprob, transmat = random_model(rng, n)
    log_b = rng.normal(0, 2, size=(T, n))
    ls, lt = np.log(startprob), np.log(transmat)
    one_by_one = _stream_viterbi(FixedLagViterbi(ls, lt, lag), log_b, np.arange(1, T))
    chunked = _stream_viterbi(FixedLagViterbi(ls, lt, lag), log_b, sorted(c for c in cuts if c < T))
    assert one_by_one == chunked
    if lag >= T:
        _, path = kernels.viterbi(log_b, ls, lt, np.array([T]))
        assert [s for _, s in chunked] == path.tolist()


@pytest.mark.parametrize("lag", [0, 2, 5])
def test_fixed_lag_smoother_equals_prefix_posteriors(rng, lag):
    n, T = 3, 25
    startprob, transmat = random_model(rng, n)
    log_b = rng.normal(0, 2, size=(T, n))
    sm = FixedLagSmoother(np.log(startprob), np.log(transmat), lag)
    for t in range(T):
        before = sm.n_emitted
        got = sm.push(log_b[t])
        if t >= lag:
            assert got.shape == (1, n) and before == t - lag
            _, g, _, _ = kernels.forward_backward(log_b[: t + 1], startprob, transmat, np.array([t + 1]))
            np.testing.assert_allclose(got[0], g[t - lag], atol=1e-12)
        else:
            assert got.shape == (0, n)
    lp = kernels.forward_backward(log_b, startprob, transmat, np.array([T]))[0]
    np.testing.assert_allclose(sm.log_likelihood, lp, rtol=1e-12)
    rest = sm.flush()
    _, g, _, _ = kernels.forward_backward(log_b, startprob, transmat, np.array([T]))
    np.testing.assert_allclose(rest, g[T - min(lag, T) :], atol=1e-12)


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), T=st.integers(1, 30), lag=st.integers(0, 35),
       cuts=st.lists(st.integers(0, 30), max_size=5))
def test_fixed_lag_smoother_chunk_independent_and_offline_when_lag_covers(seed, T, lag, cuts):
    rng = np.random.default_rng(seed)
    n = 3
    startprob, transmat = random_model(rng, n)
    log_b = rng.normal(0, 2, size=(T, n))
    ls, lt = np.log(startprob), np.log(transmat)

    def run(cut_points):
        sm = FixedLagSmoother(ls, lt, lag)
        parts = [sm.push(c) for c in np.split(log_b, cut_points)]
        return np.concatenate(parts + [sm.flush()])

    a = run(np.arange(1, T))
    b = run(sorted(c for c in cuts if c < T))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (T, n)
    if lag >= T:
        _, g, _, _ = kernels.forward_backward(log_b, np.exp(ls), np.exp(lt), np.array([T]))
        np.testing.assert_allclose(a, g, atol=1e-12)


def test_fixed_lag_flush_resets_for_next_utterance(rng):
    startprob, transmat = random_model(rng, 3)
    log_b = rng.normal(size=(6, 3))
    dec = FixedLagViterbi(np.log(startprob), np.log(transmat), 2)
    first = _stream_viterbi(dec, log_b, [3])
    second = _stream_viterbi(dec, log_b, [1, 4])
    assert first == second


def test_fixed_lag_validation():
    ls, lt = np.log(np.full(3, 1 / 3)), np.log(np.full((3, 3), 1 / 3))
    with pytest.raises(InputError, match=r"lag must be an integer >= 0.*got -1"):
        FixedLagViterbi(ls, lt, -1)
    with pytest.raises(InputError, match=r"log_transmat \(N, N\).*\(3,\) and \(2, 2\)"):
        FixedLagSmoother(ls, lt[:2, :2], 3)
    with pytest.raises(InputError, match=r"log_b must have shape \(n_frames, 3\), got \(2, 4\)"):
        FixedLagViterbi(ls, lt, 1).push(np.zeros((2, 4)))
    with pytest.raises(InputError, match="NaN"):
        FixedLagSmoother(ls, lt, 1).push(np.full((1, 3), np.nan))


# ---------------------------------------------------------------------------- k-means init


def test_kmeans_finds_separated_blobs_and_never_leaves_a_cluster_empty(rng):
    from mouthpiece.hmm.kmeans import kmeans

    centers_true = np.array([[0.0, 0.0], [10.0, 0.0], [0.0, 10.0]])
    X = np.concatenate([c + rng.normal(0, 0.5, size=(100, 2)) for c in centers_true])
    centers, labels = kmeans(X, 3, rng=np.random.default_rng(0))
    order = np.argsort(centers[:, 0] + 2 * centers[:, 1])
    np.testing.assert_allclose(centers[order], centers_true, atol=0.2)
    assert np.bincount(labels, minlength=3).min() == 100
    # identical points: still one member per cluster
    same = np.zeros((5, 2))
    _, labels = kmeans(same, 5, rng=np.random.default_rng(1))
    assert sorted(np.bincount(labels, minlength=5)) == [1, 1, 1, 1, 1]
    _, labels = kmeans(np.repeat(X[:4], 3, axis=0), 4, rng=np.random.default_rng(2))
    assert np.bincount(labels, minlength=4).min() >= 1
