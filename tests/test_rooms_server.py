"""/ws/classroom/{room} against real servers: one in-process uvicorn (memory backend) for the protocol and a
slow receiver, and two server processes joined through Redis (the machine's on 6379, and one of our own that
we stop and restart)."""

from __future__ import annotations

import contextlib

import asyncio
import socket

import numpy as np
import pytest

from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb
from api_support import LiveServer, cached_bundle, make_settings, speech_samples
from test_rooms_backend import OwnRedis, redis_answers
from rooms_support import Participant, ServerProcess, SilentClient, eventually

JOINED, LEFT, UPDATED = pb.Presence.EVENT_JOINED, pb.Presence.EVENT_LEFT, pb.Presence.EVENT_UPDATED


def run(coro, timeout: float = 60.0):
    return asyncio.run(asyncio.wait_for(coro, timeout))


@pytest.fixture(scope="module")
def bundle():
    return cached_bundle("room-model")


@pytest.fixture(scope="module")
def pcm(shared_data) -> np.ndarray:
    """arctic_a0007 (real speech) as int16 at 16 kHz."""
    from mouthpiece.features import load_audio, resample

    y, sr = load_audio(shared_data / "speech" / "english" / "arctic_a0007.wav")
    if sr != 16000:
        y = resample(y, sr, 16000)
    return np.clip(np.rint(np.asarray(y) * 32767), -32768, 32767).astype(np.int16)


@pytest.fixture(scope="module")
def server(tmp_path_factory, bundle):
    mp = pytest.MonkeyPatch()
    mp.setenv("MOUTHPIECE_ROOM_MAX_PARTICIPANTS", "4")
    mp.setenv("MOUTHPIECE_ROOM_STALL_TIMEOUT_S", "60")
    settings = make_settings(tmp_path_factory.mktemp("rooms-data"), default_model_dir=bundle, dev_mode=True,
                             api_token="")
    srv = LiveServer(settings).start()
    mp.undo()
    yield srv
    srv.stop()


def test_room_relays_voice_and_face_presence_mute_and_a_slow_receiver_never_stalls(server, pcm):
    async def main():
        import httpx

        teacher = await Participant(server.ws, "class-1", "Teacher", role=pb.ROLE_TEACHER).connect()
        assert teacher.ready.model_id == "room-model" and teacher.state.participants == []
        fast = await Participant(server.ws, "class-1", "Fast").connect()
        assert [(p.id, p.display_name, p.role) for p in fast.state.participants] == \
            [(teacher.id, "Teacher", pb.ROLE_TEACHER)]
        assert list(fast.state.participants[0].faps.fap_ids) == [51, 52, 59, 60]
        slow = SilentClient(server.port, "class-1", "Slow")
        await eventually(lambda: len(teacher.presence(JOINED)) == 2, what="teacher told of two joins")
        long_pcm = np.concatenate([pcm] * 3)
        n_chunks = await teacher.stream(long_pcm, speed=4.0)
        await eventually(lambda: len(fast.audio_from(teacher.id)) == n_chunks, what="all audio at the fast one")
        chunks = fast.audio_from(teacher.id)
        assert b"".join(c.samples for c in chunks) == long_pcm.tobytes()  # relayed unchanged, in order
        assert [c.sequence for c in chunks] == list(range(n_chunks))
        await eventually(lambda: len(fast.fap_values(teacher.id)) > 200, what="FAP frames at the fast one")
        faps = fast.fap_values(teacher.id)
        assert np.all(np.isfinite(faps)) and faps[:, 0].std() > 1.0  # the face moves
        own = teacher.of("faps")
        assert own and own[0].faps.keyframe  # the speaker sees their own face too
        assert any(p.participant.id == teacher.id and p.participant.speaking for p in fast.presence(UPDATED))
        # A receiver that never reads does not stall the room: once the kernel buffers towards it are full,
        # it only loses its own oldest media messages, while the fast one gets everything.
        big = np.concatenate([pcm] * 4)

        def stats():
            room = httpx.get(f"{server.http}/api/rooms/class-1").json()
            return {p["name"]: p for p in room["participants"]}
        for _ in range(20):
            if stats()["Slow"]["dropped"] > 0:
                break
            n_chunks += await teacher.stream(big, chunk=4096, speed=40.0)
        await eventually(lambda: len(fast.audio_from(teacher.id)) == n_chunks, what="all audio at the fast one")
        by_name = stats()
        assert by_name["Slow"]["dropped"] > 0, by_name["Slow"]
        # every audio chunk and the FAP messages of 25 fps frames (4096-sample chunks: >= 6 frames each)
        assert by_name["Fast"]["dropped"] == 0 and by_name["Fast"]["sent"] >= n_chunks + len(fast.of("participant_faps"))
        assert len(fast.of("participant_faps")) > n_chunks // 4
        # Mute: nothing relayed while muted, the others told.
        await teacher.send(pb.ClientMessage(mute=pb.Mute(muted=True)))
        await eventually(lambda: any(p.participant.muted for p in fast.presence(UPDATED)), what="mute seen")
        before = len(fast.audio_from(teacher.id))
        await teacher.stream(pcm[:3200], speed=10.0)
        await asyncio.sleep(0.2)
        assert len(fast.audio_from(teacher.id)) == before
        await teacher.send(pb.ClientMessage(mute=pb.Mute(muted=False)))
        await teacher.stream(pcm[:3200], speed=10.0)
        await eventually(lambda: len(fast.audio_from(teacher.id)) == before + 10, what="audio after unmute")
        # A late joiner decodes the speaker's face at once (keyframe forced on join).
        late = await Participant(server.ws, "class-1", "Late").connect()
        await teacher.stream(pcm[:6400], speed=4.0)
        await eventually(lambda: len(late.fap_values(teacher.id)) > 0, what="late joiner decoding FAPs")
        assert late.decoders[teacher.id].skipped == 0
        # Leave: others told; the slow one's socket is closed by the client → removed, others told.
        await fast.leave()
        assert fast.closed[0] == 1000
        await eventually(lambda: any(p.participant.id == fast.id for p in teacher.presence(LEFT)), what="LEFT")
        slow_id = by_name["Slow"]["id"]
        slow.close()
        await eventually(lambda: any(p.participant.id == slow_id for p in teacher.presence(LEFT)), timeout=15,
                         what="dead slow socket removed")
        await teacher.close()
        await late.close()
        await eventually(lambda: "class-1" not in httpx.get(f"{server.http}/api/rooms").json()["rooms"],
                         what="room gone")
    run(main(), timeout=90)


@pytest.mark.parametrize("engine", ["batch", "session"])
def test_a_listener_gets_exactly_the_speakers_stream(tmp_path, bundle, pcm, engine):
    """A speaker's FAP frames reach a listener equal to an in-process StreamSession on the same audio (after the
    wire's quantisation), whether the server synthesises the room's speakers in its shared batch or one by one."""
    from mouthpiece.bundle import load_bundle
    from mouthpiece.synth.stream import StreamSession

    settings = make_settings(tmp_path, default_model_dir=bundle, dev_mode=True, api_token="", engine=engine)

    async def main(srv):
        speaker = await Participant(srv.ws, "exact", "Speaker", role=pb.ROLE_TEACHER).connect()
        listener = await Participant(srv.ws, "exact", "Listener").connect()
        await eventually(lambda: len(speaker.presence(JOINED)) == 1, what="speaker told of the listener")
        await speaker.stream(pcm, chunk=640, speed=4.0)
        await speaker.send(codec.end())  # the last frames are flushed, then the speaker leaves
        await speaker.wait_closed()
        await eventually(lambda: any(p.participant.id == speaker.id for p in listener.presence(LEFT)), what="LEFT")
        values = listener.fap_values(speaker.id)
        await listener.close()
        return speaker.ready, values

    with LiveServer(settings) as srv:
        ready, values = run(main(srv))
    fmt = codec.FapFormat.from_pb(ready.faps)
    assert fmt.fap_rate == 25.0  # the rooms' default rate (the model's is 100)
    session = StreamSession(load_bundle(bundle), input_rate=16000, output_rate=fmt.fap_rate,
                            backend="numpy" if engine == "batch" else "onnx")
    blocks = [session.push(pcm[o:o + 640]) for o in range(0, len(pcm), 640)] + [session.flush()]
    expected = np.vstack([b.values for b in blocks if len(b)])
    expected = codec.dequantise_faps(codec.quantise_faps(expected, fmt.quant_steps), fmt.quant_steps)
    assert values.shape == expected.shape
    np.testing.assert_array_equal(values, expected)


def test_a_failing_batch_ends_its_streams_with_internal_and_the_server_goes_on(tmp_path, bundle, pcm, monkeypatch):
    """A bug in the shared batch's tick: every participant with a stream in that batch (here both: a listener's
    microphone stream is in it too) gets Error INTERNAL and close 4015, since the batch's state is suspect; the
    room and the server go on, and the next participants stream normally."""
    import httpx

    from mouthpiece.synth.batch import StreamBatch

    settings = make_settings(tmp_path, default_model_dir=bundle, dev_mode=True, api_token="")

    def broken_tick(self, *, pushed_only=False):
        raise RuntimeError("a bug in the tick")

    async def main(srv):
        speaker = await Participant(srv.ws, "broken", "Speaker", role=pb.ROLE_TEACHER).connect()
        listener = await Participant(srv.ws, "broken", "Listener").connect()
        monkeypatch.setattr(StreamBatch, "tick", broken_tick)
        await speaker.send_audio(pcm[:640])
        await speaker.wait_closed()
        await listener.wait_closed()
        monkeypatch.undo()
        after = await Participant(srv.ws, "broken", "After").connect()
        again = await Participant(srv.ws, "broken", "Again", role=pb.ROLE_TEACHER).connect()
        await again.stream(pcm[:6400], chunk=640, speed=4.0)
        await eventually(lambda: len(after.fap_values(again.id)) > 0, what="the next speaker's face")
        await again.close()
        await after.close()
        return speaker, listener

    with LiveServer(settings) as srv:
        failed = run(main(srv))
        assert httpx.get(f"{srv.http}/healthz").json()["status"] == "ok"
    for p in failed:
        (error,) = [m.error for m in p.of("error")]
        assert error.code == codec.ErrorCode.INTERNAL and "batch tick failed" in error.message, error
        assert p.closed[0] == 4015


def test_relayed_audio_carries_its_place_in_the_fap_time_base_and_participants_their_latency(server):
    """ParticipantAudio.first_sample counts the speaker's synthesised samples: contiguous for an unmuted speaker
    whatever the chunk sizes, contiguous across a mute (sequence jumps, muted audio is not in the time base),
    exact for a late joiner; Participant.algorithmic_latency_samples is the speaker's Ready latency."""
    y = speech_samples()[:16000]
    pcm = np.clip(np.rint(y * 32767), -32768, 32767).astype(np.int16)

    def places(p: Participant, pid: int) -> list[tuple[int, int, int]]:
        return [(m.participant_audio.audio.sequence, m.participant_audio.first_sample,
                 len(m.participant_audio.audio.samples) // 2)
                for m in p.of("participant_audio") if m.participant_audio.participant == pid]

    async def main():
        teacher = await Participant(server.ws, "class-sync", "Teacher", role=pb.ROLE_TEACHER).connect()
        listener = await Participant(server.ws, "class-sync", "Listener").connect()
        latency = teacher.ready.algorithmic_latency_samples
        assert latency > 0
        [seen] = listener.state.participants
        assert seen.id == teacher.id and seen.algorithmic_latency_samples == latency
        await eventually(lambda: teacher.presence(JOINED), what="teacher told of the listener")
        assert teacher.presence(JOINED)[0].participant.algorithmic_latency_samples == \
            listener.ready.algorithmic_latency_samples
        sizes = [320, 160, 1000, 7, 4096, 513]
        i = 0
        for k in range(60):  # uneven chunks, unmuted
            n = sizes[k % len(sizes)]
            await teacher.send_audio(pcm[i % 8000:i % 8000 + n])
            i += n
        await eventually(lambda: len(places(listener, teacher.id)) == 60, what="60 chunks relayed")
        got = places(listener, teacher.id)
        assert [s for s, _, _ in got] == list(range(60))
        assert got[0][1] == 0
        assert all(b[1] == a[1] + a[2] for a, b in zip(got, got[1:])), got[:10]  # contiguous
        pushed = got[-1][1] + got[-1][2]
        assert pushed == i
        # Mute: 5 chunks not relayed and not counted; after unmute first_sample continues where it stopped.
        await teacher.send(pb.ClientMessage(mute=pb.Mute(muted=True)))
        await eventually(lambda: any(p.participant.muted for p in listener.presence(UPDATED)), what="mute seen")
        for _ in range(5):
            await teacher.send_audio(pcm[:320])
        await teacher.send(pb.ClientMessage(mute=pb.Mute(muted=False)))
        await teacher.send_audio(pcm[:320])
        await eventually(lambda: len(places(listener, teacher.id)) == 61, what="audio after unmute")
        assert places(listener, teacher.id)[-1][:2] == (65, pushed)
        pushed += 320
        # A late joiner learns the latency from RoomState and the exact place of the first chunk it gets.
        late = await Participant(server.ws, "class-sync", "Late").connect()
        assert [p.algorithmic_latency_samples for p in late.state.participants] == [latency, latency]
        await teacher.send_audio(pcm[:640])
        await eventually(lambda: places(late, teacher.id), what="late joiner gets audio")
        assert places(late, teacher.id)[0] == (66, pushed, 640)
        pushed += 640
        # FAP frames are on the same time base: none depicts a sample beyond what was pushed.
        await eventually(lambda: len(listener.fap_values(teacher.id)) > 0, what="frames")
        fmt = listener.streams[teacher.id]
        last = max(first + len(values) - 1 for first, values in listener.frames[teacher.id])
        assert last * fmt.frame_period_samples + latency <= pushed + fmt.frame_period_samples, (last, pushed)
        for p in (teacher, listener, late):
            await p.close()
    run(main(), timeout=60)


@pytest.mark.parametrize("case", ["room_mismatch", "audio_before_join", "no_hello", "bad_url_room",
                                  "second_join", "room_full"])
def test_classroom_protocol_errors(server, case):
    async def main():
        import websockets

        expected = {"room_mismatch": (4001, "differs from the room in the URL"),
                    "audio_before_join": (4002, "must send Join"),
                    "no_hello": (4002, "must be Hello"),
                    "bad_url_room": (4001, "in the URL must be"),
                    "second_join": (4002, "not accepted after Join"),
                    "room_full": (4014, "is full")}[case]
        room = "bad room!" if case == "bad_url_room" else f"err-{case}"
        others = []
        if case == "room_full":
            others = [await Participant(server.ws, room, f"p{i}").connect() for i in range(4)]
        async with websockets.connect(f"{server.ws}/ws/classroom/{room.replace(' ', '%20')}") as ws:
            join = codec.encode_message(pb.ClientMessage(join=pb.Join(room=room, display_name="x",
                                                                      role=pb.ROLE_STUDENT)))
            if case == "no_hello":
                await ws.send(join)
            elif case == "bad_url_room":
                # the server may refuse the URL before it reads anything: sending can already fail
                with contextlib.suppress(websockets.ConnectionClosed):
                    await ws.send(codec.encode_message(codec.hello(sample_rate=0)))
            else:
                await ws.send(codec.encode_message(codec.hello(sample_rate=0)))
                assert codec.decode_server_message(await ws.recv()).WhichOneof("message") == "ready"
                if case == "room_mismatch":
                    await ws.send(codec.encode_message(pb.ClientMessage(join=pb.Join(
                        room="elsewhere", display_name="x", role=pb.ROLE_STUDENT))))
                elif case == "audio_before_join":
                    await ws.send(codec.encode_message(codec.audio_chunk(0, np.zeros(320, np.int16))))
                elif case in ("second_join", "room_full"):
                    await ws.send(join)
                    if case == "second_join":
                        assert codec.decode_server_message(await ws.recv()).WhichOneof("message") == "room_state"
                        await ws.send(join)
            messages = []
            try:
                async for data in ws:
                    messages.append(codec.decode_server_message(data))
            except websockets.ConnectionClosed:
                pass
            errors = [m.error for m in messages if m.WhichOneof("message") == "error"]
            assert ws.close_code == expected[0], (ws.close_code, errors)
            assert errors and expected[1] in errors[0].message, errors
        for p in others:
            await p.close()
    run(main())


# ── two real server processes through Redis ──

def _start_pair(tmp_path, bundle, redis_url: str, prefix: str) -> tuple[ServerProcess, ServerProcess]:
    env = {"MOUTHPIECE_REDIS_URL": redis_url, "MOUTHPIECE_ROOM_REDIS_PREFIX": prefix,
           "MOUTHPIECE_ROOM_HEARTBEAT_S": "0.5", "MOUTHPIECE_ROOM_NODE_TTL_S": "3"}
    a = ServerProcess(data_dir=tmp_path / "a", default_model=bundle, env=env).start()
    b = ServerProcess(data_dir=tmp_path / "b", default_model=bundle, env=env).start()
    try:
        a.wait_ready()
        b.wait_ready()
    except Exception:
        a.stop()
        b.stop()
        raise
    return a, b


def _cleanup_redis(url: str, prefix: str) -> None:
    async def main():
        import redis.asyncio as aioredis

        r = aioredis.Redis.from_url(url)
        keys = [k async for k in r.scan_iter(f"{prefix}*")]
        if keys:
            await r.delete(*keys)
        await r.aclose()
    asyncio.run(main())


@pytest.mark.skipif(not redis_answers(), reason="no Redis answers at 127.0.0.1:6379 (.ci/run starts one)")
def test_two_server_processes_through_redis_speaker_on_a_listener_on_b(tmp_path, bundle, pcm):
    import uuid

    prefix = f"mptest:{uuid.uuid4().hex[:8]}:"
    url = "redis://127.0.0.1:6379/0"
    a, b = _start_pair(tmp_path, bundle, url, prefix)

    async def main():
        speaker = await Participant(a.ws, "xnode", "Speaker", role=pb.ROLE_TEACHER).connect()
        listener = await Participant(b.ws, "xnode", "Listener").connect()
        assert [p.display_name for p in listener.state.participants] == ["Speaker"]
        assert listener.id != speaker.id
        await eventually(lambda: speaker.presence(JOINED), what="speaker on A told that B's listener joined")
        n = await speaker.stream(pcm, speed=2.0)
        await eventually(lambda: len(listener.audio_from(speaker.id)) == n, what="all audio on B")
        assert b"".join(c.samples for c in listener.audio_from(speaker.id)) == pcm.tobytes()
        frames = len(pcm) // 640  # 25 fps, the rooms' default
        await eventually(lambda: len(listener.fap_values(speaker.id)) > 0.8 * frames, what="FAPs on B")
        faps = listener.fap_values(speaker.id)
        assert faps[:, 0].std() > 1.0 and np.ptp(faps[:, 1]) > 5.0  # A's face moves on B
        assert listener.decoders[speaker.id].skipped == 0
        assert a.rooms()["cluster"]["up"] and b.rooms()["cluster"]["received"] > 0
        await speaker.leave()
        await eventually(lambda: listener.presence(LEFT), what="B told that A's speaker left")
        await listener.close()
    try:
        run(main(), timeout=60)
    finally:
        a.stop()
        b.stop()
        _cleanup_redis(url, prefix)


@pytest.mark.slow
def test_two_server_processes_survive_a_redis_outage(tmp_path, bundle, pcm):
    import shutil

    if shutil.which("redis-server") is None:
        pytest.skip("redis-server is not installed (apt-get install redis-server; .ci/run does)")
    redis = OwnRedis(tmp_path).start()
    a, b = _start_pair(tmp_path, bundle, redis.url, "outage:")

    async def main():
        speaker = await Participant(a.ws, "r", "Speaker").connect()
        local = await Participant(a.ws, "r", "LocalListener").connect()
        far = await Participant(b.ws, "r", "FarListener").connect()
        await speaker.stream(pcm[:8000], speed=4.0)
        await eventually(lambda: len(far.audio_from(speaker.id)) == 25, what="cross-node before the outage")
        await asyncio.to_thread(redis.stop)
        await eventually(lambda: not a.rooms()["cluster"]["up"], what="A noticing the outage")
        before_far = len(far.audio_from(speaker.id))
        before_local = len(local.audio_from(speaker.id))
        await speaker.stream(pcm[:8000], speed=4.0)
        await eventually(lambda: len(local.audio_from(speaker.id)) == before_local + 25,
                         what="the room on A keeps working during the outage")
        assert len(far.audio_from(speaker.id)) == before_far
        await asyncio.to_thread(redis.start)
        await eventually(lambda: a.rooms()["cluster"]["up"] and b.rooms()["cluster"]["up"], timeout=15,
                         what="both reconnected")
        await asyncio.sleep(0.5)
        n_far = len(far.audio_from(speaker.id))
        frames_far = len(far.fap_values(speaker.id))
        await speaker.stream(pcm[8000:24000], speed=4.0)
        await eventually(lambda: len(far.audio_from(speaker.id)) == n_far + 50, what="cross-node resumed")
        await eventually(lambda: len(far.fap_values(speaker.id)) > frames_far, what="FAPs on B after the outage")
        for p in (speaker, local, far):
            await p.close()
    try:
        run(main(), timeout=90)
    finally:
        a.stop()
        b.stop()
        redis.stop()
