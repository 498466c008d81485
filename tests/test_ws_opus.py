"""/ws/synthesize with Hello.encoding = OPUS against a real server: real speech encoded by PyAV's libopus, decoded
by the server before synthesis. The frames equal an in-process StreamSession fed the same decoded samples; a
sequence gap is concealed and keeps the time base; a corrupt packet ends only its own stream."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest

from mouthpiece.wire import codec, opus
from mouthpiece.wire import stream_pb2 as pb
from mouthpiece.wire.codec import CloseCode, ErrorCode
from mouthpiece.wire.hello import AudioDecoder
from api_support import LiveServer, make_settings
from test_ws import converse, decode_stream, default_bundle, expect_error, pcm, run  # noqa: F401 - fixtures

pytestmark = pytest.mark.timeout(240)

OPUS = pb.SAMPLE_ENCODING_OPUS


@pytest.fixture(scope="module", params=["batch", "session"])
def server(request, tmp_path_factory, default_bundle):  # noqa: F811
    settings = make_settings(tmp_path_factory.mktemp("data"), default_model_dir=default_bundle,
                             engine=request.param, idle_timeout_s=5.0, end_grace_s=0.3)
    with LiveServer(settings) as srv:
        yield srv


@pytest.fixture(scope="module")
def packets(pcm) -> list[bytes]:  # noqa: F811
    return opus.encode_opus(pcm, 16000, bitrate=24000)


def reference(bundle, samples: list[np.ndarray], output_rate: float | None = None) -> np.ndarray:
    """The decoded chunks through an in-process StreamSession, quantised like the wire."""
    from mouthpiece.bundle import load_bundle
    from mouthpiece.synth.stream import StreamSession

    session = StreamSession(load_bundle(bundle), input_rate=16000, output_rate=output_rate)
    blocks = [session.push(s) for s in samples] + [session.flush()]
    values = np.vstack([b.values for b in blocks if len(b)])
    return codec.quantise_faps(values, codec.default_fap_format(session.fap_ids).quant_steps)


def opus_chunks(packets: list[bytes], skip: set[int] = frozenset()) -> list[pb.ClientMessage]:
    return [codec.audio_chunk(i, p) for i, p in enumerate(packets) if i not in skip]


def test_opus_stream_equals_a_session_on_the_decoded_audio(server, packets, default_bundle):  # noqa: F811
    res = run(converse(server.ws, [codec.hello(encoding=OPUS, sample_rate=48000, fap_rate=25.0),
                                   *opus_chunks(packets), codec.end()]))
    assert res.close_code == CloseCode.NORMAL, (res.close_code, res.messages[-1:])
    ready, q, _ = decode_stream(res)
    assert ready.encoding == OPUS and ready.sample_rate == 16000 and ready.faps.frame_period_samples == 640
    dec = AudioDecoder(OPUS, 16000)
    samples = [dec.decode(m.audio) for m in opus_chunks(packets)]
    np.testing.assert_array_equal(q, reference(default_bundle, samples, 25.0))
    assert q.shape[0] == sum(map(len, samples)) // 640 + 1
    assert np.ptp(q[:, 1]) > 0  # the face moves


def test_lost_chunks_are_concealed_and_keep_the_time_base(server, packets, default_bundle):  # noqa: F811
    lost = {10, 30, 31, 90}
    res = run(converse(server.ws, [codec.hello(encoding=OPUS), *opus_chunks(packets, lost), codec.end()]))
    assert res.close_code == CloseCode.NORMAL, (res.close_code, res.messages[-1:])
    _, q, _ = decode_stream(res)
    full = run(converse(server.ws, [codec.hello(encoding=OPUS), *opus_chunks(packets), codec.end()]))
    _, q_full, _ = decode_stream(full)
    assert q.shape == q_full.shape  # as many frames as without loss: the time base holds
    dec = AudioDecoder(OPUS, 16000)
    samples = [dec.decode(m.audio) for m in opus_chunks(packets, lost)]
    assert dec.opus.concealed_packets == 4
    np.testing.assert_array_equal(q, reference(default_bundle, samples))
    # before the first loss (chunk 10 = frame 20 at 100 fps) the face is the lossless one, and it stays close after
    np.testing.assert_array_equal(q[:16], q_full[:16])
    for j in range(q.shape[1]):
        assert np.corrcoef(q[:, j], q_full[:, j])[0, 1] > 0.95, j


def test_corrupt_packet_ends_only_its_stream(server, packets, default_bundle):  # noqa: F811
    async def both():
        bad = [codec.hello(encoding=OPUS), *opus_chunks(packets[:20]),
               codec.audio_chunk(20, b"\x4b\x00"), *opus_chunks(packets[21:40])]
        good = [codec.hello(encoding=OPUS), *opus_chunks(packets), codec.end()]
        return await asyncio.gather(converse(server.ws, bad, pause=0.002), converse(server.ws, good, pause=0.002))

    bad_res, good_res = run(both())
    expect_error(bad_res, ErrorCode.BAD_MESSAGE, "AudioChunk 20", "not an Opus packet")
    assert bad_res.of("faps")  # the frames of the 20 good chunks before it went out first
    assert good_res.close_code == CloseCode.NORMAL
    dec = AudioDecoder(OPUS, 16000)
    np.testing.assert_array_equal(decode_stream(good_res)[1],
                                  reference(default_bundle, [dec.decode(m.audio) for m in opus_chunks(packets)]))


@pytest.mark.parametrize("frames, code, fragments", [
    (lambda p: [codec.audio_chunk(0, p[0]), codec.audio_chunk(0, p[1])], ErrorCode.OUT_OF_ORDER,
     ["sequence 0 received, expected 1 or later"]),
    (lambda p: [codec.audio_chunk(0, p[0]), codec.audio_chunk(500, p[1])], ErrorCode.OUT_OF_ORDER,
     ["gap of 499 Opus packets"]),
    (lambda p: [codec.audio_chunk(0, b"\x4c" + b"\x00" * 30)], ErrorCode.BAD_MESSAGE, ["stereo"]),
    # code 2 (two frames of different sizes) whose first frame is longer than the packet
    (lambda p: [codec.audio_chunk(0, p[0]), codec.audio_chunk(1, b"\x4a\xfa\x00\x00")], ErrorCode.BAD_MESSAGE,
     ["AudioChunk 1", "not an Opus packet"]),
])
def test_bad_opus_input(server, packets, frames, code, fragments):
    res = run(converse(server.ws, [codec.hello(encoding=OPUS), *frames(packets)]))
    expect_error(res, code, *fragments)
