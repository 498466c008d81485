"""The audio front-end: running normalisation, context, projection; offline = streaming; a 1-state model is OLS;
bundles carry it; a StreamSession runs it."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from corpus_factory import make_corpus
from mouthpiece.bundle import BundleError, load_bundle, write_bundle
from mouthpiece.errors import InputError, ModelError
from mouthpiece.faps import PAPER_FAPS
from mouthpiece.features import FeatureConfig, load_audio
from mouthpiece.features.frontend import (
    FrontEnd,
    StreamingFrontEnd,
    context_offsets,
    fit_frontend,
    running_normalise,
    stack_context,
)
from mouthpiece.synth import StreamSession, SynthesisModel, SynthesisOptions, synthesize
from mouthpiece.training import (
    FrontEndOptions,
    TrainOptions,
    apply_frontend,
    balance_speakers,
    fit_model,
    load_corpus_observations,
    select_states,
)


def _random_frontend(rng, d=5, offsets=(-6, -3, 0, 2, 4), p=7) -> FrontEnd:
    k = len(offsets) * d
    return FrontEnd(offsets, 20.0, 50.0, rng.normal(size=d), rng.uniform(0.5, 2, d), rng.normal(size=k),
                    rng.normal(size=(k, p)))


def test_context_offsets_are_anchored_at_the_newest_frame():
    assert context_offsets(12, 6, 4) == (-10, -6, -2, 2, 6)
    assert context_offsets(2, 2, 1) == (-2, -1, 0, 1, 2)
    assert context_offsets(0, 0, 3, lead=2) == (2,)
    with pytest.raises(InputError):
        context_offsets(-1, 2, 1)


def test_running_normalise_starts_from_the_prior_and_forgets_it():
    rng = np.random.default_rng(0)
    X = rng.normal(5.0, 3.0, size=(4000, 2))
    Z, mean, var, _ = running_normalise(X, np.zeros(2), np.ones(2), 0, prior_frames=50, memory_frames=500)
    # column 1 is not the gate: its statistics are the stream's; column 0 (energy) learns from its louder frames
    np.testing.assert_allclose(mean[1], 5.0, atol=0.6)
    np.testing.assert_allclose(var[1], 9.0, rtol=0.3)
    assert 5.0 < mean[0] < 8.0
    assert abs(Z[2000:, 1].mean()) < 0.2 and abs(Z[2000:, 1].std() - 1) < 0.2
    # a stream whose statistics equal the prior is normalised by the prior from the first frame
    Z0, _, _, _ = running_normalise(X[:1], np.array([5.0, 5.0]), np.array([9.0, 9.0]), 0, 1e9, 1e9)
    np.testing.assert_allclose(Z0[0], (X[0] - 5.0) / 3.0, rtol=1e-6)


def test_running_normalise_is_chunking_invariant_bit_for_bit():
    rng = np.random.default_rng(1)
    X = rng.normal(size=(300, 3))
    whole, m, v, n = running_normalise(X, np.zeros(3), np.ones(3), 0, 10.0, 80.0, 0.25)
    parts, mean, var, count = [], np.zeros(3), np.ones(3), 0
    for a, b in [(0, 7), (7, 8), (8, 150), (150, 300)]:
        z, mean, var, count = running_normalise(X[a:b], mean, var, count, 10.0, 80.0, 0.25)
        parts.append(z)
    assert np.array_equal(np.vstack(parts), whole)
    assert np.array_equal(mean, m) and np.array_equal(var, v) and count == n < 300  # quiet frames do not update


def test_pauses_leave_the_normalisation_alone():
    """Silence (far below the running energy) neither moves the statistics nor swings the output: a long pause
    with a codec's faint noise stays a still, quiet input instead of being normalised up to speech."""
    rng = np.random.default_rng(6)
    speech = rng.normal([60.0, 0.0], [10.0, 3.0], size=(500, 2))
    pause = np.column_stack([rng.uniform(-100, -80, 1000), rng.normal(0, 0.1, 1000)])
    Z, mean, var, count = running_normalise(np.vstack([speech, pause]), np.array([60.0, 0.0]),
                                            np.array([100.0, 9.0]), 0, 50, 300, np.array([25.0, 2.25]))
    assert count < 560
    assert 55.0 < mean[0] < 75.0 and abs(mean[1]) < 1.0  # the pause did not drag the energy mean down
    assert Z[500:, 0].max() < -6 + 1e-9 or Z[500:, 0].std() < 0.5  # clipped at -Z_LIMIT: a still, silent input


def test_stack_context_repeats_the_edges():
    Z = np.arange(5.0)[:, None]
    S = stack_context(Z, (-2, 0, 1))
    np.testing.assert_array_equal(S[:, 0], [0, 0, 0, 1, 2])
    np.testing.assert_array_equal(S[:, 2], [1, 2, 3, 4, 4])


@pytest.mark.parametrize("chunks", [[1] * 40, [3, 17, 1, 19], [40], [5, 0, 35]])
def test_streaming_frontend_equals_offline(chunks):
    rng = np.random.default_rng(2)
    fe = _random_frontend(rng)
    X = rng.normal(size=(40, 5))
    offline = fe.transform(X)
    stream = StreamingFrontEnd(fe)
    out, at = [], 0
    for n in chunks:
        out.append(stream.push(X[at:at + n]))
        at += n
        assert stream.frames_emitted == max(0, at - fe.lookahead_frames)
    out.append(stream.flush())
    np.testing.assert_allclose(np.vstack(out), offline, rtol=0, atol=1e-12)
    # flush resets: a second utterance starts again from the warm start
    again = np.vstack([stream.push(X), stream.flush()])
    np.testing.assert_allclose(again, offline, rtol=0, atol=1e-12)


def test_streaming_frontend_keeps_bounded_history():
    rng = np.random.default_rng(3)
    fe = _random_frontend(rng)
    stream = StreamingFrontEnd(fe)
    for _ in range(200):
        stream.push(rng.normal(size=(10, 5)))
    assert len(stream._z) <= fe.history_frames + fe.lookahead_frames + 10


def test_frontend_refuses_bad_parameters_and_inputs():
    rng = np.random.default_rng(4)
    good = _random_frontend(rng)
    arrays = good.to_arrays()
    with pytest.raises(ModelError, match="sorted"):
        FrontEnd((0, -1), 1, 2, arrays["init_mean"], arrays["init_var"], arrays["center"][:10], arrays["projection"][:10])
    with pytest.raises(ModelError, match="rows"):
        FrontEnd(good.offsets, 1, 2, arrays["init_mean"], arrays["init_var"], arrays["center"][:-1], arrays["projection"])
    with pytest.raises(ModelError, match="positive"):
        FrontEnd(good.offsets, 1, 2, arrays["init_mean"], -arrays["init_var"], arrays["center"], arrays["projection"])
    with pytest.raises(ModelError, match="non-finite"):
        bad = arrays["projection"].copy()
        bad[0, 0] = np.nan
        FrontEnd(good.offsets, 1, 2, arrays["init_mean"], arrays["init_var"], arrays["center"], bad)
    with pytest.raises(InputError, match="front-end input"):
        good.transform(np.zeros((4, 3)))
    again = FrontEnd.from_arrays(arrays)
    np.testing.assert_array_equal(again.projection, good.projection)
    assert again.offsets == good.offsets


def test_ridge_projection_reproduces_a_linear_map_of_the_context():
    """The first outputs of ridge+pca are the ridge prediction of the targets (scaled): a target that is a
    linear function of past and future frames is recovered almost exactly from them."""
    rng = np.random.default_rng(5)
    offsets = context_offsets(4, 2, 1)
    raws, targets = [], []
    for _ in range(6):
        X = rng.normal(size=(400, 3))
        fe0 = FrontEnd(offsets, 0.0, 1e9, np.zeros(3), np.ones(3), np.zeros(len(offsets) * 3),
                       np.zeros((len(offsets) * 3, 1)))
        S = fe0.stacked(X)
        raws.append(X)
        targets.append(np.stack([S[:, 0] - 2 * S[:, -1], S[:, 5]], axis=1))
    fe = fit_frontend(raws, targets, offsets, 4, "ridge+pca", prior_frames=0.0, memory_frames=1e9)
    Y = np.vstack([fe.transform(x) for x in raws])
    V = np.vstack(targets)
    for j in range(2):
        assert abs(np.corrcoef(Y[:, j], V[:, j])[0, 1]) > 0.99


@pytest.fixture(scope="module")
def corpus_obs(tmp_path_factory):
    root = tmp_path_factory.mktemp("fe")
    config = FeatureConfig.cepstra()
    return config, load_corpus_observations(make_corpus(root / "c", 6, seed=11), config)


def test_one_state_model_equals_least_squares_on_the_frontend_features(corpus_obs):
    """With one state the joint HMM's conditional mean is ordinary least squares (with intercept) on the
    same features: more states can only add what the data supports.  (The synthetic lips are an almost exact
    function of the context, so the joint covariance is nearly singular and the default relative floor of
    1e-3 would bind; a floor that does not bind shows the identity.)"""
    config, obs = corpus_obs
    model = fit_model(obs, TrainOptions(n_states=1, n_iter=3, covar_floor=1e-12), FrontEndOptions(n_outputs=10))
    train = apply_frontend(obs, model.frontend)
    A = np.vstack([o.audio for o in train])
    V = np.vstack([o.visual for o in train])
    design = np.hstack([A, np.ones((len(A), 1))])
    coef = np.linalg.lstsq(design, V, rcond=None)[0]
    avmap = model.split()
    for method in ("viterbi", "posterior"):
        np.testing.assert_allclose(avmap.predict(A, method=method), design @ coef, rtol=0, atol=1e-6 * np.abs(V).max())


def test_more_states_fit_the_training_lips_at_least_as_well(corpus_obs):
    config, obs = corpus_obs
    fe = FrontEndOptions(n_outputs=10)
    errors = []
    for n in (1, 6):
        model = fit_model(obs, TrainOptions(n_states=n, n_iter=20), fe)
        avmap = model.split()
        train = apply_frontend(obs, model.frontend)
        pred = np.vstack([avmap.predict(o.audio, method="posterior") for o in train])
        errors.append(float(np.mean((pred - np.vstack([o.visual for o in train])) ** 2)))
    assert errors[1] < errors[0]


@pytest.fixture(scope="module")
def frontend_bundle(tmp_path_factory, corpus_obs):
    config, obs = corpus_obs
    root = tmp_path_factory.mktemp("feb")
    model = fit_model(obs, TrainOptions(n_states=4, n_iter=10), FrontEndOptions(n_outputs=10))
    path = write_bundle(root / "fe.zip", hmm=model.hmm, feature_config=config, fap_ids=list(PAPER_FAPS),
                        n_audio=model.n_audio, frontend=model.frontend, name="fe-test",
                        decoder={"method": "posterior", "lag_frames": 2}, smoothing={"sigma_frames": 1.6})
    return path, model


def test_bundle_round_trips_the_frontend(frontend_bundle):
    path, model = frontend_bundle
    bundle = load_bundle(path)
    assert bundle.n_audio == 10 and bundle.manifest["frontend"]["offsets"] == list(model.frontend.offsets)
    np.testing.assert_array_equal(bundle.frontend.projection, model.frontend.projection)
    synth = SynthesisModel.from_bundle(bundle)
    # latency: 16 ms of STFT half-window + 6 front-end frames + lag 2 + smoothing radius 4 (sigma 1.6)
    assert synth.latency_samples(2, 4) == 256 + (6 + 2 + 4) * 160


def _rewrite(path, out, edit_manifest=None, edit_arrays=None):
    import io

    from mouthpiece.bundle import _sha256

    with zipfile.ZipFile(path) as zf:
        members = {n: zf.read(n) for n in zf.namelist()}
    if edit_arrays is not None:
        with np.load(io.BytesIO(members["hmm.npz"])) as d:
            arrays = {k: d[k] for k in d.files}
        edit_arrays(arrays)
        buf = io.BytesIO()
        np.savez(buf, **arrays)
        members["hmm.npz"] = buf.getvalue()
    manifest = json.loads(members["manifest.json"])
    if edit_manifest is not None:
        edit_manifest(manifest)
    manifest["members"]["hmm.npz"] = {"sha256": _sha256(members["hmm.npz"]), "size": len(members["hmm.npz"])}
    members["manifest.json"] = json.dumps(manifest).encode()
    with zipfile.ZipFile(out, "w") as zf:
        for n, b in members.items():
            zf.writestr(n, b)
    return out


def test_bundle_refuses_inconsistent_frontends(frontend_bundle, tmp_path):
    path, _ = frontend_bundle
    no_decl = _rewrite(path, tmp_path / "a.zip", edit_manifest=lambda m: m.pop("frontend"))
    with pytest.raises(BundleError, match="n_audio|front-end"):
        load_bundle(no_decl)
    missing = _rewrite(path, tmp_path / "b.zip", edit_arrays=lambda a: a.pop("frontend.projection"))
    with pytest.raises(BundleError, match="missing"):
        load_bundle(missing)
    wide = _rewrite(path, tmp_path / "c.zip", edit_arrays=lambda a: a.update(
        {"frontend.offsets": np.array([-1, 0, 1, 2, 500])}))
    with pytest.raises(BundleError, match="exceeds"):
        load_bundle(wide)
    kind = _rewrite(path, tmp_path / "d.zip", edit_manifest=lambda m: m["frontend"].update(kind="magic"))
    with pytest.raises(BundleError, match="kind"):
        load_bundle(kind)


def test_stream_session_with_frontend_equals_offline_synthesis(frontend_bundle, tmp_path):
    """With a decoder lag longer than the utterance the stream reproduces offline synthesis (same features
    to ~1e-5, so FAPs to ~1e-3 FAPU); with the model's short lag it stays close."""
    path, _ = frontend_bundle
    bundle = load_bundle(path)
    make_corpus(tmp_path / "t", 1, seed=99)
    y, sr = load_audio(next((tmp_path / "t").glob("*.wav")))
    offline = synthesize(bundle.hmm.split(bundle.n_audio), bundle.feature_config, list(bundle.fap_ids), y, sr,
                         SynthesisOptions(method="posterior", sigma_frames=1.6), frontend=bundle.frontend)
    model = SynthesisModel.from_bundle(bundle)
    for lag, tol in ((10_000, 1e-2), ):
        session = StreamSession(model, lag_frames=lag, backend="numpy")
        blocks = [session.push(y[a:a + 320]) for a in range(0, len(y), 320)] + [session.flush()]
        stream = np.vstack([b.values for b in blocks if len(b)])
        assert stream.shape == offline.values.shape
        np.testing.assert_allclose(stream, offline.values, rtol=0, atol=tol)
    short = StreamSession(model, backend="numpy")
    blocks = [short.push(y[a:a + 320]) for a in range(0, len(y), 320)] + [short.flush()]
    live = np.vstack([b.values for b in blocks if len(b)])
    err = np.mean((live - offline.values) ** 2) / np.mean(offline.values.var(axis=0))
    assert err < 0.05
    assert short.latency_ms == pytest.approx(16 + 10 * (6 + 2 + 4))


@pytest.mark.parametrize("method", ["posterior", "viterbi"])
def test_stream_batch_with_a_frontend_equals_one_session_per_stream(frontend_bundle, tmp_path, method):
    """Three streams of different lengths pushed in different chunks through one StreamBatch give each
    stream's own StreamSession output (numpy features), the flush included."""
    from mouthpiece.synth.batch import StreamBatch

    path, _ = frontend_bundle
    model = SynthesisModel.from_bundle(load_bundle(path))
    make_corpus(tmp_path / "b", 3, seed=5, seconds=2.0)
    signals = [load_audio(p)[0] for p in sorted((tmp_path / "b").glob("*.wav"))]
    signals[1] = signals[1][:17_000]
    batch = StreamBatch(model, method=method, output_rate=25)
    ids = [batch.add() for _ in signals]
    got = {i: [] for i in ids}
    chunks = [320, 480, 1600]
    at = [0, 0, 0]
    while any(a < len(y) for a, y in zip(at, signals)):
        for k, (sid, y) in enumerate(zip(ids, signals)):
            if at[k] < len(y):
                batch.push(sid, y[at[k]:at[k] + chunks[k]])
                at[k] += chunks[k]
        for sid, block in batch.tick().items():
            got[sid].append(block.values)
    for sid in ids:
        got[sid].append(batch.flush(sid).values)
    for sid, y in zip(ids, signals):
        session = StreamSession(model, method=method, output_rate=25, backend="numpy")
        want = np.vstack([session.push(y[a:a + 640]).values for a in range(0, len(y), 640)] + [session.flush().values])
        mine = np.vstack([v for v in got[sid] if len(v)])
        assert mine.shape == want.shape
        np.testing.assert_allclose(mine, want, rtol=0, atol=1e-6)


def test_balance_speakers_cuts_the_largest_to_the_next():
    from mouthpiece.corpus import Observations

    def utt(speaker, k, n):
        return Observations(f"{speaker}{k}", np.zeros((n, 2)), np.zeros((n, 4)), list(PAPER_FAPS), {"speaker": speaker})

    obs = [utt("big", k, 100) for k in range(20)] + [utt("mid", k, 100) for k in range(3)] + [utt("small", 0, 50)]
    kept = balance_speakers(obs)
    frames = {s: sum(len(o) for o in kept if o.meta["speaker"] == s) for s in ("big", "mid", "small")}
    assert frames == {"big": 300, "mid": 300, "small": 50}
    assert [o.name for o in kept][:3] == ["big0", "big1", "big2"]  # in corpus order


def test_select_states_searches_small_data_and_skips_large(corpus_obs):
    config, obs = corpus_obs
    n, scores = select_states(obs, TrainOptions(n_iter=5), FrontEndOptions(n_outputs=8))
    # 6 x 3 s = 1800 frames, 12 dims (90 parameters a state): at most 1200 / 90 = 13 states
    assert set(scores) == {2, 4, 8} and n in scores and scores[n] == max(scores.values())
    assert all(-1 <= r <= 1 for r in scores.values())
    # above 10 minutes: one held-out split (the last third), same choices
    from mouthpiece.corpus import Observations

    many = [Observations(o.name, np.tile(o.audio, (35, 1)), np.tile(o.visual, (35, 1)), o.fap_ids, o.meta) for o in obs]
    assert sum(len(o) for o in many) > 60_000
    n, scores = select_states(many, TrainOptions(n_iter=2), FrontEndOptions(n_outputs=8), choices=(2, 4))
    assert set(scores) == {2, 4} and scores[n] == max(scores.values())
