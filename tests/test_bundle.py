"""The model bundle: round trip, and one test per validation rule with the expected message."""

from __future__ import annotations

import hashlib
import io
import json
import stat
import zipfile

import numpy as np
import pytest

from mouthpiece.bundle import (
    HMM_MEMBER,
    MANIFEST,
    ONNX_MEMBER,
    Bundle,
    BundleError,
    _zip_bytes,
    build_members,
    export_bundle,
    inspect_bundle,
    load_bundle,
    write_bundle,
)
from mouthpiece.errors import InputError, ModelError
from mouthpiece.features import FeatureConfig
from mouthpiece.features.onnx_graph import build_feature_graph
from mouthpiece.hmm import JointHMM

CONFIG = FeatureConfig.paper()
FAPS = [51, 52, 59, 60]


def make_hmm(n_states: int = 3, dims: int = 8, seed: int = 0) -> JointHMM:
    rng = np.random.default_rng(seed)
    transmat = rng.random((n_states, n_states)) + 0.5
    transmat /= transmat.sum(axis=1, keepdims=True)
    a = rng.standard_normal((n_states, dims, dims))
    covars = a @ np.swapaxes(a, 1, 2) + dims * np.eye(dims)
    return JointHMM.from_params(
        np.full(n_states, 1.0 / n_states), transmat, rng.standard_normal((n_states, 1, dims)), covars[:, None]
    )


KWARGS = dict(
    feature_config=CONFIG,
    fap_ids=FAPS,
    n_audio=CONFIG.n_features,
    name="Test Speaker #1",
    decoder={"method": "posterior", "lag_frames": 5},
    smoothing={"sigma_frames": 1.5},
    training={"utterances": 3, "minutes": 0.2, "corpus": "synthetic"},
    evaluation={"nmse": 0.4, "r": 0.8},
)


@pytest.fixture(scope="module")
def hmm() -> JointHMM:
    return make_hmm()


@pytest.fixture(scope="module")
def members(hmm) -> dict[str, bytes]:
    return build_members(hmm=hmm, **KWARGS)


def rezip(members: dict[str, bytes], *, manifest: dict | None = None, fix_checksums: bool = True) -> bytes:
    """A bundle from (edited) members; by default the manifest's checksums are recomputed."""
    members = dict(members)
    m = json.loads(members[MANIFEST]) if manifest is None else manifest
    if fix_checksums:
        for name in (HMM_MEMBER, ONNX_MEMBER):
            if name in m.get("members", {}):
                m["members"][name]["sha256"] = hashlib.sha256(members[name]).hexdigest()
    members[MANIFEST] = json.dumps(m).encode()
    return _zip_bytes(members)


def edited_manifest(members, **changes) -> dict:
    m = json.loads(members[MANIFEST])
    m.update(changes)
    return m


def npz(**arrays) -> bytes:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def raw_zip(entries: list[tuple[zipfile.ZipInfo | str, bytes]]) -> bytes:
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as zf:
        for info, data in entries:
            zf.writestr(info, data)
    return buf.getvalue()


# -- round trip -----------------------------------------------------------------------------------
def test_write_then_load_round_trips(tmp_path, hmm):
    path = write_bundle(tmp_path / "model.mpb", hmm=hmm, **KWARGS)
    bundle = load_bundle(path)
    assert isinstance(bundle, Bundle)
    assert bundle.id == "test-speaker-1" and bundle.name == "Test Speaker #1"
    assert bundle.feature_config == CONFIG and bundle.fap_ids == tuple(FAPS)
    assert bundle.sha256 == hashlib.sha256(path.read_bytes()).hexdigest()
    assert bundle.decoder == {"method": "posterior", "lag_frames": 5}
    assert bundle.smoothing == {"sigma_frames": 1.5}
    assert bundle.manifest["fap_units"] == ["MNS", "MNS", "MNS", "MNS"]
    assert bundle.manifest["frame_rate"] == 100.0 and bundle.n_audio == 4
    assert bundle.manifest["created"].endswith("Z")
    assert bundle.manifest["training"]["utterances"] == 3
    for attr in ("startprob_", "transmat_", "means_", "covars_", "weights_"):
        np.testing.assert_array_equal(getattr(bundle.hmm, attr), getattr(hmm, attr))
    assert isinstance(bundle.hmm, JointHMM)
    assert bundle.onnx_bytes == build_feature_graph(CONFIG).SerializeToString()
    # The same bytes load from memory.
    assert load_bundle(path.read_bytes()).sha256 == bundle.sha256


def test_directory_layout_loads_and_exports(tmp_path, members):
    directory = tmp_path / "model"
    directory.mkdir()
    for name, data in members.items():
        (directory / name).write_bytes(data)
    from_dir = load_bundle(directory)
    out = export_bundle(directory, tmp_path / "out.zip")
    assert load_bundle(out).sha256 == from_dir.sha256


def test_bundle_of_a_plain_dict_of_arrays(tmp_path, hmm):
    arrays = {k: getattr(hmm, f"{k}_") for k in ("startprob", "transmat", "weights", "means", "covars")}
    bundle = load_bundle(write_bundle(tmp_path / "b.zip", hmm=arrays, **KWARGS))
    np.testing.assert_array_equal(bundle.hmm.transmat_, hmm.transmat_)


def test_inspect_summarises(tmp_path, hmm):
    summary = inspect_bundle(write_bundle(tmp_path / "m.mpb", hmm=hmm, **KWARGS))
    assert summary["id"] == "test-speaker-1"
    assert summary["features"]["names"] == ["log_energy", "c1", "c2", "c3"]
    assert summary["features"]["lookahead_ms"] == 16.0
    assert [f["id"] for f in summary["faps"]] == FAPS
    assert summary["hmm"] == {"n_states": 3, "n_mix": 1, "n_dims": 8, "covariance_type": "full"}
    json.dumps(summary)


def test_bundle_error_is_a_model_error():
    assert issubclass(BundleError, ModelError)


def test_write_refuses_bad_input(tmp_path, hmm):
    with pytest.raises(InputError, match=r"FAPs \[99\] are not in the FAP table"):
        write_bundle(tmp_path / "x.zip", hmm=hmm, **{**KWARGS, "fap_ids": [51, 52, 59, 99]})
    with pytest.raises(InputError, match="model id 'Bad Id' is not a slug"):
        write_bundle(tmp_path / "x.zip", hmm=hmm, model_id="Bad Id", **KWARGS)
    with pytest.raises(BundleError, match="the HMM has 8 dimensions, the manifest declares .* = 7"):
        write_bundle(tmp_path / "x.zip", hmm=hmm, **{**KWARGS, "fap_ids": [51, 52, 59]})
    assert not (tmp_path / "x.zip").exists()  # nothing invalid is ever written


# -- size limits and archive safety ------------------------------------------------------------
def test_compressed_size_limit(members):
    data = rezip(members)
    with pytest.raises(BundleError, match=f"bundle is {len(data)} bytes, larger than the limit of 1000 bytes"):
        load_bundle(data, max_bytes=1000)


def test_uncompressed_size_limit(members):
    with pytest.raises(BundleError, match="uncompressed size exceeds the limit of 5000 bytes"):
        load_bundle(rezip(members), max_uncompressed=5000)


def test_zip_bomb_ratio(members):
    bomb = dict(members)
    bomb[ONNX_MEMBER] = b"\0" * (8 * 1024 * 1024)
    with pytest.raises(BundleError, match=r"'features.onnx' expands \d+x .*\(zip bomb"):
        load_bundle(rezip(bomb))


def test_not_a_zip():
    with pytest.raises(BundleError, match="not a zip archive"):
        load_bundle(b"PK\x03\x04 but not really a zip")


@pytest.mark.parametrize(
    "name, message",
    [
        ("/etc/passwd", "'/etc/passwd' has an absolute path"),
        ("C:/evil.txt", "absolute path"),
        ("../manifest.json", r"'..' path component \(path traversal\)"),
        ("models/../../x", "path traversal"),
        ("extra.py", r"unexpected bundle member 'extra.py'; a bundle holds exactly"),
    ],
)
def test_unsafe_or_unexpected_member_names(members, name, message):
    entries = [(n, d) for n, d in members.items()] + [(name, b"x")]
    with pytest.raises(BundleError, match=message):
        load_bundle(raw_zip(entries))


def test_symlink_member(members):
    link = zipfile.ZipInfo(ONNX_MEMBER)
    link.external_attr = (stat.S_IFLNK | 0o777) << 16
    entries = [(MANIFEST, members[MANIFEST]), (HMM_MEMBER, members[HMM_MEMBER]), (link, b"/etc/passwd")]
    with pytest.raises(BundleError, match="'features.onnx' is a symbolic link"):
        load_bundle(raw_zip(entries))


def test_symlink_in_a_directory(tmp_path, members):
    directory = tmp_path / "model"
    directory.mkdir()
    for name, data in members.items():
        (tmp_path / name).write_bytes(data)
        if name == HMM_MEMBER:
            (directory / name).symlink_to(tmp_path / name)
        else:
            (directory / name).write_bytes(data)
    with pytest.raises(BundleError, match="'hmm.npz' is a symbolic link"):
        load_bundle(directory)


def test_duplicate_and_missing_members(members):
    entries = [(n, d) for n, d in members.items()]
    with pytest.warns(UserWarning), pytest.raises(BundleError, match="'hmm.npz' appears twice"):
        load_bundle(raw_zip(entries + [(HMM_MEMBER, members[HMM_MEMBER])]))
    with pytest.raises(BundleError, match=r"missing members \['features.onnx'\]"):
        load_bundle(raw_zip(entries[:2]))


def test_missing_path():
    with pytest.raises(BundleError, match="does not exist"):
        load_bundle("/nonexistent/model.mpb")


# -- manifest ------------------------------------------------------------------------------------
def test_manifest_not_json(members):
    with pytest.raises(BundleError, match="manifest.json is not valid UTF-8 JSON"):
        load_bundle(_zip_bytes({**members, MANIFEST: b"{not json"}))


def test_format_version(members):
    with pytest.raises(BundleError, match="unsupported bundle format_version 2; this version reads 1"):
        load_bundle(rezip(members, manifest=edited_manifest(members, format_version=2)))


def test_required_keys(members):
    m = edited_manifest(members)
    del m["decoder"], m["fap_ids"]
    with pytest.raises(BundleError, match=r"manifest.json is missing keys \['fap_ids', 'decoder'\]"):
        load_bundle(rezip(members, manifest=m))


def test_key_types(members):
    with pytest.raises(BundleError, match="n_audio must be int, got str '4'"):
        load_bundle(rezip(members, manifest=edited_manifest(members, n_audio="4")))


def test_id_must_be_a_slug(members):
    with pytest.raises(BundleError, match="id '../etc' is not a slug"):
        load_bundle(rezip(members, manifest=edited_manifest(members, id="../etc")))


def test_created_must_be_iso(members):
    with pytest.raises(BundleError, match="created 'yesterday' is not an ISO 8601 time"):
        load_bundle(rezip(members, manifest=edited_manifest(members, created="yesterday")))


def test_checksum_mismatch(members):
    tampered = {**members, HMM_MEMBER: npz(**dict(np.load(io.BytesIO(members[HMM_MEMBER]))), extra=np.zeros(1))}
    with pytest.raises(BundleError, match="checksum mismatch for hmm.npz: manifest says [0-9a-f]{16}"):
        load_bundle(rezip(tampered, fix_checksums=False))


def test_members_listed_in_manifest(members):
    m = edited_manifest(members)
    del m["members"][ONNX_MEMBER]
    with pytest.raises(BundleError, match=r"members must list \['features.onnx', 'hmm.npz'\]"):
        load_bundle(rezip(members, manifest=m))


def test_feature_config_invalid(members):
    m = edited_manifest(members)
    m["feature_config"]["deltas"] = 7
    with pytest.raises(BundleError, match="feature_config is invalid: deltas must be 0, 1 or 2, got 7"):
        load_bundle(rezip(members, manifest=m))


def test_fap_ids_unknown_and_units(members):
    with pytest.raises(BundleError, match=r"FAPs \[99\] are not in the FAP table"):
        load_bundle(rezip(members, manifest=edited_manifest(members, fap_ids=[51, 52, 59, 99])))
    with pytest.raises(BundleError, match=r"fap_units \['MW', 'MNS', 'MNS', 'MNS'\] do not match"):
        load_bundle(rezip(members, manifest=edited_manifest(members, fap_units=["MW", "MNS", "MNS", "MNS"])))


def test_n_audio_must_equal_the_feature_count(members):
    with pytest.raises(BundleError, match="n_audio is 5, but feature_config yields 4 features"):
        load_bundle(rezip(members, manifest=edited_manifest(members, n_audio=5)))


def test_frame_rate_consistent(members):
    with pytest.raises(BundleError, match=r"frame_rate 50.0 != sr/hop_length = 100.0"):
        load_bundle(rezip(members, manifest=edited_manifest(members, frame_rate=50.0)))


def test_decoder_and_smoothing_defaults(members):
    with pytest.raises(BundleError, match="decoder.method must be one of \\['viterbi', 'posterior'\\], got 'beam'"):
        load_bundle(rezip(members, manifest=edited_manifest(members, decoder={"method": "beam", "lag_frames": 3})))
    with pytest.raises(BundleError, match="decoder.lag_frames must be an integer >= 0, got -1"):
        load_bundle(rezip(members, manifest=edited_manifest(members, decoder={"method": "viterbi", "lag_frames": -1})))
    with pytest.raises(BundleError, match="smoothing.sigma_frames must be a finite number >= 0, got -2"):
        load_bundle(rezip(members, manifest=edited_manifest(members, smoothing={"sigma_frames": -2})))


def test_one_set_of_decoder_defaults(tmp_path, hmm):
    """A bundle written without decoder settings, a manifest that lacks them and synthesis options not given
    all fall back to the same values (mouthpiece.decoder_defaults)."""
    from dataclasses import replace

    from mouthpiece import decoder_defaults as d
    from mouthpiece.cli import _synthesis_options
    from mouthpiece.synth import SynthesisModel, SynthesisOptions

    kwargs = {k: v for k, v in KWARGS.items() if k not in ("decoder", "smoothing")}
    written = load_bundle(write_bundle(tmp_path / "plain.mpb", hmm=hmm, **kwargs))
    assert written.manifest["decoder"] == {"method": d.METHOD, "lag_frames": d.LAG_FRAMES}
    assert written.manifest["smoothing"] == {"sigma_frames": d.SIGMA_FRAMES}
    assert SynthesisOptions() == SynthesisOptions(method=d.METHOD, sigma_frames=d.SIGMA_FRAMES)
    model = SynthesisModel.from_bundle(written)
    assert (model.defaults, model.lag_frames) == (SynthesisOptions(), d.LAG_FRAMES)
    # a manifest without the fields (or with some of them) reads as one written with the defaults
    bare = replace(written, manifest={k: v for k, v in written.manifest.items() if k not in ("decoder", "smoothing")})
    model = SynthesisModel.from_bundle(bare)
    assert (model.defaults, model.lag_frames) == (SynthesisOptions(), d.LAG_FRAMES)
    partial = replace(bare, manifest={**bare.manifest, "decoder": {"method": "posterior"}})
    model = SynthesisModel.from_bundle(partial)
    assert (model.defaults.method, model.defaults.sigma_frames, model.lag_frames) == ("posterior", d.SIGMA_FRAMES,
                                                                                      d.LAG_FRAMES)

    class NoFlags:
        method = sigma = None

    assert _synthesis_options(bare, NoFlags()) == SynthesisOptions()


# -- HMM parameters ------------------------------------------------------------------------------
def with_arrays(members, **changes) -> bytes:
    arrays = dict(np.load(io.BytesIO(members[HMM_MEMBER])))
    arrays.update(changes)
    for key in [k for k, v in changes.items() if v is None]:
        del arrays[key]
    return rezip({**members, HMM_MEMBER: npz(**arrays)})


def test_hmm_arrays_are_never_unpickled(members):
    arrays = dict(np.load(io.BytesIO(members[HMM_MEMBER])))
    arrays["means"] = np.array([{"evil": 1}], dtype=object)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    with pytest.raises(BundleError, match="hmm.npz cannot be read without pickle"):
        load_bundle(rezip({**members, HMM_MEMBER: buf.getvalue()}))


def test_hmm_not_an_npz(members):
    with pytest.raises(BundleError, match="hmm.npz is not a valid npz file"):
        load_bundle(rezip({**members, HMM_MEMBER: b"garbage"}))


def test_hmm_missing_arrays(members):
    with pytest.raises(BundleError, match=r"hmm.npz is missing arrays \['covars'\]"):
        load_bundle(with_arrays(members, covars=None))


def test_hmm_shapes(hmm, members):
    with pytest.raises(BundleError, match=r"transmat has shape \(3, 2\), expected \(3, 3\)"):
        load_bundle(with_arrays(members, transmat=hmm.transmat_[:, :2]))


def test_hmm_finite(hmm, members):
    means = hmm.means_.copy()
    means[1, 0, 2] = np.nan
    with pytest.raises(BundleError, match=r"means has 1 non-finite values \(first at \[1, 0, 2\]\)"):
        load_bundle(with_arrays(members, means=means))


def test_transmat_rows_stochastic(hmm, members):
    transmat = hmm.transmat_.copy()
    transmat[2] *= 1.001
    with pytest.raises(BundleError, match=r"transmat row 2 sums to 1.001.*not 1 \(tolerance 1e-06\)"):
        load_bundle(with_arrays(members, transmat=transmat))
    transmat = hmm.transmat_.copy()
    transmat[1] += 1e-8  # within tolerance
    load_bundle(with_arrays(members, transmat=transmat), check_graph=False)


def test_startprob_stochastic_and_non_negative(members):
    with pytest.raises(BundleError, match="startprob sums to 0.9, not 1"):
        load_bundle(with_arrays(members, startprob=np.array([0.3, 0.3, 0.3])))
    with pytest.raises(BundleError, match="startprob has negative probabilities"):
        load_bundle(with_arrays(members, startprob=np.array([1.5, -0.5, 0.0])))


def test_covariances_positive_definite(hmm, members):
    covars = hmm.covars_.copy()
    covars[1, 0] = np.diag([1.0, 1, 1, 1, 1, 1, 1, -1e-3])
    with pytest.raises(BundleError, match="covariance of state 1 component 0 is not positive-definite"):
        load_bundle(with_arrays(members, covars=covars))


def test_covariances_symmetric(hmm, members):
    covars = hmm.covars_.copy()
    covars[0, 0, 0, 1] += 0.5
    with pytest.raises(BundleError, match="covars are not symmetric"):
        load_bundle(with_arrays(members, covars=covars))


def test_hmm_dimension_must_match_manifest(members):
    other = make_hmm(dims=9).to_arrays()
    with pytest.raises(BundleError, match=r"the HMM has 9 dimensions, the manifest declares n_audio \+ len\(fap_ids\) = 8"):
        load_bundle(rezip({**members, HMM_MEMBER: npz(**other)}))


# -- the ONNX graph -----------------------------------------------------------------------------
def test_graph_not_onnx(members):
    with pytest.raises(BundleError, match="features.onnx is not a valid ONNX model"):
        load_bundle(rezip({**members, ONNX_MEMBER: b"\x08\x07garbage"}))


def test_graph_ir_version_too_new(members):
    import onnx

    model = onnx.load_model_from_string(members[ONNX_MEMBER])
    model.ir_version = 14
    with pytest.raises(BundleError, match="IR version 14; at most 13"):
        load_bundle(rezip({**members, ONNX_MEMBER: model.SerializeToString()}))


def test_graph_io_names(members):
    import onnx

    model = onnx.load_model_from_string(members[ONNX_MEMBER])
    model.graph.output[0].name = "mfcc"
    model.graph.node[-1].output[0] = "mfcc"
    with pytest.raises(BundleError, match=r"must have one output 'features', got \['mfcc'\]"):
        load_bundle(rezip({**members, ONNX_MEMBER: model.SerializeToString()}))


def test_graph_of_another_feature_count(members):
    graph = build_feature_graph(FeatureConfig(n_cepstra=4)).SerializeToString()
    with pytest.raises(BundleError, match=r"must be float \(n_frames, 4\), got dims \[None, 5\]"):
        load_bundle(rezip({**members, ONNX_MEMBER: graph}))


def test_graph_computing_something_else_is_refused(members):
    """Same shapes, other features (a different dB floor and mel range): the parity run catches it."""
    graph = build_feature_graph(FeatureConfig(n_cepstra=3, db_floor=-60.0, fmin=300.0)).SerializeToString()
    with pytest.raises(BundleError, match=r"does not compute the declared features: max abs error .* vs the librosa"):
        load_bundle(rezip({**members, ONNX_MEMBER: graph}))
