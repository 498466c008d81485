"""Fan-out backends behind one small interface, chosen by URL scheme (encode/broadcaster style).

``memory://`` (default; nothing to install) keeps everything in the process; ``redis://`` / ``rediss://``
spans server instances through Redis (redis-py asyncio): pub/sub for the relayed audio/FAP/presence frames,
a hash per room for presence, ``INCR`` per room for participant ids, and a key with a TTL per instance as its
heartbeat.

Interface (:class:`Backend`)::

    connect() / disconnect() / wait_lost()            connection life cycle (the cluster reconnects)
    publish(channel, bytes)                           fire and forget; raises BackendUnavailable when down
    subscribe(channel) -> Subscription                async context manager + async iterator of bytes;
                                                      survives reconnects; bounded, drop-oldest
    allocate_id(room) -> int                          room-scoped participant id, never reused
    presence_put / presence_remove / presence_all     the room's participants (id → bytes)
    heartbeat(node, ttl_s) / nodes_alive(nodes)       instance liveness

Every call raises :class:`BackendUnavailable` (never a driver exception) when the backend cannot answer.
"""

from __future__ import annotations

import abc
import asyncio
import collections
import logging
import time
from collections.abc import Iterable
from urllib.parse import urlsplit

from mouthpiece.errors import InputError, MouthpieceError

log = logging.getLogger("mouthpiece.rooms.backend")

SUBSCRIPTION_QUEUE = 4096
"""Frames a subscription holds before it drops the oldest (its reader is the cluster, which never blocks)."""


class BackendUnavailable(MouthpieceError):
    """The fan-out backend cannot be reached right now."""


class Subscription:
    """Frames published on one channel, as an async iterator; bounded with drop-oldest (``dropped``)."""

    def __init__(self, backend: Backend, channel: str, maxlen: int = SUBSCRIPTION_QUEUE) -> None:
        self.backend = backend
        self.channel = channel
        self._frames: collections.deque[bytes] = collections.deque()
        self._maxlen = maxlen
        self._event = asyncio.Event()
        self._closed = False
        self.received = 0
        self.dropped = 0

    def deliver(self, data: bytes) -> None:
        if self._closed:
            return
        if len(self._frames) >= self._maxlen:
            self._frames.popleft()
            self.dropped += 1
        self._frames.append(data)
        self.received += 1
        self._event.set()

    def close(self) -> None:
        self._closed = True
        self._event.set()

    async def __aenter__(self) -> Subscription:
        await self.backend._add_subscription(self)
        return self

    async def __aexit__(self, *exc) -> None:
        self.close()
        await self.backend._remove_subscription(self)

    def __aiter__(self) -> Subscription:
        return self

    async def __anext__(self) -> bytes:
        while not self._frames:
            if self._closed:
                raise StopAsyncIteration
            self._event.clear()
            await self._event.wait()
        return self._frames.popleft()


class Backend(abc.ABC):
    """Publish/subscribe plus the presence store a room needs."""

    url: str
    local_only: bool = False
    """True when no other instance can be reached through this backend (publishing is then pointless)."""

    def __init__(self) -> None:
        self._subs: dict[str, set[Subscription]] = collections.defaultdict(set)

    # life cycle
    @abc.abstractmethod
    async def connect(self) -> None: ...

    @abc.abstractmethod
    async def disconnect(self) -> None: ...

    @abc.abstractmethod
    async def wait_lost(self) -> None:
        """Return when an established connection has been lost (or the backend was disconnected)."""

    @property
    @abc.abstractmethod
    def connected(self) -> bool: ...

    # pub/sub
    @abc.abstractmethod
    async def publish(self, channel: str, message: bytes) -> None: ...

    async def publish_many(self, items: Iterable[tuple[str, bytes]]) -> None:
        for channel, message in items:
            await self.publish(channel, message)

    def subscribe(self, channel: str) -> Subscription:
        return Subscription(self, channel)

    async def _add_subscription(self, sub: Subscription) -> None:
        first = not self._subs[sub.channel]
        self._subs[sub.channel].add(sub)
        if first:
            await self._channel_added(sub.channel)

    async def _remove_subscription(self, sub: Subscription) -> None:
        subs = self._subs.get(sub.channel)
        if subs is None:
            return
        subs.discard(sub)
        if not subs:
            del self._subs[sub.channel]
            await self._channel_removed(sub.channel)

    def _dispatch(self, channel: str, data: bytes) -> None:
        for sub in tuple(self._subs.get(channel, ())):
            sub.deliver(data)

    async def _channel_added(self, channel: str) -> None:  # noqa: B027 - optional hook
        pass

    async def _channel_removed(self, channel: str) -> None:  # noqa: B027 - optional hook
        pass

    # presence
    @abc.abstractmethod
    async def allocate_id(self, room: str) -> int: ...

    @abc.abstractmethod
    async def presence_put(self, room: str, pid: int, value: bytes) -> None: ...

    @abc.abstractmethod
    async def presence_remove(self, room: str, pid: int) -> None: ...

    @abc.abstractmethod
    async def presence_all(self, room: str) -> dict[int, bytes]: ...

    @abc.abstractmethod
    async def heartbeat(self, node: str, ttl_s: float) -> None: ...

    @abc.abstractmethod
    async def nodes_alive(self, nodes: Iterable[str]) -> set[str]: ...


# ───────────────────────────── memory:// ─────────────────────────────


class MemoryBus:
    """Shared state of in-process backends: backends on one bus behave like instances on one Redis."""

    def __init__(self) -> None:
        self.backends: set[MemoryBackend] = set()
        self.hashes: dict[str, dict[int, bytes]] = collections.defaultdict(dict)
        self.counters: dict[str, int] = collections.defaultdict(int)
        self.nodes: dict[str, float] = {}


class MemoryBackend(Backend):
    """In-process backend. ``MemoryBackend()`` is private to its instance (the default, ``memory://``);
    several ``MemoryBackend(bus)`` on one :class:`MemoryBus` see each other (tests of the cluster logic)."""

    def __init__(self, bus: MemoryBus | None = None, *, url: str = "memory://") -> None:
        super().__init__()
        self.url = url
        self.local_only = bus is None
        self.bus = bus or MemoryBus()
        self._connected = False
        self._lost = asyncio.Event()

    @property
    def connected(self) -> bool:
        return self._connected

    async def connect(self) -> None:
        self._connected = True
        self._lost = asyncio.Event()
        self.bus.backends.add(self)

    async def disconnect(self) -> None:
        self._connected = False
        self.bus.backends.discard(self)
        self._lost.set()

    async def wait_lost(self) -> None:
        await self._lost.wait()

    def _check(self) -> None:
        if not self._connected:
            raise BackendUnavailable(f"{self.url} backend is not connected")

    async def publish(self, channel: str, message: bytes) -> None:
        self._check()
        for backend in tuple(self.bus.backends):
            backend._dispatch(channel, message)

    async def allocate_id(self, room: str) -> int:
        self._check()
        self.bus.counters[room] += 1
        return self.bus.counters[room]

    async def presence_put(self, room: str, pid: int, value: bytes) -> None:
        self._check()
        self.bus.hashes[room][pid] = value

    async def presence_remove(self, room: str, pid: int) -> None:
        self._check()
        members = self.bus.hashes.get(room)
        if members is not None:
            members.pop(pid, None)
            if not members:
                del self.bus.hashes[room]

    async def presence_all(self, room: str) -> dict[int, bytes]:
        self._check()
        return dict(self.bus.hashes.get(room, {}))

    async def heartbeat(self, node: str, ttl_s: float) -> None:
        self._check()
        self.bus.nodes[node] = time.monotonic() + ttl_s

    async def nodes_alive(self, nodes: Iterable[str]) -> set[str]:
        self._check()
        now = time.monotonic()
        return {n for n in nodes if self.bus.nodes.get(n, 0.0) > now}


# ───────────────────────────── redis:// ─────────────────────────────

_REDIS_ERRORS: tuple[type[BaseException], ...] = (OSError, TimeoutError, asyncio.TimeoutError)


def _redis_errors() -> tuple[type[BaseException], ...]:
    import redis.exceptions

    return (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError, redis.exceptions.BusyLoadingError,
            redis.exceptions.ResponseError, *_REDIS_ERRORS)


class RedisBackend(Backend):
    """Redis through ``redis.asyncio``: one command client and one pub/sub connection per instance.

    Keys (``prefix`` default ``mouthpiece:``): ``{p}room:{room}:members`` hash id → presence bytes,
    ``{p}room:{room}:seq`` the id counter (expires a day after the last join), ``{p}node:{node}`` heartbeat.
    Pub/sub channel per room: ``{p}room:{room}``.
    """

    ID_TTL_S = 86400

    def __init__(self, url: str, *, prefix: str = "mouthpiece:", connect_timeout_s: float = 1.0,
                 command_timeout_s: float = 2.0) -> None:
        super().__init__()
        self.url = url
        self.prefix = prefix
        self.connect_timeout_s = connect_timeout_s
        self.command_timeout_s = command_timeout_s
        self._redis = None
        self._pubsub = None
        self._reader: asyncio.Task | None = None
        self._lost = asyncio.Event()
        self._connected = False
        self._errors = _redis_errors()

    def key(self, *parts: str) -> str:
        return self.prefix + ":".join(parts)

    def _members(self, room: str) -> str:
        return self.key("room", room, "members")

    @property
    def connected(self) -> bool:
        return self._connected

    async def connect(self) -> None:
        import redis.asyncio as aioredis
        from redis.asyncio.retry import Retry
        from redis.backoff import NoBackoff

        await self._close_clients()
        client = aioredis.Redis.from_url(
            self.url, socket_connect_timeout=self.connect_timeout_s, socket_timeout=self.command_timeout_s,
            retry=Retry(NoBackoff(), 0), health_check_interval=0, client_name="mouthpiece")
        pubsub = client.pubsub(ignore_subscribe_messages=True)
        try:
            await client.ping()
            channels = list(self._subs)
            if channels:
                await pubsub.subscribe(*channels)
        except self._errors as exc:
            await _quiet_close(pubsub, client)
            raise BackendUnavailable(f"cannot reach Redis at {_safe_url(self.url)}: {exc}") from None
        self._redis, self._pubsub = client, pubsub
        self._lost = asyncio.Event()
        self._connected = True
        self._reader = asyncio.create_task(self._read_loop(pubsub), name="mouthpiece-redis-pubsub")

    async def _read_loop(self, pubsub) -> None:
        try:
            while True:
                if not pubsub.subscribed:
                    await asyncio.sleep(0.05)
                    continue
                # Blocks in the socket read (no timeout): a dead server closes the socket and this raises.
                message = await pubsub.get_message(ignore_subscribe_messages=True, timeout=None)
                if message is None or message.get("type") != "message":
                    continue
                channel = message["channel"]
                if isinstance(channel, bytes):
                    channel = channel.decode()
                self._dispatch(channel, message["data"])
        except Exception as exc:  # noqa: BLE001 - any failure: the connection is gone
            if self._connected:
                log.warning("redis connection lost", extra={"fields": {"url": _safe_url(self.url),
                                                                        "error": f"{type(exc).__name__}: {exc}"}})
            self._mark_lost()

    def _mark_lost(self) -> None:
        self._connected = False
        self._lost.set()

    async def _close_clients(self) -> None:
        """Stop the reader and close both connections; a cancellation of the caller is re-raised after that."""
        cancelled = False
        reader, self._reader = self._reader, None
        if reader is not None and reader is not asyncio.current_task():
            reader.cancel()
            try:
                await reader
            except asyncio.CancelledError:
                cancelled = _being_cancelled()  # ours, not merely the reader's own end
            except Exception:  # noqa: BLE001 - the reader died of its own error; it is gone either way
                pass
        pubsub, client = self._pubsub, self._redis
        self._pubsub = self._redis = None
        await _quiet_close(pubsub, client)
        if cancelled:
            raise asyncio.CancelledError

    async def disconnect(self) -> None:
        self._connected = False
        await self._close_clients()
        self._lost.set()

    async def wait_lost(self) -> None:
        await self._lost.wait()

    async def _call(self, coro_fn):
        if not self._connected or self._redis is None:
            raise BackendUnavailable(f"Redis at {_safe_url(self.url)} is not connected")
        try:
            return await coro_fn(self._redis)
        except self._errors as exc:
            import redis.exceptions

            if not isinstance(exc, redis.exceptions.ResponseError):
                self._mark_lost()
            raise BackendUnavailable(f"Redis at {_safe_url(self.url)}: {type(exc).__name__}: {exc}") from None

    async def _channel_added(self, channel: str) -> None:
        if self._connected and self._pubsub is not None:
            try:
                await self._pubsub.subscribe(channel)
            except self._errors:
                self._mark_lost()  # re-subscribed on reconnect

    async def _channel_removed(self, channel: str) -> None:
        if self._connected and self._pubsub is not None:
            try:
                await self._pubsub.unsubscribe(channel)
            except self._errors:
                self._mark_lost()

    async def publish(self, channel: str, message: bytes) -> None:
        await self._call(lambda r: r.publish(channel, message))

    async def publish_many(self, items: Iterable[tuple[str, bytes]]) -> None:
        items = list(items)
        if not items:
            return

        async def run(r):
            pipe = r.pipeline(transaction=False)
            for channel, message in items:
                pipe.publish(channel, message)
            await pipe.execute()

        await self._call(run)

    async def allocate_id(self, room: str) -> int:
        key = self.key("room", room, "seq")

        async def run(r):
            pipe = r.pipeline(transaction=True)
            pipe.incr(key)
            pipe.expire(key, self.ID_TTL_S)
            value, _ = await pipe.execute()
            return int(value)

        return await self._call(run)

    async def presence_put(self, room: str, pid: int, value: bytes) -> None:
        await self._call(lambda r: r.hset(self._members(room), str(pid), value))

    async def presence_remove(self, room: str, pid: int) -> None:
        await self._call(lambda r: r.hdel(self._members(room), str(pid)))

    async def presence_all(self, room: str) -> dict[int, bytes]:
        raw = await self._call(lambda r: r.hgetall(self._members(room)))
        out = {}
        for k, v in raw.items():
            try:
                out[int(k)] = bytes(v)
            except ValueError:
                continue
        return out

    async def heartbeat(self, node: str, ttl_s: float) -> None:
        await self._call(lambda r: r.set(self.key("node", node), b"1", px=max(1, int(ttl_s * 1000))))

    async def nodes_alive(self, nodes: Iterable[str]) -> set[str]:
        nodes = sorted(set(nodes))
        if not nodes:
            return set()

        async def run(r):
            pipe = r.pipeline(transaction=False)
            for n in nodes:
                pipe.exists(self.key("node", n))
            return await pipe.execute()

        found = await self._call(run)
        return {n for n, ok in zip(nodes, found) if ok}


async def _quiet_close(*things) -> None:
    """``aclose()`` each thing, ignoring its errors; a cancellation of the caller is re-raised once all are closed."""
    cancelled = False
    for thing in things:
        if thing is None:
            continue
        try:
            await asyncio.wait_for(thing.aclose(), timeout=1.0)
        except asyncio.CancelledError:
            cancelled = cancelled or _being_cancelled()  # redis-py may also raise one of its own
        except Exception:  # noqa: BLE001 - closing a dead connection may fail in any way
            pass
    if cancelled:
        raise asyncio.CancelledError


def _being_cancelled() -> bool:
    """True when the current task has a cancellation request pending (not merely a CancelledError seen)."""
    task = asyncio.current_task()
    return task is not None and task.cancelling() > 0


def _safe_url(url: str) -> str:
    """The URL without its password (for logs and messages)."""
    parts = urlsplit(url)
    if parts.password:
        netloc = f"{parts.username or ''}:***@{parts.hostname}" + (f":{parts.port}" if parts.port else "")
        return parts._replace(netloc=netloc).geturl()
    return url


def backend_from_url(url: str | None, *, prefix: str = "mouthpiece:") -> Backend:
    """``None``/``""``/``memory://`` → :class:`MemoryBackend`; ``redis://``, ``rediss://``, ``unix://`` →
    :class:`RedisBackend`."""
    if not url:
        return MemoryBackend()
    scheme = urlsplit(url).scheme.lower()
    if scheme == "memory":
        return MemoryBackend(url=url)
    if scheme in ("redis", "rediss", "unix"):
        return RedisBackend(url, prefix=prefix)
    raise InputError(f"fan-out backend URL {_safe_url(url)!r} has scheme {scheme!r}; "
                     f"use memory:// or redis://host:port/db")
