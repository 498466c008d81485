"""WebSocket /ws/synthesize against a real uvicorn server: streaming equals in-process synthesis, and every bad
input gets its Error code and close code while other sessions go on."""

from __future__ import annotations

import asyncio
import socket
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.asyncio.client import connect
from websockets.exceptions import ConnectionClosed

from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb
from mouthpiece.wire.codec import CloseCode
from api_support import FAPS, LiveServer, auth, cached_bundle, make_settings, speech_samples

pytestmark = pytest.mark.timeout(240)

MAX_CHUNK = 4000


@pytest.fixture(scope="module")
def default_bundle() -> Path:
    return cached_bundle("default-test", name="Default test model", seed=1)


@pytest.fixture(scope="module")
def server(tmp_path_factory, default_bundle):
    settings = make_settings(tmp_path_factory.mktemp("data"), default_model_dir=default_bundle,
                             idle_timeout_s=1.5, max_audio_chunk_samples=MAX_CHUNK, max_message_bytes=16384,
                             send_queue_frames=8, send_timeout_s=1.0, end_grace_s=0.3)
    with LiveServer(settings) as srv:
        yield srv


@pytest.fixture(scope="module")
def pcm() -> np.ndarray:
    """Real speech as int16 at 16 kHz (arctic_a0009 via ../shared/data; a generated voiced signal otherwise)."""
    y = speech_samples("arctic_a0007.wav")
    return np.clip(np.rint(y * 32768.0), -32768, 32767).astype(np.int16)


def run(coro):
    return asyncio.run(coro)


class Result:
    def __init__(self) -> None:
        self.messages: list[pb.ServerMessage] = []
        self.close_code: int | None = None
        self.close_reason = ""

    def of(self, case: str) -> list:
        return [getattr(m, case) for m in self.messages if m.WhichOneof("message") == case]

    @property
    def error(self) -> pb.Error:
        errors = self.of("error")
        assert len(errors) == 1, (self.close_code, self.close_reason, self.messages[-3:])
        return errors[0]


async def converse(url: str, frames, *, pause: float = 0.0, **kw) -> Result:
    """Send ``frames`` (bytes / str / ClientMessage), then read until the server closes."""
    res = Result()
    async with connect(url + "/ws/synthesize", max_size=None, **kw) as ws:
        async def reader():
            try:
                async for data in ws:
                    res.messages.append(codec.decode_server_message(data))
            except ConnectionClosed:
                pass

        task = asyncio.create_task(reader())
        try:
            for frame in frames:
                if isinstance(frame, (pb.ClientMessage,)):
                    frame = frame.SerializeToString()
                await ws.send(frame)
                if pause:
                    await asyncio.sleep(pause)
        except ConnectionClosed:
            pass
        await asyncio.wait_for(task, 30)
        res.close_code = ws.close_code
        res.close_reason = ws.close_reason or ""
    return res


def chunks(pcm: np.ndarray, size: int = 320, start_seq: int = 0):
    return [codec.audio_chunk(start_seq + i, pcm[o:o + size]) for i, o in enumerate(range(0, len(pcm), size))]


def decode_stream(res: Result) -> tuple[pb.Ready, np.ndarray, np.ndarray]:
    """(Ready, quantised frames (n, n_faps), first frame index of every FapFrames message)."""
    (ready,) = res.of("ready")
    fmt = codec.FapFormat.from_pb(ready.faps)
    previous, frames, firsts = None, [], []
    for msg in res.of("faps"):
        q = codec.decode_fap_frames(msg, fmt.n_faps, previous=previous)
        firsts.append(msg.first_frame)
        if len(q):
            previous = q[-1]
            frames.append(q)
    return ready, np.vstack(frames) if frames else np.zeros((0, fmt.n_faps), np.int32), np.array(firsts)


def reference_frames(bundle_path: Path, pcm: np.ndarray, size: int, output_rate: float | None = None) -> np.ndarray:
    """The same audio through an in-process StreamSession, quantised like the wire."""
    from mouthpiece.bundle import load_bundle
    from mouthpiece.synth.stream import StreamSession

    session = StreamSession(load_bundle(bundle_path), input_rate=16000, output_rate=output_rate)
    blocks = [session.push(pcm[o:o + size]) for o in range(0, len(pcm), size)] + [session.flush()]
    values = np.vstack([b.values for b in blocks if len(b)])
    return codec.quantise_faps(values, codec.default_fap_format(session.fap_ids).quant_steps), session


def expect_error(res: Result, code: codec.ErrorCode, *fragments: str) -> None:
    err = res.error
    assert err.code == int(code), (err, res.close_code)
    assert res.close_code == int(codec.close_code(code)), (res.close_code, err.message)
    for fragment in fragments:
        assert fragment in err.message, err.message


# ───────────────────────────── the good path ─────────────────────────────


def test_stream_speech_equals_in_process_session(server, pcm, default_bundle):
    res = run(converse(server.ws, [codec.hello(), *chunks(pcm, 320), codec.end()]))
    assert res.close_code == CloseCode.NORMAL, (res.close_code, res.messages[-1:])
    ready, q, firsts = decode_stream(res)
    assert ready.model_id == "default-test" and ready.model_name == "Default test model"
    assert ready.sample_rate == 16000 and ready.encoding == pb.SAMPLE_ENCODING_PCM16LE
    assert list(ready.faps.fap_ids) == [51, 52, 59, 60] 
    assert list(ready.faps.quant_steps) == list(codec.default_fap_format(FAPS).quant_steps)
    assert ready.faps.frame_period_samples == 160 and ready.feature_rate == 100.0
    assert ready.max_audio_chunk_samples == MAX_CHUNK
    expected, session = reference_frames(default_bundle, pcm, 320)
    assert ready.algorithmic_latency_samples == session.latency_samples > 0
    assert q.shape == expected.shape and q.shape[0] >= len(pcm) // 160
    np.testing.assert_array_equal(q, expected)
    assert len(res.of("end")) == 1 and res.messages[-1].WhichOneof("message") == "end"
    assert np.all(np.diff(firsts) > 0) and firsts[0] == 0
    assert np.ptp(q[:, 0]) > 0  # the face moves


@pytest.mark.parametrize("engine", ["batch", "session"])
def test_fap_batching_sends_fewer_larger_messages_with_the_same_frames(tmp_path, default_bundle, pcm, engine):
    """fap_batch_ms = 200 at 25 fps: every FapFrames message but the last carries a multiple of five frames
    (more when more were ready at once, as when audio arrives faster than real time), the same values."""
    settings = make_settings(tmp_path, default_model_dir=default_bundle, engine=engine, fap_batch_ms=200.0)
    with LiveServer(settings) as srv:
        res = run(converse(srv.ws, [codec.hello(fap_rate=25.0), *chunks(pcm, 320), codec.end()]))
    assert res.close_code == CloseCode.NORMAL, (res.close_code, res.messages[-1:])
    ready, q, firsts = decode_stream(res)
    sizes = [m.n_frames for m in res.of("faps")]
    assert len(sizes) >= 2 and all(n >= 5 and n % 5 == 0 for n in sizes[:-1]) and sizes[-1] >= 1, sizes
    assert list(firsts) == list(np.cumsum([0] + sizes[:-1]))
    expected, _ = reference_frames(default_bundle, pcm, 320, output_rate=25.0)
    np.testing.assert_array_equal(q, expected)


def message_sizes(res: Result) -> list[int]:
    return [m.n_frames for m in res.of("faps")]


def test_hello_chooses_the_batching_per_connection(server, pcm, default_bundle):
    """Hello.fap_batch_ms overrides the server's default (here 0) for that connection only; Ready says what is in
    effect; the frames are the same whatever the batching."""
    expected, _ = reference_frames(default_bundle, pcm, 320, output_rate=25.0)
    for asked, frames in ((200.0, 5), (120.0, 3), (30.0, 1), (0.0, 1), (None, 1)):
        res = run(converse(server.ws, [codec.hello(fap_rate=25.0, fap_batch_ms=asked), *chunks(pcm, 320),
                                       codec.end()]))
        assert res.close_code == CloseCode.NORMAL, (asked, res.close_code)
        ready, q, _ = decode_stream(res)
        assert ready.fap_batch_ms == pytest.approx(0.0 if frames == 1 else 40.0 * frames), asked
        sizes = message_sizes(res)
        assert all(n >= frames and n % frames == 0 for n in sizes[:-1]), (asked, sizes)
        np.testing.assert_array_equal(q, expected)


def test_hello_can_turn_the_servers_batching_off(tmp_path, default_bundle, pcm):
    # the session engine: each 40 ms chunk yields its one frame at once, so unbatched means one frame per message
    settings = make_settings(tmp_path, default_model_dir=default_bundle, fap_batch_ms=200.0, engine="session")
    with LiveServer(settings) as srv:
        default = run(converse(srv.ws, [codec.hello(fap_rate=25.0), *chunks(pcm, 640), codec.end()]))
        off = run(converse(srv.ws, [codec.hello(fap_rate=25.0, fap_batch_ms=0.0), *chunks(pcm, 640), codec.end()]))
    assert decode_stream(default)[0].fap_batch_ms == pytest.approx(200.0)
    assert decode_stream(off)[0].fap_batch_ms == 0.0
    assert min(message_sizes(default)[:-1]) >= 5 and max(message_sizes(off)[:-1]) <= 2  # the last: End's flush
    np.testing.assert_array_equal(decode_stream(default)[1], decode_stream(off)[1])


def test_fap_rate_25_and_big_chunks(server, pcm, default_bundle):
    res = run(converse(server.ws, [codec.hello(fap_rate=25.0), *chunks(pcm, 4000), codec.end()]))
    assert res.close_code == CloseCode.NORMAL
    ready, q, _ = decode_stream(res)
    assert ready.faps.frame_period_samples == 640
    expected, _ = reference_frames(default_bundle, pcm, 4000, output_rate=25.0)
    np.testing.assert_array_equal(q, expected)


def test_uploaded_model_streams_and_offline_equals_stream_with_long_lag(server, pcm, tmp_path):
    """A model whose decoder lag covers the utterance: the streamed frames equal offline synthesis."""
    from mouthpiece.bundle import load_bundle
    from mouthpiece.features.onnx_graph import OnnxFeatureExtractor
    from mouthpiece.synth import SynthesisOptions, synthesize
    from api_support import build_bundle

    path = build_bundle(tmp_path / "long.mpb", model_id="long-lag", seed=3, lag_frames=5000)
    with httpx.Client(base_url=server.http, timeout=60) as http:
        r = http.post("/api/models", content=path.read_bytes(), headers=auth())
        assert r.status_code == 201, r.text
        try:
            res = run(converse(server.ws, [codec.hello(model_id="long-lag"), *chunks(pcm, 1600), codec.end()]))
        finally:
            assert http.delete("/api/models/long-lag", headers=auth()).status_code == 200
    assert res.close_code == CloseCode.NORMAL
    ready, q, _ = decode_stream(res)
    assert ready.model_id == "long-lag"
    bundle = load_bundle(path)
    hmm_map = bundle.hmm.split(bundle.feature_config.n_features)
    y = pcm.astype(np.float32) / 32768.0
    features = OnnxFeatureExtractor(bundle.onnx_bytes, config=bundle.feature_config)(y)
    track = synthesize(hmm_map, bundle.feature_config, list(bundle.fap_ids), y, 16000,
                       SynthesisOptions(method="viterbi", sigma_frames=1.5), features=features)
    assert q.shape == track.values.shape
    # equal up to the wire's quantisation (|error| <= step / 2)
    err = np.abs(codec.dequantise_faps(q, ready.faps.quant_steps) - track.values)
    assert err.max() <= max(ready.faps.quant_steps) / 2 + 1e-3, err.max()
    assert np.ptp(track.values[:, 0]) > 8  # and the track is not trivially flat


# ───────────────────────────── bad inputs: Error code, close code, message ─────────────────────────────


BAD_CASES = {
    "text frame": (["hello there"], codec.ErrorCode.BAD_MESSAGE, ["text frame"]),
    "garbage bytes": ([b"\xff\xfe\x00garbage\x07"], codec.ErrorCode.BAD_MESSAGE, ["not a valid ClientMessage"]),
    "empty frame": ([b""], codec.ErrorCode.BAD_MESSAGE, ["empty frame"]),
    "audio before hello": ([codec.audio_chunk(0, np.zeros(160, np.int16))], codec.ErrorCode.UNEXPECTED_MESSAGE,
                           ["first message must be Hello, got audio"]),
    "end before hello": ([codec.end()], codec.ErrorCode.UNEXPECTED_MESSAGE, ["first message must be Hello, got end"]),
    "second hello": ([codec.hello(), codec.hello()], codec.ErrorCode.UNEXPECTED_MESSAGE, ["second Hello"]),
    "unknown model": ([codec.hello(model_id="no-such-model")], codec.ErrorCode.UNKNOWN_MODEL,
                      ["no model with id 'no-such-model'", "default-test"]),
    "wrong sample rate": ([codec.hello(sample_rate=44100)], codec.ErrorCode.UNSUPPORTED_SAMPLE_RATE,
                          ["44100 Hz", "runs at 16000 Hz"]),
    "protocol version": ([codec.hello(protocol_version=2)], codec.ErrorCode.PROTOCOL_VERSION,
                         ["protocol_version 2"]),
    "unknown encoding": ([codec.hello(encoding=3)], codec.ErrorCode.UNSUPPORTED_ENCODING,
                         ["encoding 3 is unknown"]),
    "opus sample rate": ([codec.hello(encoding=pb.SAMPLE_ENCODING_OPUS, sample_rate=44100)],
                         codec.ErrorCode.UNSUPPORTED_SAMPLE_RATE, ["44100 Hz is not an Opus rate"]),
    "fap rate too high": ([codec.hello(fap_rate=150.0)], codec.ErrorCode.UNSUPPORTED_FAP_RATE,
                          ["150.0", "100 fps"]),
    "fap batch too long": ([codec.hello(fap_batch_ms=5000.0)], codec.ErrorCode.BAD_MESSAGE,
                           ["Hello.fap_batch_ms 5000.0", "1000 ms"]),
    "out of order": ([codec.hello(), codec.audio_chunk(0, np.zeros(160, np.int16)),
                      codec.audio_chunk(5, np.zeros(160, np.int16))], codec.ErrorCode.OUT_OF_ORDER,
                     ["sequence 5 received, expected 1"]),
    "odd pcm bytes": ([codec.hello(), pb.ClientMessage(audio=pb.AudioChunk(sequence=0, samples=b"\x01\x02\x03"))],
                      codec.ErrorCode.BAD_MESSAGE, ["3 bytes", "even byte count"]),
    "chunk too long": ([codec.hello(), codec.audio_chunk(0, np.zeros(MAX_CHUNK + 1, np.int16))],
                       codec.ErrorCode.MESSAGE_TOO_LARGE, [f"{MAX_CHUNK + 1} samples", f"at most {MAX_CHUNK}"]),
    "oversize message": ([codec.hello(), b"\x12" + b"\x00" * 20000], codec.ErrorCode.MESSAGE_TOO_LARGE,
                         ["20001 bytes exceeds the limit of 16384"]),
    "join on synthesize": ([codec.hello(), pb.ClientMessage(join=pb.Join(room="r1", display_name="A",
                                                                         role=pb.ROLE_STUDENT))],
                           codec.ErrorCode.UNEXPECTED_MESSAGE, ["join is not accepted on /ws/synthesize"]),
    "audio after end": ([codec.hello(), codec.audio_chunk(0, np.zeros(1600, np.int16)), codec.end(),
                         codec.audio_chunk(1, np.zeros(160, np.int16))], codec.ErrorCode.UNEXPECTED_MESSAGE,
                        ["audio received after End"]),
}


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_input(server, case):
    frames, code, fragments = BAD_CASES[case]
    res = run(converse(server.ws, frames))
    expect_error(res, code, *fragments)


def test_far_oversize_frame_is_refused_by_the_websocket_layer(server, pcm, default_bundle):
    """Above 4 x max_message_bytes the protocol layer closes with 1009 (RFC 6455 Message Too Big) before the
    frame is buffered for the app, so there is no Error message (proto/README.md); the server serves on."""
    limit = 4 * server.settings.max_message_bytes
    res = run(converse(server.ws, [codec.hello(), b"\x12" + b"\x00" * limit]))
    assert res.close_code == 1009, (res.close_code, res.close_reason)
    assert res.of("error") == []
    good = run(converse(server.ws, [codec.hello(), *chunks(pcm, 1600), codec.end()]))
    assert good.close_code == CloseCode.NORMAL
    np.testing.assert_array_equal(decode_stream(good)[1], reference_frames(default_bundle, pcm, 1600)[0])


def test_idle_timeout_before_hello_and_mid_stream(server):
    res = run(converse(server.ws, []))  # connects, sends nothing
    expect_error(res, codec.ErrorCode.IDLE_TIMEOUT, "no message from the client for 1.5 s")
    res = run(converse(server.ws, [codec.hello(), codec.audio_chunk(0, np.zeros(320, np.int16))]))
    expect_error(res, codec.ErrorCode.IDLE_TIMEOUT, "idle timeout")
    assert len(res.of("ready")) == 1


def test_idle_timer_rearms_while_the_client_keeps_sending(server):
    """Messages 0.6 s apart for 4.2 s (well past the 1.5 s idle timeout): the one re-armed idle timer counts
    from the latest message, so the stream ends normally."""
    frames = [codec.hello(), *(codec.audio_chunk(i, np.zeros(320, np.int16)) for i in range(7)), codec.end()]
    res = run(converse(server.ws, frames, pause=0.6))
    assert res.close_code == CloseCode.NORMAL, res
    assert len(res.of("end")) == 1


def test_bad_sessions_do_not_disturb_a_good_one(server, pcm, default_bundle):
    async def good():
        # paced a little so that the bad sessions run while this one streams
        return await converse(server.ws, [codec.hello(), *chunks(pcm, 1600), codec.end()], pause=0.01)

    async def main():
        bad = [converse(server.ws, BAD_CASES[c][0]) for c in sorted(BAD_CASES)]
        return await asyncio.gather(good(), *bad)

    results = run(main())
    res = results[0]
    assert res.close_code == CloseCode.NORMAL
    expected, _ = reference_frames(default_bundle, pcm, 1600)
    np.testing.assert_array_equal(decode_stream(res)[1], expected)
    for case, bad in zip(sorted(BAD_CASES), results[1:]):
        assert bad.close_code == int(codec.close_code(BAD_CASES[case][1])), case
    with httpx.Client(base_url=server.http) as http:
        health = http.get("/healthz").json()
    assert health["status"] == "ok" and health["sessions"] == 0


@pytest.mark.parametrize("engine", ["batch", "session"])
def test_slow_client_is_disconnected_with_too_slow(tmp_path, default_bundle, pcm, engine):
    """A client that sends audio but never reads: bounded queue, then Error TOO_SLOW and close 4012.

    Small socket buffers on both ends so that the kernel absorbs neither megabytes of FAP frames (server
    SO_SNDBUF, client SO_RCVBUF) nor a backlog of audio (client SO_SNDBUF, server SO_RCVBUF); the server's own
    buffering is the queue plus the transport's 64 KiB. The batch engine sends one FapFrames message per tick
    (all the frames of the audio pushed since the last one), so a client streaming faster than real time fills
    the 64 KiB with fewer, bigger messages; a 2 ms tick makes it fill in seconds, as with one message per chunk."""
    settings = make_settings(tmp_path, default_model_dir=default_bundle, send_queue_frames=8, send_timeout_s=0.5,
                             idle_timeout_s=10, engine=engine, tick_ms=2.0, error_send_timeout_s=30.0)

    async def main(srv):
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 4096)
        sock.connect(("127.0.0.1", srv.port))
        res = Result()
        sent = 0
        async with connect(srv.ws + "/ws/synthesize", sock=sock, max_queue=1, max_size=None) as ws:
            await ws.send(codec.hello().SerializeToString())
            deadline = time.monotonic() + 60
            try:
                # 10 ms chunks. 60,000 of them (10 minutes of audio) make far more FAP bytes than the queue
                # (8 messages), the transport (64 KiB) and the 4 KiB socket buffers hold, so the server must hit
                # TOO_SLOW whether or not it keeps reading our audio meanwhile; stop there, or when our sends
                # block because the server stopped reading, then give it time to decide. The server keeps
                # trying to deliver the Error for error_send_timeout_s (30 s here), longer than this takes.
                while time.monotonic() < deadline and sent < 60_000:
                    o = (sent * 160) % (len(pcm) - 160)
                    await asyncio.wait_for(ws.send(codec.audio_chunk(sent, pcm[o:o + 160]).SerializeToString()),
                                           2.0)
                    sent += 1
            except (ConnectionClosed, TimeoutError):
                pass  # the server stopped reading (it is waiting for us to read) or closed
            await asyncio.sleep(2.0)
            # start reading now: what is buffered, then the Error and the close frame
            try:
                async for data in ws:
                    res.messages.append(codec.decode_server_message(data))
            except ConnectionClosed:
                pass
            res.close_code = ws.close_code
        return res, sent

    with LiveServer(settings, sndbuf=4096, rcvbuf=4096) as srv:
        res, sent = run(main(srv))
        with httpx.Client(base_url=srv.http) as http:
            assert http.get("/healthz").json()["sessions"] == 0
    expect_error(res, codec.ErrorCode.TOO_SLOW, "not reading its FAP frames", "limit 8")
    frames = sum(m.n_frames for m in res.of("faps"))
    assert frames < sent  # cut off: it did not get a frame for everything it sent


def test_session_limit(tmp_path, default_bundle, pcm):
    settings = make_settings(tmp_path, default_model_dir=default_bundle, max_sessions=2, idle_timeout_s=5)

    async def main(srv):
        async with connect(srv.ws + "/ws/synthesize") as a, connect(srv.ws + "/ws/synthesize") as b:
            for ws in (a, b):
                await ws.send(codec.hello().SerializeToString())
                assert codec.decode_server_message(await ws.recv()).WhichOneof("message") == "ready"
            refused = await converse(srv.ws, [codec.hello()])
            # the two admitted sessions still work
            await a.send(codec.audio_chunk(0, pcm[:3200]).SerializeToString())
            got = codec.decode_server_message(await a.recv())
        after = await converse(srv.ws, [codec.hello(), codec.end()])  # a slot is free again
        return refused, got, after

    with LiveServer(settings) as srv:
        refused, got, after = run(main(srv))
    expect_error(refused, codec.ErrorCode.TOO_MANY_SESSIONS, "limit of 2 concurrent sessions")
    assert got.WhichOneof("message") == "faps"
    assert after.close_code == CloseCode.NORMAL and len(after.of("end")) == 1
