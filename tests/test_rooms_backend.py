"""Fan-out backends and the cluster: memory:// (two clusters on one bus), the real Redis at 127.0.0.1:6379,
and a Redis outage (a redis-server of our own on a free port, stopped and started again)."""

from __future__ import annotations

import asyncio
import shutil
import socket
import subprocess
import time
import uuid
from pathlib import Path

import pytest

from mouthpiece.errors import InputError
from mouthpiece.rooms.backend import (BackendUnavailable, MemoryBackend, MemoryBus, RedisBackend,
                                      backend_from_url)
from mouthpiece.rooms.cluster import LOCAL_ID_BASE, Cluster
from mouthpiece.rooms.hub import Hub, ParticipantInfo
from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb

REDIS_URL = "redis://127.0.0.1:6379/0"
JOINED, LEFT = pb.Presence.EVENT_JOINED, pb.Presence.EVENT_LEFT


def run(coro):
    return asyncio.run(coro)


def info(name: str) -> ParticipantInfo:
    return ParticipantInfo(id=0, display_name=name, model_id="m", faps=codec.default_fap_format().to_pb())


async def next_message(member, timeout: float = 3.0, case: str | None = None) -> pb.ServerMessage:
    deadline = time.monotonic() + timeout
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            raise TimeoutError(f"no {case or 'message'} for participant {member.id} within {timeout} s")
        data = await asyncio.wait_for(member.queue.get(), remaining)
        msg = codec.decode_server_message(data)
        if case is None or msg.WhichOneof("message") == case:
            return msg


async def wait_for(predicate, timeout: float = 5.0, what: str = "condition") -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise TimeoutError(f"{what} not reached within {timeout} s")
        await asyncio.sleep(0.01)


async def redis_subscribed(channel: str, url: str = REDIS_URL, timeout: float = 5.0) -> None:
    """Wait until the Redis server counts a subscriber of ``channel``."""
    import redis.asyncio as aioredis

    r = aioredis.Redis.from_url(url)
    try:
        async def count() -> int:
            return dict(await r.pubsub_numsub(channel)).get(channel.encode(), 0)
        deadline = time.monotonic() + timeout
        while await count() == 0:
            if time.monotonic() > deadline:
                raise TimeoutError(f"no subscriber of {channel!r} within {timeout} s")
            await asyncio.sleep(0.01)
    finally:
        await r.aclose()


def audio_message(pid: int, seq: int) -> bytes:
    return codec.encode_message(pb.ServerMessage(participant_audio=pb.ParticipantAudio(
        participant=pid, audio=pb.AudioChunk(sequence=seq, samples=b"\x01\x00" * 160))))


def redis_answers(url: str = REDIS_URL) -> bool:
    async def ping():
        import redis.asyncio as aioredis

        r = aioredis.Redis.from_url(url, socket_connect_timeout=0.5, socket_timeout=0.5)
        try:
            return await r.ping()
        finally:
            await r.aclose()
    try:
        return bool(asyncio.run(ping()))
    except Exception:  # noqa: BLE001
        return False


needs_redis = pytest.mark.skipif(not redis_answers(), reason="no Redis answers at 127.0.0.1:6379 "
                                                               "(.ci/run starts one)")


def test_backend_from_url():
    assert isinstance(backend_from_url(None), MemoryBackend) and backend_from_url(None).local_only
    assert isinstance(backend_from_url("memory://"), MemoryBackend)
    backend = backend_from_url("redis://:hunter2@example:6380/1", prefix="x:")
    assert isinstance(backend, RedisBackend) and backend.prefix == "x:"
    with pytest.raises(InputError, match="scheme 'kafka'"):
        backend_from_url("kafka://host")
    from mouthpiece.rooms.backend import _safe_url
    assert "hunter2" not in _safe_url("redis://:hunter2@example:6380/1")


async def _two_clusters(make_backend, **kw):
    a = Cluster(Hub(), make_backend(), heartbeat_s=0.2, node_ttl_s=1.0, **kw)
    b = Cluster(Hub(), make_backend(), heartbeat_s=0.2, node_ttl_s=1.0, **kw)
    await a.start(wait_s=2)
    await b.start(wait_s=2)
    assert a.up and b.up
    return a, b


async def _cross_node_scenario(a: Cluster, b: Cluster, room: str) -> None:
    speaker = await a.join(room, info("Speaker"))
    state = (await next_message(speaker, case="room_state")).room_state
    assert state.participant_id == speaker.id and list(state.participants) == []
    listener = await b.join(room, info("Listener"))
    state = (await next_message(listener, case="room_state")).room_state
    assert [p.display_name for p in state.participants] == ["Speaker"]  # learnt from the presence store
    assert state.participants[0].id == speaker.id != listener.id
    joined = (await next_message(speaker, case="presence")).presence
    assert joined.event == JOINED and joined.participant.display_name == "Listener"
    await wait_for(lambda: speaker.want_keyframe, what="keyframe request on the speaker's node")
    for seq in range(5):
        a.relay(speaker, audio_message(speaker.id, seq))
    got = [(await next_message(listener, case="participant_audio")).participant_audio for _ in range(5)]
    assert [g.audio.sequence for g in got] == list(range(5)) and {g.participant for g in got} == {speaker.id}
    a.update(speaker, muted=True)
    upd = (await next_message(listener, case="presence")).presence
    assert upd.event == pb.Presence.EVENT_UPDATED and upd.participant.muted
    b.leave(listener)
    left = (await next_message(speaker, case="presence")).presence
    assert left.event == LEFT and left.participant.id == listener.id
    a.leave(speaker)


def test_memory_bus_two_clusters_relay_presence_and_leave():
    async def main():
        bus = MemoryBus()
        a, b = await _two_clusters(lambda: MemoryBackend(bus))
        try:
            await _cross_node_scenario(a, b, "r1")
        finally:
            await a.stop()
            await b.stop()
        assert bus.hashes == {}
    run(main())


def test_memory_default_is_process_local_and_allocates_room_ids():
    async def main():
        c = Cluster(Hub(), MemoryBackend())
        await c.start()
        try:
            m1, m2 = await c.join("r", info("a")), await c.join("r", info("b"))
            assert (m1.id, m2.id) == (1, 2)
            assert not c.clustered and c.published == 0
            assert c.relay(m1, audio_message(m1.id, 0)) == 1
            got = (await next_message(m2, case="participant_audio")).participant_audio
            assert got.participant == m1.id
            assert m1.queue.get_nowait() is not None  # the room state …
            assert codec.decode_server_message(m1.queue.get_nowait()).presence.event == JOINED  # … then b
            assert m1.queue.get_nowait() is None  # never its own media
        finally:
            await c.stop()
    run(main())


def test_dead_instance_is_dropped_when_its_heartbeat_expires():
    async def main():
        bus = MemoryBus()
        a, b = await _two_clusters(lambda: MemoryBackend(bus))
        try:
            mine = await a.join("r", info("here"))
            await b.join("r", info("there"))
            assert (await next_message(mine, case="presence")).presence.event == JOINED
            # b's process "dies": its tasks stop, nobody says goodbye, the heartbeat key expires.
            for task in b._tasks:
                task.cancel()
            left = (await next_message(mine, timeout=4, case="presence")).presence
            assert left.event == LEFT
            assert list(bus.hashes["r"]) == [mine.id]
        finally:
            await a.stop()
    run(main())


class _Closable:
    def __init__(self, hang: bool = False, own_cancel: bool = False) -> None:
        self.hang, self.own_cancel = hang, own_cancel
        self.started = asyncio.Event()
        self.closed = False

    async def aclose(self) -> None:
        self.started.set()
        if self.own_cancel:  # a driver that raises a CancelledError of its own while nobody cancels us
            raise asyncio.CancelledError
        if self.hang:
            try:
                await asyncio.sleep(0.5)  # within _quiet_close's 1 s timeout
            finally:
                self.closed = True
            return
        self.closed = True


def test_quiet_close_lets_the_callers_cancellation_through_after_closing_everything():
    from mouthpiece.rooms.backend import _quiet_close

    async def main():
        slow, other = _Closable(hang=True), _Closable()
        task = asyncio.create_task(_quiet_close(slow, other))
        await slow.started.wait()
        task.cancel()
        with pytest.raises(asyncio.CancelledError):
            await task
        assert task.cancelled()
        assert slow.closed and other.closed  # the cancellation did not skip the second close

        # a CancelledError that is not a cancellation of the caller stays swallowed, like any close error
        odd, after = _Closable(own_cancel=True), _Closable()
        await _quiet_close(odd, after)
        assert after.closed
    run(main())


@needs_redis
def test_redis_two_clusters_relay_presence_and_ids():
    async def main():
        prefix = f"mptest:{uuid.uuid4().hex[:8]}:"
        a, b = await _two_clusters(lambda: RedisBackend(REDIS_URL, prefix=prefix))
        try:
            await _cross_node_scenario(a, b, "room-1")
            m = await b.join("room-1", info("again"))
            assert m.id == 3  # INCR per room: ids are never reused
            assert a.published > 0 and b.received > 0
        finally:
            await a.stop()
            await b.stop()
        import redis.asyncio as aioredis
        r = aioredis.Redis.from_url(REDIS_URL)
        try:
            assert await r.hlen(f"{prefix}room:room-1:members") == 0
            await r.delete(f"{prefix}room:room-1:seq", *[k async for k in r.scan_iter(f"{prefix}*")])
        finally:
            await r.aclose()
    run(main())


@needs_redis
def test_redis_backend_interface():
    async def main():
        prefix = f"mptest:{uuid.uuid4().hex[:8]}:"
        backend = RedisBackend(REDIS_URL, prefix=prefix)
        with pytest.raises(BackendUnavailable, match="not connected"):
            await backend.publish("x", b"y")
        await backend.connect()
        try:
            async with backend.subscribe(prefix + "ch") as sub:
                await redis_subscribed(prefix + "ch")  # SUBSCRIBE is not confirmed before a PUBLISH on another link
                await backend.publish(prefix + "ch", b"\x00binary\xff")
                await backend.publish_many([(prefix + "ch", b"two"), (prefix + "other", b"no")])
                it = aiter(sub)
                assert await asyncio.wait_for(anext(it), 2) == b"\x00binary\xff"
                assert await asyncio.wait_for(anext(it), 2) == b"two"
            assert [await backend.allocate_id("r") for _ in range(3)] == [1, 2, 3]
            await backend.presence_put("r", 5, b"abc")
            assert await backend.presence_all("r") == {5: b"abc"}
            await backend.presence_remove("r", 5)
            assert await backend.presence_all("r") == {}
            await backend.heartbeat("n1", 5)
            assert await backend.nodes_alive(["n1", "n2"]) == {"n1"}
        finally:
            import redis.asyncio as aioredis
            r = aioredis.Redis.from_url(REDIS_URL)
            keys = [k async for k in r.scan_iter(f"{prefix}*")]
            if keys:
                await r.delete(*keys)
            await r.aclose()
            await backend.disconnect()
    run(main())


# ── a Redis outage, with a redis-server of our own ──

def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class OwnRedis:
    """A redis-server process on a free loopback port (never the machine's 6379)."""

    def __init__(self, workdir: Path) -> None:
        self.exe = shutil.which("redis-server")
        self.port = _free_port()
        self.workdir = workdir
        self.proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def start(self) -> OwnRedis:
        self.proc = subprocess.Popen([self.exe, "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                                      "--appendonly", "no", "--dir", str(self.workdir)],
                                     stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 10
        while not redis_answers(self.url):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"redis-server on port {self.port} did not start")
            time.sleep(0.05)
        return self

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            self.proc.wait(timeout=10)
        self.proc = None


@pytest.fixture
def own_redis(tmp_path):
    if shutil.which("redis-server") is None:
        pytest.skip("redis-server is not installed (apt-get install redis-server; .ci/run does)")
    server = OwnRedis(tmp_path).start()
    yield server
    server.stop()


def test_redis_outage_rooms_keep_working_locally_and_cross_node_resumes(own_redis):
    async def main():
        a, b = await _two_clusters(lambda: RedisBackend(own_redis.url, prefix="out:"), backoff_max_s=0.5)
        try:
            speaker = await a.join("r", info("Speaker"))
            local = await a.join("r", info("Local"))
            remote = await b.join("r", info("Remote"))
            for m in (speaker, local, remote):
                while m.queue.get_nowait() is not None:
                    pass
            await asyncio.to_thread(own_redis.stop)
            await wait_for(lambda: not a.up and not b.up, what="both instances noticing the outage")
            # Locally everything goes on: a relay, a new participant (id allocated without Redis).
            a.relay(speaker, audio_message(speaker.id, 0))
            assert (await next_message(local, case="participant_audio")).participant_audio.audio.sequence == 0
            late = await a.join("r", info("Late"))
            assert late.id > LOCAL_ID_BASE
            assert [p.display_name for p in (await next_message(late, case="room_state")).room_state.participants] \
                == ["Speaker", "Local", "Remote"]  # the remote one is remembered through the outage
            assert remote.queue.queued == 0  # nothing crosses during the outage
            await asyncio.to_thread(own_redis.start)
            await wait_for(lambda: a.up and b.up, timeout=10, what="both instances reconnected")
            # b learns about Late (joined during the outage) from the re-registered presence.
            joined = (await next_message(remote, timeout=5, case="presence")).presence
            assert joined.event == JOINED and joined.participant.display_name == "Late"
            await wait_for(lambda: speaker.want_keyframe, what="keyframe after reconnect")
            a.relay(speaker, audio_message(speaker.id, 1))
            got = (await next_message(remote, timeout=5, case="participant_audio")).participant_audio
            assert got.participant == speaker.id and got.audio.sequence == 1
            assert a.outages == 1 and a.reconnects == 1 and a.publish_dropped >= 1
        finally:
            await a.stop()
            await b.stop()
    run(main())
