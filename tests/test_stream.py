"""StreamSession: chunking independence, equality with offline synthesis, timestamps, latency, errors."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from corpus_factory import make_synthesis_model, make_utterance
from mouthpiece.errors import InputError
from mouthpiece.features.streaming import StreamingFeatures
from mouthpiece.synth import StreamSession, SynthesisModel, SynthesisOptions, synthesize_visual


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return make_synthesis_model(tmp_path_factory.mktemp("stream"), "stream-test")


@pytest.fixture(scope="module")
def speech():
    audio, _ = make_utterance(np.random.default_rng(11), seconds=2.0)
    return audio


def run_stream(session: StreamSession, audio: np.ndarray, chunks) -> tuple[np.ndarray, np.ndarray, list[int]]:
    blocks, start = [], 0
    for size in chunks:
        blocks.append(session.push(audio[start : start + size]))
        start += size
    blocks.append(session.push(audio[start:]))
    blocks.append(session.flush())
    firsts = [b.first_index for b in blocks]
    values = np.vstack([b.values for b in blocks])
    stamps = np.concatenate([b.sample_index for b in blocks])
    return values, stamps, firsts


def offline(model: SynthesisModel, audio: np.ndarray, method: str, step: int = 1) -> np.ndarray:
    features = StreamingFeatures(model.feature_config, backend="numpy").process(audio)
    return synthesize_visual(model.avmap, features, SynthesisOptions(method, 2.0), step)


@pytest.mark.parametrize("method", ["viterbi", "posterior"])
def test_long_lag_equals_offline_exactly(model, speech, method):
    session = StreamSession(model, lag_frames=10_000, method=method, backend="numpy")
    values, stamps, _ = run_stream(session, speech, [1600] * 5)
    reference = offline(model, speech, method)
    assert values.shape == reference.shape
    np.testing.assert_allclose(values, reference, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(stamps, np.arange(len(values)) * 160)


@settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(chunks=st.lists(st.integers(min_value=1, max_value=7000), min_size=1, max_size=12), method=st.sampled_from(["viterbi", "posterior"]))
def test_output_does_not_depend_on_chunking(model, speech, chunks, method):
    whole, _, _ = run_stream(StreamSession(model, method=method, lag_frames=3, backend="numpy"), speech, [])
    pieces, stamps, firsts = run_stream(StreamSession(model, method=method, lag_frames=3, backend="numpy"), speech, chunks)
    # Equal up to round-off: BLAS may sum a product of k rows in another order than one of k' rows.
    assert pieces.shape == whole.shape
    np.testing.assert_allclose(pieces, whole, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(stamps, np.arange(len(pieces)) * 160)


def test_frames_are_numbered_without_gaps(model, speech):
    session = StreamSession(model, backend="numpy")
    count = 0
    for start in range(0, len(speech), 480):
        block = session.push(speech[start : start + 480])
        assert block.first_index == count
        count += len(block)
    assert session.flush().first_index == count


def test_decimated_output_equals_offline_decimation(model, speech):
    session = StreamSession(model, output_rate=25, lag_frames=10_000, backend="numpy")
    values, stamps, _ = run_stream(session, speech, [800] * 10)
    reference = offline(model, speech, "viterbi", step=4)
    np.testing.assert_allclose(values, reference, atol=1e-9)
    np.testing.assert_array_equal(stamps, np.arange(len(values)) * 640)


def test_onnx_backend_matches_numpy_backend(model, speech):
    a, _, _ = run_stream(StreamSession(model, backend="onnx"), speech, [320] * 20)
    b, _, _ = run_stream(StreamSession(model, backend="numpy"), speech, [320] * 20)
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_short_lag_stays_close_to_offline(model, speech):
    values, _, _ = run_stream(StreamSession(model, lag_frames=4, backend="numpy"), speech, [160] * 200)
    reference = offline(model, speech, "viterbi")
    assert np.corrcoef(values[:, 0], reference[:, 0])[0, 1] > 0.9


def test_latency_adds_feature_lookahead_lag_and_smoothing(model):
    session = StreamSession(model, lag_frames=4, sigma_frames=2.0)
    # paper features: n_fft / 2 = 256 samples; lag 4 hops; Gaussian radius ceil(2.5 * 2) = 5 hops
    assert session.latency_samples == 256 + (4 + 5) * 160
    assert session.latency_ms == pytest.approx(106.0)


def test_each_frame_arrives_once_its_latency_has_passed(model, speech):
    session = StreamSession(model, lag_frames=2, sigma_frames=1.0, backend="numpy")
    received = 0
    for n in range(160, len(speech), 160):
        received += len(session.push(speech[n - 160 : n]))
        # every frame whose centre + latency <= n samples must be out, and no later one
        expected = (n - session.latency_samples) // 160 + 1
        assert received == max(0, expected)


def test_int16_and_other_input_rates(model, speech):
    pcm = (speech * 32767).astype(np.int16)
    a, _, _ = run_stream(StreamSession(model, backend="numpy"), pcm, [640] * 40)
    b, _, _ = run_stream(StreamSession(model, backend="numpy"), speech, [640] * 40)
    np.testing.assert_allclose(a, b, atol=5.0)
    import soxr

    speech48 = soxr.resample(speech, 16000, 48000)
    c, _, _ = run_stream(StreamSession(model, input_rate=48000, backend="numpy"), speech48, [1920] * 40)
    assert abs(len(c) - len(b)) <= 2
    n = min(len(b), len(c))
    assert np.corrcoef(b[:n, 0], c[:n, 0])[0, 1] > 0.95


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"method": "beam"}, "decoder method"),
        ({"lag_frames": -1}, "lag_frames must be >= 0"),
        ({"output_rate": 30}, "must divide the feature rate 100"),
        ({"input_rate": 0}, "input sample rate must be positive"),
        ({"backend": "gpu"}, "feature backend"),
    ],
)
def test_bad_options(model, kwargs, message):
    with pytest.raises(InputError, match=message):
        StreamSession(model, **kwargs)


def test_push_after_flush_is_refused(model, speech):
    session = StreamSession(model, backend="numpy")
    session.push(speech[:1600])
    session.flush()
    with pytest.raises(InputError, match="already ended"):
        session.push(speech[:160])
