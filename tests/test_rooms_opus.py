"""Classroom rooms with Opus voices and per-listener FAP batching, against a real server (and two through Redis):
Opus packets are relayed untouched with first_sample in decoded samples, a speaker's frames are coded once per
batching in use, a listener at 200 ms batches receives a speaker's face in under 1 kbit/s, bad packets end only
their sender."""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass

import numpy as np
import pytest

from mouthpiece.wire import codec, opus
from mouthpiece.wire import stream_pb2 as pb
from mouthpiece.wire.hello import AudioDecoder
from api_support import LiveServer, cached_bundle, make_settings
from test_rooms_server import _cleanup_redis, _start_pair, bundle, pcm, redis_answers  # noqa: F401
from rooms_support import Participant, eventually

pytestmark = pytest.mark.timeout(240)
JOINED, LEFT = pb.Presence.EVENT_JOINED, pb.Presence.EVENT_LEFT
OPUS = pb.SAMPLE_ENCODING_OPUS


def run(coro, timeout: float = 90.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


@dataclass
class Peer(Participant):
    """A Participant whose Hello chooses the encoding and the batching it receives."""

    encoding: int = pb.SAMPLE_ENCODING_PCM16LE
    batch_ms: float | None = None

    def hello_message(self) -> pb.ClientMessage:
        return codec.hello(sample_rate=0, encoding=self.encoding, fap_batch_ms=self.batch_ms)

    async def stream_packets(self, packets: list[bytes], *, skip: set[int] = frozenset(), speed: float = 4.0) -> int:
        start, n = time.monotonic(), 0
        for i, packet in enumerate(packets):
            if i not in skip:
                await self.ws.send(codec.encode_message(codec.audio_chunk(i, packet)))
                n += 1
            delay = start + (i + 1) * 0.02 / speed - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
        return n

    def fap_messages(self, pid: int) -> list[tuple[pb.FapFrames, int]]:
        return [(r.msg.participant_faps.faps, r.size) for r in self.received
                if r.msg.WhichOneof("message") == "participant_faps" and r.msg.participant_faps.participant == pid]


@pytest.fixture(scope="module")
def packets(pcm) -> list[bytes]:
    return opus.encode_opus(np.concatenate([pcm] * 3), 16000, bitrate=24000, application="lowdelay")


@pytest.fixture(scope="module")
def server(tmp_path_factory, bundle):
    settings = make_settings(tmp_path_factory.mktemp("rooms-opus"), default_model_dir=bundle, dev_mode=True,
                             api_token="")
    with LiveServer(settings) as srv:
        yield srv


def session_frames(bundle, samples: list[np.ndarray], fmt: codec.FapFormat) -> np.ndarray:
    from mouthpiece.bundle import load_bundle
    from mouthpiece.synth.stream import StreamSession

    session = StreamSession(load_bundle(bundle), input_rate=16000, output_rate=fmt.fap_rate, backend="numpy")
    blocks = [session.push(s) for s in samples] + [session.flush()]
    values = np.vstack([b.values for b in blocks if len(b)])
    return codec.dequantise_faps(codec.quantise_faps(values, fmt.quant_steps), fmt.quant_steps)


def test_opus_voice_is_relayed_untouched_and_each_listener_gets_its_batching(server, bundle, packets):
    lost = {40, 41}

    async def main():
        speaker = await Peer(server.ws, "opus-1", "Speaker", role=pb.ROLE_TEACHER, encoding=OPUS).connect()
        fine = await Peer(server.ws, "opus-1", "Fine").connect()  # the room default: every frame at once
        saver = await Peer(server.ws, "opus-1", "Saver", batch_ms=200.0).connect()
        assert speaker.ready.encoding == OPUS and speaker.ready.faps.frame_period_samples == 640  # 25 fps
        assert saver.ready.fap_batch_ms == pytest.approx(200.0) and fine.ready.fap_batch_ms == 0.0
        (seen,) = saver.state.participants[:1]
        assert seen.audio_encoding == OPUS and seen.display_name == "Speaker"
        await eventually(lambda: len(speaker.presence(JOINED)) == 2, what="speaker told of both listeners")
        assert {p.participant.display_name: p.participant.fap_batch_ms for p in speaker.presence(JOINED)} == \
            {"Fine": 0.0, "Saver": 200.0}
        t0 = time.monotonic()
        n = await speaker.stream_packets(packets, skip=lost)
        seconds = time.monotonic() - t0
        await speaker.send(codec.end())
        await speaker.wait_closed()
        for who in (fine, saver):
            await eventually(lambda: any(p.participant.id == speaker.id for p in who.presence(LEFT)), what="LEFT")
        chunks = [m.participant_audio for m in fine.of("participant_audio")]
        await fine.close()
        await saver.close()
        return speaker, fine, saver, chunks, n, seconds

    speaker, fine, saver, chunks, n, seconds = run(main())
    # the packets arrive untouched; first_sample counts decoded samples and jumps over the lost ones
    sent = [i for i in range(len(packets)) if i not in lost]
    assert [c.audio.samples for c in chunks] == [packets[i] for i in sent] and len(chunks) == n
    assert [c.audio.sequence for c in chunks] == sent
    assert [c.first_sample for c in chunks] == [320 * i for i in sent]
    # both listeners see the face the server computed from the decoded (and concealed) audio
    fmt = codec.FapFormat.from_pb(speaker.ready.faps)
    dec = AudioDecoder(OPUS, 16000)
    expected = session_frames(bundle, [dec.decode(pb.AudioChunk(sequence=i, samples=packets[i])) for i in sent], fmt)
    np.testing.assert_array_equal(fine.fap_values(speaker.id), expected)
    np.testing.assert_array_equal(saver.fap_values(speaker.id), expected)
    # the saver gets five frames (200 ms) per message, the other one frame
    sizes = [m.n_frames for m, _ in saver.fap_messages(speaker.id)]
    assert all(k == 5 for k in sizes[:-1]) and 1 <= sizes[-1] <= 5, sizes
    assert max(m.n_frames for m, _ in fine.fap_messages(speaker.id)[:-1]) <= 2
    # FAP bytes per speaker on the saver's socket, with the WebSocket frame header (2 bytes, unmasked)
    audio_seconds = len(packets) * 0.02
    fap_bits = sum(8 * (size + 2) for _, size in saver.fap_messages(speaker.id)) / audio_seconds
    fine_bits = sum(8 * (size + 2) for _, size in fine.fap_messages(speaker.id)) / audio_seconds
    assert fap_bits <= 1000.0, fap_bits
    assert fine_bits > 2 * fap_bits, (fine_bits, fap_bits)


def test_a_corrupt_packet_ends_only_its_speaker(server, packets):
    async def main():
        bad = await Peer(server.ws, "opus-2", "Bad", encoding=OPUS).connect()
        good = await Peer(server.ws, "opus-2", "Good", encoding=OPUS).connect()
        listener = await Peer(server.ws, "opus-2", "Listener", batch_ms=200.0).connect()
        await bad.stream_packets(packets[:10])
        await bad.ws.send(codec.encode_message(codec.audio_chunk(10, b"\xff\xff")))
        await bad.wait_closed()
        n = await good.stream_packets(packets[:100])
        await eventually(lambda: len(listener.audio_from(good.id)) == n, what="the good speaker's audio")
        await eventually(lambda: any(p.participant.id == bad.id for p in listener.presence(LEFT)), what="LEFT")
        await eventually(lambda: len(listener.fap_values(good.id)) >= 40, what="the good speaker's face")  # 2 s at 25 fps
        errors = [m.error for m in bad.of("error")]
        await good.close()
        await listener.close()
        return bad.closed, errors

    closed, errors = run(main())
    assert closed[0] == 4001 and errors and errors[0].code == codec.ErrorCode.BAD_MESSAGE
    assert "AudioChunk 10" in errors[0].message and "not an Opus packet" in errors[0].message


@pytest.mark.skipif(not redis_answers(), reason="no Redis answers at 127.0.0.1:6379 (.ci/run starts one)")
def test_batching_across_two_instances(tmp_path, bundle, packets):
    """Speaker on A (Opus), listeners on B with 200 ms and on A with none: B's listener gets 5-frame messages
    coded on A for it (its batching travels in its presence), A's listener single frames, both the same face."""
    import uuid

    prefix = f"mptest:{uuid.uuid4().hex[:8]}:"
    url = "redis://127.0.0.1:6379/0"
    a, b = _start_pair(tmp_path, bundle, url, prefix)

    async def main():
        speaker = await Peer(a.ws, "xbatch", "Speaker", encoding=OPUS).connect()
        near = await Peer(a.ws, "xbatch", "Near").connect()
        far = await Peer(b.ws, "xbatch", "Far", batch_ms=200.0).connect()
        await eventually(lambda: len(speaker.presence(JOINED)) == 2, what="speaker told of both")
        n = await speaker.stream_packets(packets[:200])
        await eventually(lambda: len(far.audio_from(speaker.id)) == n, what="all audio on B")
        await eventually(lambda: len(far.fap_values(speaker.id)) >= 80, what="FAPs on B")  # 4 s at 25 fps
        await eventually(lambda: len(near.fap_values(speaker.id)) >= len(far.fap_values(speaker.id)), what="near")
        result = far.fap_messages(speaker.id), far.fap_values(speaker.id), near.fap_values(speaker.id)
        for p in (speaker, near, far):
            await p.close()
        return result

    try:
        messages, far_values, near_values = run(main())
    finally:
        a.stop()
        b.stop()
        _cleanup_redis(url, prefix)
    assert [m.n_frames for m, _ in messages] == [5] * len(messages)
    np.testing.assert_array_equal(far_values, near_values[:len(far_values)])
