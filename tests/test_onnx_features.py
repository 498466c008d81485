"""The ONNX feature graph equals the librosa reference (max abs error <= 1e-3) on real and generated audio."""

from __future__ import annotations

import numpy as np
import onnx
import pytest

from mouthpiece.errors import AudioError, InputError, ModelError
from mouthpiece.features import FeatureConfig, load_audio, mfcc, resample
from mouthpiece.features.onnx_graph import (
    FEATURES_OUTPUT,
    IR_VERSION,
    OPSET,
    PCM_INPUT,
    OnnxFeatureExtractor,
    build_feature_graph,
    build_frames_graph,
    config_from_graph,
    make_session,
)
from mouthpiece.features.reference import power_spectrogram, static_features

SR = 16000
TOL = 1e-3
pytestmark = pytest.mark.filterwarnings("ignore:n_fft=.*too large")

CONFIGS = {
    "paper": FeatureConfig.paper(),
    "rich": FeatureConfig.rich(),
    "c0_delta2": FeatureConfig(energy="c0", n_cepstra=12, deltas=2, delta_width=7),
    "8k_small": FeatureConfig(sr=8000, n_fft=256, win_length=200, hop_length=80, n_mels=24, n_cepstra=8,
                              deltas=1, fmin=60.0, fmax=3800.0, db_floor=-80.0),
}


def generated_signals(seconds: float = 0.6) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(7)
    n = int(seconds * SR)
    t = np.arange(n) / SR
    return {
        "silence": np.zeros(n, np.float32),
        "tone_440": (0.3 * np.sin(2 * np.pi * 440 * t)).astype(np.float32),
        "tone_3k_full_scale": (0.999 * np.sin(2 * np.pi * 3000 * t)).astype(np.float32),
        "white_noise": (0.1 * rng.standard_normal(n)).astype(np.float32),
        "clipped": np.clip(4.0 * np.sin(2 * np.pi * 200 * t), -1.0, 1.0).astype(np.float32),
        "square_full_scale": np.sign(np.sin(2 * np.pi * 125 * t) + 1e-9).astype(np.float32),
        "dc": np.full(n, 0.5, np.float32),
        "near_floor_noise": (1e-5 * rng.standard_normal(n)).astype(np.float32),
        "near_floor_tone": (3e-5 * np.sin(2 * np.pi * 1000 * t)).astype(np.float32),
        "impulse": np.eye(1, n, n // 2, dtype=np.float32)[0],
        "silence_then_burst": np.concatenate([np.zeros(n // 2), 0.8 * rng.standard_normal(n - n // 2)]).astype(np.float32),
    }


@pytest.fixture(scope="module")
def extractors():
    return {name: OnnxFeatureExtractor(config) for name, config in CONFIGS.items()}


def test_graph_is_valid_and_loadable_by_onnxruntime_web():
    model = build_feature_graph(FeatureConfig.rich())
    onnx.checker.check_model(model, full_check=True)
    assert model.ir_version == IR_VERSION <= 13
    assert [(o.domain, o.version) for o in model.opset_import] == [("", OPSET)]
    (inp,) = model.graph.input
    (out,) = model.graph.output
    assert inp.name == PCM_INPUT and inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim] == ["n_samples"]
    assert out.name == FEATURES_OUTPUT
    assert [d.dim_param or d.dim_value for d in out.type.tensor_type.shape.dim] == ["n_frames", 26]
    # No MelWeightMatrix op: the librosa filterbank is a constant.
    assert "MelWeightMatrix" not in {n.op_type for n in model.graph.node}
    assert config_from_graph(model) == FeatureConfig.rich()


@pytest.mark.parametrize("config_name", sorted(CONFIGS))
@pytest.mark.parametrize("signal_name", sorted(generated_signals()))
def test_graph_matches_librosa_on_generated_signals(extractors, config_name, signal_name):
    config = CONFIGS[config_name]
    y = generated_signals()[signal_name]
    if config.sr != SR:
        y = resample(y, SR, config.sr)
    ref = mfcc(y, config.sr, config)
    out = extractors[config_name](y)
    assert out.shape == ref.shape and out.dtype == np.float32
    err = np.abs(out.astype(np.float64) - ref)
    assert err.max() <= TOL, f"max abs error {err.max():.3g} at {np.unravel_index(err.argmax(), err.shape)}"


def test_graph_matches_librosa_on_real_speech(shared_data, extractors):
    files = sorted((shared_data / "speech" / "english").glob("*.wav"))
    assert files, "no English speech in shared data"
    for path in files:
        y, sr = load_audio(path)
        y = resample(y, sr, SR)[: 20 * SR]
        for name in ("paper", "rich"):
            ref = mfcc(y, SR, CONFIGS[name])
            err = np.abs(extractors[name](y).astype(np.float64) - ref)
            assert err.max() <= TOL, f"{path.name} {name}: max abs error {err.max():.3g}"


def test_graph_matches_librosa_on_av_audio(shared_data, extractors):
    import av

    clips = sorted((shared_data / "av" / "grid").rglob("*.mpg"))[:2]
    if not clips:
        pytest.skip("no GRID clips in shared data")
    for path in clips:
        with av.open(str(path)) as container:
            resampler = av.AudioResampler(format="flt", layout="mono", rate=SR)
            chunks = [
                r.to_ndarray().ravel()
                for frame in container.decode(audio=0)
                for r in resampler.resample(frame)
            ]
        y = np.concatenate(chunks).astype(np.float32)
        ref = mfcc(y, SR, CONFIGS["rich"])
        err = np.abs(extractors["rich"](y).astype(np.float64) - ref)
        assert err.max() <= TOL, f"{path.name}: max abs error {err.max():.3g}"


@pytest.mark.filterwarnings("ignore:n_fft=.*too large")
@pytest.mark.parametrize("n_samples", [160, 161, 319, 320, 511, 512, 513, 1000, 16001])
def test_frame_count_equals_librosa_for_any_length(extractors, n_samples, rng):
    y = (0.2 * rng.standard_normal(n_samples)).astype(np.float32)
    ref = mfcc(y, SR, CONFIGS["rich"])
    out = extractors["rich"](y)
    assert out.shape == ref.shape == (1 + n_samples // 160, 26)
    assert np.abs(out - ref).max() <= TOL


def test_float32_graph_is_within_tolerance_on_speech_like_signals(rng):
    """The float32 variant (documented as less exact on pure tones) holds 1e-3 on broadband audio."""
    config = FeatureConfig.rich()
    y = (0.1 * rng.standard_normal(SR)).astype(np.float32)
    out = OnnxFeatureExtractor(config, compute_dtype="float32")(y)
    assert np.abs(out - mfcc(y, SR, config)).max() <= TOL


def test_frames_graph_equals_the_static_part_of_the_reference(rng):
    config = FeatureConfig.rich()
    y = (0.1 * rng.standard_normal(4000)).astype(np.float32)
    padded = np.pad(y, config.n_fft // 2)
    t = np.arange(1 + y.size // config.hop_length)
    frames = padded[t[:, None] * config.hop_length + np.arange(config.n_fft)[None, :]]
    session = make_session(build_frames_graph(config).SerializeToString())
    static = session.run(["static"], {"frames": frames})[0]
    ref = static_features(power_spectrogram(y, config), config)
    assert static.shape == (t.size, config.n_static)
    np.testing.assert_allclose(static, ref, atol=1e-9)


def test_extractor_from_bytes_reads_the_config_and_resamples(rng):
    config = FeatureConfig.paper()
    extractor = OnnxFeatureExtractor(build_feature_graph(config).SerializeToString())
    assert extractor.config == config
    y = (0.1 * rng.standard_normal(22050)).astype(np.float32)
    np.testing.assert_allclose(extractor(y, 22050), mfcc(y, 22050, config), atol=TOL)
    pcm16 = (y * 20000).astype(np.int16)
    np.testing.assert_allclose(extractor(pcm16, 22050), mfcc(pcm16, 22050, config), atol=TOL)


def test_extractor_refuses_bad_audio_and_bad_graphs():
    extractor = OnnxFeatureExtractor(FeatureConfig.paper())
    with pytest.raises(AudioError, match="too short: 100 samples"):
        extractor(np.zeros(100, np.float32))
    with pytest.raises(AudioError, match="non-finite"):
        extractor(np.full(1000, np.nan, np.float32))
    with pytest.raises(ModelError, match="onnxruntime cannot load"):
        OnnxFeatureExtractor(b"not an onnx graph", config=FeatureConfig.paper())
    with pytest.raises(ModelError, match="compute_dtype"):
        build_feature_graph(FeatureConfig.paper(), compute_dtype="float16")


# -- streaming -------------------------------------------------------------------------------------
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from mouthpiece.features.streaming import NumpyStatic, OnnxStatic, StreamingFeatures  # noqa: E402

STREAM_CONFIGS = {"paper": FeatureConfig.paper(), "rich": FeatureConfig.rich(), "c0_delta2": CONFIGS["c0_delta2"]}


def stream_signal(n: int = 5000, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    t = np.arange(n) / SR
    return (0.3 * np.sin(2 * np.pi * 300 * t * (1 + t)) + 0.05 * rng.standard_normal(n)).astype(np.float32)


def push_in_chunks(stream: StreamingFeatures, y: np.ndarray, sizes: list[int]) -> np.ndarray:
    stream.reset()
    out, i, k = [], 0, 0
    while i < y.size:
        size = sizes[k % len(sizes)]
        k += 1
        out.append(stream.push(y[i : i + size]))
        i += size
    out.append(stream.flush())
    return np.concatenate(out)


@pytest.fixture(scope="module")
def backends():
    return {name: {"numpy": NumpyStatic(c), "onnx": OnnxStatic(c)} for name, c in STREAM_CONFIGS.items()}


@pytest.mark.parametrize("config_name", sorted(STREAM_CONFIGS))
@pytest.mark.parametrize("backend", ["numpy", "onnx"])
def test_streaming_whole_signal_matches_librosa(backends, config_name, backend):
    config = STREAM_CONFIGS[config_name]
    y = stream_signal()
    stream = StreamingFeatures(config, backend=backends[config_name][backend])
    out = stream.process(y)
    ref = mfcc(y, SR, config)
    assert out.shape == ref.shape
    assert np.abs(out - ref).max() <= TOL
    assert stream.frames_emitted == ref.shape[0]


chunk_sizes = st.lists(st.one_of(st.integers(1, 7), st.integers(8, 400), st.integers(401, 20000)), min_size=1, max_size=12)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sizes=chunk_sizes, n=st.integers(160, 4000), config_name=st.sampled_from(sorted(STREAM_CONFIGS)))
def test_numpy_streaming_is_exactly_chunking_invariant(backends, sizes, n, config_name):
    config = STREAM_CONFIGS[config_name]
    y = stream_signal(n)
    stream = StreamingFeatures(config, backend=backends[config_name]["numpy"])
    whole = stream.process(y)
    chunked = push_in_chunks(stream, y, sizes)
    np.testing.assert_array_equal(chunked, whole)
    assert np.abs(whole - mfcc(y, SR, config)).max() <= TOL


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sizes=chunk_sizes, n=st.integers(160, 3000), config_name=st.sampled_from(["paper", "c0_delta2"]))
def test_onnx_streaming_is_chunking_invariant_to_round_off(backends, sizes, n, config_name):
    config = STREAM_CONFIGS[config_name]
    y = stream_signal(n, seed=n)
    stream = StreamingFeatures(config, backend=backends[config_name]["onnx"])
    whole = stream.process(y)
    # one onnxruntime run per push: GEMM blocking may flip the last float32 bit between chunkings
    np.testing.assert_allclose(push_in_chunks(stream, y, sizes), whole, rtol=2e-7, atol=1e-6)
    assert np.abs(whole - mfcc(y, SR, config)).max() <= TOL


def test_onnx_streaming_equals_the_offline_graph(backends, extractors):
    y = stream_signal(16000, seed=11)
    stream = StreamingFeatures(CONFIGS["rich"], backend=backends["rich"]["onnx"])
    streamed = push_in_chunks(stream, y, [160])
    offline = extractors["rich"](y)
    # float64 inside both; batch-size-dependent GEMM rounding may flip the last float32 bit at most.
    np.testing.assert_allclose(streamed, offline, rtol=2e-7, atol=1e-6)


def test_frames_become_final_with_the_declared_lookahead(backends):
    config = FeatureConfig.rich()  # deltas: look-ahead 256 + 2 * 160 samples
    stream = StreamingFeatures(config, backend=backends["rich"]["numpy"])
    assert stream.lookahead_samples == 256 + 2 * 160
    y = stream_signal(4000)
    got = 0
    for i in range(y.size):
        got += stream.push(y[i : i + 1]).shape[0]
        received = i + 1
        # Frame t is out exactly when samples up to t*hop + lookahead (exclusive) are in.
        expected = max(0, (received - stream.lookahead_samples) // config.hop_length + 1)
        assert got == expected == stream.frames_emitted, received
    assert stream.centre_samples(3, 2).tolist() == [480, 640]


def test_stream_accepts_int16_and_refuses_misuse(backends):
    config = FeatureConfig.paper()
    stream = StreamingFeatures(config, backend=backends["paper"]["numpy"])
    y = stream_signal(3000)
    pcm = (y * 32767).astype(np.int16)
    out = np.concatenate([stream.push(pcm[:1234]), stream.push(pcm[1234:]), stream.flush()])
    np.testing.assert_allclose(out, mfcc(pcm, SR, config), atol=TOL)
    with pytest.raises(InputError, match="flushed"):
        stream.push(pcm)
    stream.reset()
    assert stream.push(np.zeros(0, np.float32)).shape == (0, 4)
    with pytest.raises(AudioError, match="1-D"):
        stream.push(np.zeros((10, 2), np.float32))
    with pytest.raises(AudioError, match="non-finite"):
        stream.push(np.array([0.0, np.inf], np.float32))
    with pytest.raises(InputError, match="backend must be"):
        StreamingFeatures(config, backend="cuda")
    with pytest.raises(InputError, match="different FeatureConfig"):
        StreamingFeatures(config, backend=backends["rich"]["numpy"])
    assert StreamingFeatures(config, backend="numpy").flush().shape == (0, 4)


@pytest.mark.parametrize("signal_name", ["tone_3k_full_scale", "clipped", "near_floor_tone", "white_noise"])
def test_fft_variant_of_the_graph_matches_librosa(signal_name):
    config = FeatureConfig.rich()
    y = generated_signals()[signal_name]
    out = OnnxFeatureExtractor(build_feature_graph(config, dft="fft").SerializeToString())(y)
    assert np.abs(out - mfcc(y, SR, config)).max() <= TOL
