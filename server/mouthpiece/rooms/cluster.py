"""`Cluster`: one instance's rooms (the :class:`~mouthpiece.rooms.hub.Hub`) joined to the others through a
fan-out :class:`~mouthpiece.rooms.backend.Backend`.

Local delivery never waits for the backend: a speaker's message goes straight into the local receivers'
queues, and a copy is put in a bounded outbox that one writer task pipelines to the backend. When the backend
is down the outbox is dropped (counted) and the rooms of each instance go on locally; a supervisor reconnects
with exponential backoff and, once back, re-registers the local participants, re-reads every room's presence
(telling local members who joined or left meanwhile) and forces keyframes so receivers decode at once.

Channel frames: ``kind (1 byte) + node id (8 bytes) + ServerMessage bytes``; kind ``M`` = media (relayed to the
local members as is), ``P`` = presence (applied to the remote table, then relayed), ``F`` = a speaker's FAP
frames coded for one batching: ``frames per message (2 bytes) + speaker id (4 bytes)`` precede the message, and
only the local members receiving that batching get it. Presence store value:
``node id (8 bytes) + Participant bytes``. An instance's participants are dropped by the others when its
heartbeat key expires (crash without goodbye).
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import random
import secrets

from mouthpiece.rooms.backend import Backend, BackendUnavailable
from mouthpiece.rooms.hub import Hub, Member, ParticipantInfo, presence_bytes
from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb

log = logging.getLogger("mouthpiece.rooms.cluster")

KIND_MEDIA = b"M"
KIND_PRESENCE = b"P"
KIND_FAPS = b"F"
NODE_BYTES = 8
LOCAL_ID_BASE = 0x8000_0000
"""Participant ids allocated while the backend is down: random in [2^31, 2^32), ids from INCR stay below."""


class Cluster:
    """The rooms of this instance, spanning instances through ``backend``."""

    def __init__(self, hub: Hub, backend: Backend, *, heartbeat_s: float = 2.0, node_ttl_s: float = 8.0,
                 outbox_limit: int = 4096, backoff_min_s: float = 0.1, backoff_max_s: float = 5.0,
                 node: bytes | None = None) -> None:
        self.hub = hub
        self.backend = backend
        self.node_bytes = node or secrets.token_bytes(NODE_BYTES)
        self.node = self.node_bytes.hex()
        hub.node = self.node
        self.heartbeat_s = heartbeat_s
        self.node_ttl_s = node_ttl_s
        self.backoff = (backoff_min_s, backoff_max_s)
        self._outbox: collections.deque[tuple] = collections.deque()
        self._outbox_limit = outbox_limit
        self._outbox_event = asyncio.Event()
        self._up = asyncio.Event()
        self._tasks: list[asyncio.Task] = []
        self._room_tasks: dict[str, asyncio.Task] = {}
        self._stopping = False
        self._absent: dict[tuple[str, int], int] = {}
        self.published = 0
        self.publish_dropped = 0
        self.received = 0
        self.reconnects = 0
        self.outages = 0

    # ── life cycle ──

    @property
    def up(self) -> bool:
        return self.backend.connected

    @property
    def clustered(self) -> bool:
        return not self.backend.local_only

    async def start(self, *, wait_s: float = 0.0) -> None:
        """Start the supervisor (connects in the background); wait up to ``wait_s`` for the first connection."""
        if self.backend.local_only:
            await self.backend.connect()
        self._tasks = [asyncio.create_task(self._supervise(), name="mouthpiece-rooms-supervisor"),
                       asyncio.create_task(self._writer(), name="mouthpiece-rooms-writer")]
        if wait_s > 0:
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(wait_s):
                    await self._up.wait()

    async def stop(self) -> None:
        self._stopping = True
        for room in list(self.hub.rooms.values()):
            for member in list(room.local.values()):
                self.leave(member, reason="server stopping")
        if self.up:  # a last effort to tell the others
            with contextlib.suppress(TimeoutError):
                async with asyncio.timeout(1.0):
                    await self._flush_outbox()
        self._outbox_event.set()
        tasks = [*self._tasks, *self._room_tasks.values()]
        for task in tasks:
            task.cancel()
        if tasks:  # redis-py may swallow a cancellation inside a command; the loops also check _stopping
            await asyncio.wait(tasks, timeout=3.0)
        self._tasks, self._room_tasks = [], {}
        await self.backend.disconnect()

    async def _supervise(self) -> None:
        delay = self.backoff[0]
        first = True
        while not self._stopping:
            try:
                if not self.backend.connected:
                    await self.backend.connect()
            except BackendUnavailable as exc:
                if first:
                    log.warning("fan-out backend unavailable; rooms work on this instance only until it "
                                "answers", extra={"fields": {"error": str(exc)}})
                    first = False
                await asyncio.sleep(delay * (0.5 + random.random()))
                delay = min(delay * 2, self.backoff[1])
                continue
            delay = self.backoff[0]
            if not first or self.outages:
                self.reconnects += 1
                log.info("fan-out backend reconnected", extra={"fields": {"url": _safe(self.backend.url)}})
            first = False
            self._up.set()
            beat = asyncio.create_task(self._heartbeat_loop(), name="mouthpiece-rooms-heartbeat")
            try:
                await self._resync()
                await self.backend.wait_lost()
            finally:
                beat.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await beat
            self._up.clear()
            if self._stopping:
                return
            self.outages += 1
            self._drop_outbox()
            log.warning("fan-out backend lost; rooms continue on this instance, reconnecting",
                        extra={"fields": {"url": _safe(self.backend.url)}})

    async def _heartbeat_loop(self) -> None:
        while not self._stopping:
            await asyncio.sleep(self.heartbeat_s)
            try:
                await self.backend.heartbeat(self.node, self.node_ttl_s)
                for name in list(self.hub.rooms):
                    await self._sync_room(name)
            except BackendUnavailable:
                return  # the supervisor sees the loss

    async def _resync(self) -> None:
        """After (re)connecting: announce this instance, re-register its participants, re-read the rooms."""
        try:
            await self.backend.heartbeat(self.node, self.node_ttl_s)
            for room in list(self.hub.rooms.values()):
                for member in list(room.local.values()):
                    await self.backend.presence_put(room.name, member.id, self._presence_value(member.info))
                    self._enqueue(("publish", room.name, KIND_PRESENCE,
                                   presence_bytes(pb.Presence.EVENT_JOINED, member.info)))
                await self._sync_room(room.name)
                for member in room.local.values():
                    member.want_keyframe = True
        except BackendUnavailable:
            pass

    async def _sync_room(self, name: str) -> None:
        """Make the remote table of ``name`` equal to the live entries of the presence store; removes entries
        of instances whose heartbeat expired."""
        if not self.clustered or name not in self.hub.rooms:
            return
        raw = await self.backend.presence_all(name)
        entries = {pid: _parse_presence(value) for pid, value in raw.items()}
        entries = {pid: info for pid, info in entries.items() if info is not None}
        others = {info.node for info in entries.values() if info.node != self.node}
        alive = await self.backend.nodes_alive(others) if others else set()
        live = {}
        for pid, info in entries.items():
            if info.node == self.node:
                continue
            if info.node in alive:
                live[pid] = info
            else:  # its instance died without saying goodbye
                await self.backend.presence_remove(name, pid)
        # Someone absent from the store is removed only when absent twice in a row: just after a Redis restart
        # the store is empty until every instance has re-registered its participants.
        room = self.hub.rooms.get(name)
        if room is not None:
            for pid, known in room.remote.items():
                if pid not in live and pid not in entries:
                    key = (name, pid)
                    self._absent[key] = self._absent.get(key, 0) + 1
                    if self._absent[key] < 2:
                        live[pid] = known
                else:
                    self._absent.pop((name, pid), None)
        self.hub.sync_remote(name, live)

    # ── participants ──

    async def join(self, room: str, info: ParticipantInfo) -> Member:
        """Allocate an id, enter the room, and queue the RoomState for the newcomer (first message)."""
        self.hub.check_capacity(room)
        remote: dict[int, ParticipantInfo] = {}
        if self.clustered and self.up:
            await self._ensure_subscribed(room)  # before reading presence, so that no event falls between
            try:
                info.id = await self.backend.allocate_id(room)
                raw = await self.backend.presence_all(room)
                entries = {pid: _parse_presence(v) for pid, v in raw.items()}
                nodes = {i.node for i in entries.values() if i is not None and i.node != self.node}
                alive = await self.backend.nodes_alive(nodes) if nodes else set()
                remote = {pid: i for pid, i in entries.items() if i is not None and i.node in alive}
            except BackendUnavailable:
                info.id = 0
        elif not self.clustered:
            info.id = await self.backend.allocate_id(room) if self.backend.connected else 0
        if not info.id:
            info.id = self._local_id(room)
        self.hub.seed_remote(room, remote)
        info.node = self.node
        try:
            member = self.hub.join(room, info)
        except Exception:
            self.hub.drop_if_empty(room)
            if room not in self.hub.rooms and room in self._room_tasks:
                self._room_tasks.pop(room).cancel()
            raise
        member.queue.put_control(self.hub.room_state(member))
        await self._ensure_subscribed(room)
        if self.clustered:
            self._enqueue(("put", room, member.id, self._presence_value(info)))
            self._enqueue(("publish", room, KIND_PRESENCE, presence_bytes(pb.Presence.EVENT_JOINED, info)))
        return member

    def leave(self, member: Member, *, reason: str = "left") -> None:
        if not self.hub.leave(member, reason=reason):
            return
        if self.clustered:
            self._enqueue(("remove", member.room, member.id))
            self._enqueue(("publish", member.room, KIND_PRESENCE,
                           presence_bytes(pb.Presence.EVENT_LEFT, member.info)))
        if member.room not in self.hub.rooms:
            task = self._room_tasks.pop(member.room, None)
            if task is not None:
                task.cancel()

    def update(self, member: Member, *, muted: bool | None = None, speaking: bool | None = None) -> None:
        data = self.hub.update(member, muted=muted, speaking=speaking)
        if data is not None and self.clustered:
            self._enqueue(("put", member.room, member.id, self._presence_value(member.info)))
            self._enqueue(("publish", member.room, KIND_PRESENCE, data))

    def relay(self, member: Member, data: bytes) -> int:
        """Fan a media message out to everyone else in the room, here and on the other instances."""
        n = self.hub.relay(member.room, data, exclude=member.id)
        if self.clustered:
            self._enqueue(("publish", member.room, KIND_MEDIA, data))
        return n

    def relay_faps(self, member: Member, frames: int, fap_rate: float, data: bytes) -> int:
        """A speaker's ParticipantFaps coded ``frames`` per message: to everyone who receives that batching."""
        n = self.hub.relay_faps(member.room, member.id, frames, fap_rate, data)
        if self.clustered:
            head = frames.to_bytes(2, "big") + member.id.to_bytes(4, "big")
            self._enqueue(("publish", member.room, KIND_FAPS, head + data))
        return n

    def _local_id(self, room: str) -> int:
        taken = {m for r in [self.hub.rooms.get(room)] if r for m in (*r.local, *r.remote)}
        while True:
            pid = LOCAL_ID_BASE + secrets.randbelow(LOCAL_ID_BASE - 1) + 1
            if pid not in taken:
                return pid

    def _presence_value(self, info: ParticipantInfo) -> bytes:
        return self.node_bytes + info.to_pb().SerializeToString(deterministic=True)

    # ── outbox → backend ──

    def _channel(self, room: str) -> str:
        prefix = getattr(self.backend, "prefix", "mouthpiece:")
        return f"{prefix}room:{room}"

    def _enqueue(self, op: tuple) -> None:
        if not self.up:
            self.publish_dropped += 1
            return
        if len(self._outbox) >= self._outbox_limit:
            self._outbox.popleft()
            self.publish_dropped += 1
        self._outbox.append(op)
        self._outbox_event.set()

    def _drop_outbox(self) -> None:
        self.publish_dropped += len(self._outbox)
        self._outbox.clear()

    async def _writer(self) -> None:
        while not self._stopping:
            if not self._outbox:
                self._outbox_event.clear()
                await self._outbox_event.wait()
            try:
                await self._flush_outbox()
            except BackendUnavailable:
                self._drop_outbox()

    async def _flush_outbox(self) -> None:
        while self._outbox:
            batch: list[tuple[str, bytes]] = []
            while self._outbox and len(batch) < 256:
                op = self._outbox.popleft()
                if op[0] == "publish":
                    _, room, kind, data = op
                    batch.append((self._channel(room), kind + self.node_bytes + data))
                    continue
                if batch:  # keep order: publishes before this store operation go first
                    await self.backend.publish_many(batch)
                    self.published += len(batch)
                    batch = []
                if op[0] == "put":
                    await self.backend.presence_put(op[1], op[2], op[3])
                elif op[0] == "remove":
                    await self.backend.presence_remove(op[1], op[2])
            if batch:
                await self.backend.publish_many(batch)
                self.published += len(batch)

    # ── backend → local members ──

    async def _ensure_subscribed(self, room: str) -> None:
        if not self.clustered or room in self._room_tasks:
            return
        ready = asyncio.Event()
        self._room_tasks[room] = asyncio.create_task(self._room_reader(room, ready), name=f"mouthpiece-room-{room}")
        with contextlib.suppress(TimeoutError):
            async with asyncio.timeout(1.0):
                await ready.wait()

    async def _room_reader(self, room: str, ready: asyncio.Event) -> None:
        try:
            async with self.backend.subscribe(self._channel(room)) as sub:
                ready.set()
                async for frame in sub:
                    self._on_frame(room, frame)
        except asyncio.CancelledError:
            raise
        except Exception:  # noqa: BLE001 - a bug must not take the room down silently
            log.exception("room reader failed", extra={"fields": {"room": room}})
        finally:
            if self._room_tasks.get(room) is asyncio.current_task():
                del self._room_tasks[room]

    def _on_frame(self, room: str, frame: bytes) -> None:
        if len(frame) <= 1 + NODE_BYTES:
            return
        kind, node, data = frame[:1], frame[1:1 + NODE_BYTES], frame[1 + NODE_BYTES:]
        if node == self.node_bytes:
            return
        self.received += 1
        if kind == KIND_MEDIA:
            self.hub.relay(room, data)
        elif kind == KIND_FAPS and len(data) > 6:
            frames, speaker = int.from_bytes(data[:2], "big"), int.from_bytes(data[2:6], "big")
            self.hub.relay_faps(room, speaker, frames, self.hub.remote_fap_rate(room, speaker), data[6:])
        elif kind == KIND_PRESENCE:
            try:
                msg = codec.decode_server_message(data)
            except codec.WireError:
                return
            if msg.WhichOneof("message") != "presence":
                return
            info = ParticipantInfo.from_pb(msg.presence.participant, node=node.hex())
            self.hub.remote_presence(room, msg.presence.event, info, data)

    def stats(self) -> dict:
        return {"backend": _safe(self.backend.url), "up": self.up, "node": self.node,
                "published": self.published, "publish_dropped": self.publish_dropped, "received": self.received,
                "reconnects": self.reconnects, "outages": self.outages, "outbox": len(self._outbox)}


def _parse_presence(value: bytes) -> ParticipantInfo | None:
    if len(value) < NODE_BYTES:
        return None
    msg = pb.Participant()
    try:
        msg.ParseFromString(value[NODE_BYTES:])
    except Exception:  # noqa: BLE001 - a corrupt entry is skipped
        return None
    return ParticipantInfo.from_pb(msg, node=value[:NODE_BYTES].hex())


def _safe(url: str) -> str:
    from mouthpiece.rooms.backend import _safe_url

    return _safe_url(url)
