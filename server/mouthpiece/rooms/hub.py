"""The room hub: who is in which room on this instance, and fan-out of relayed messages to them.

Pure asyncio, no web or Redis imports; every method except :func:`pump` is synchronous, so the hub can be
driven step by step in tests.

Model::

    Hub ── rooms: name → Room ── local: id → Member (a socket on this instance, with a ReceiverQueue)
                               └─ remote: id → ParticipantInfo (on other instances, learned via the backend)

* Messages are serialised once (``ServerMessage`` bytes) and the same ``bytes`` object is put in every
  receiver's queue; nothing is re-encoded per receiver.
* Each receiver has a :class:`ReceiverQueue`: media (``ParticipantAudio``/``ParticipantFaps``) is bounded with
  drop-oldest and counted; control (``RoomState``/``Presence``) is never dropped, and goes out first — a
  receiver whose control backlog overflows is beyond saving and is removed. A slow receiver therefore costs
  the room nothing but its own queue; the FAP decoder on its side skips to the next keyframe after a gap.
* :func:`pump` is the one sender loop per socket (``send`` is any ``async (bytes) -> None``): a send that
  fails or stalls past ``stall_timeout_s`` marks the socket dead, and the member is removed with
  ``Presence LEFT`` to everyone else.
* Whenever someone joins, every local member's ``want_keyframe`` is set: the speaker's next FAP message is a
  keyframe, so the newcomer can decode it at once.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import math
import time
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field

import numpy as np

from mouthpiece.errors import InputError, MouthpieceError
from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb

log = logging.getLogger("mouthpiece.rooms")

ROLE_NAMES = {pb.ROLE_STUDENT: "student", pb.ROLE_TEACHER: "teacher"}


class RoomFullError(MouthpieceError):
    """The room is at its participant limit."""


class ReceiverGone(MouthpieceError):
    """The receiver's socket is dead or hopelessly behind; it must be removed."""


# ───────────────────────────── participants ─────────────────────────────


@dataclass
class ParticipantInfo:
    """A participant as the others see them (the wire ``Participant``) plus the instance holding the socket."""

    id: int
    display_name: str
    role: int = pb.ROLE_STUDENT
    model_id: str = ""
    audio_sample_rate: int = 16000
    faps: pb.FapStream | None = None
    muted: bool = False
    speaking: bool = False
    node: str = ""
    latency_samples: int = 0  # their StreamSession's algorithmic latency at the model rate (0 = unknown)
    audio_encoding: int = pb.SAMPLE_ENCODING_PCM16LE  # their relayed AudioChunks: PCM16LE or Opus packets
    fap_batch_ms: float = 0.0  # the batching they receive relayed FAP frames with (0 = every frame)

    def batch_frames(self, fap_rate: float) -> int:
        """FAP frames per message this participant receives of a speaker whose frames come at ``fap_rate``."""
        return batch_frames(self.fap_batch_ms, fap_rate)

    def to_pb(self) -> pb.Participant:
        msg = pb.Participant(id=self.id, display_name=self.display_name, role=self.role, muted=self.muted,
                             speaking=self.speaking, model_id=self.model_id,
                             audio_sample_rate=self.audio_sample_rate, audio_encoding=self.audio_encoding,
                             algorithmic_latency_samples=self.latency_samples, fap_batch_ms=self.fap_batch_ms)
        if self.faps is not None:
            msg.faps.CopyFrom(self.faps)
        return msg

    @classmethod
    def from_pb(cls, msg: pb.Participant, *, node: str = "") -> ParticipantInfo:
        faps = pb.FapStream()
        faps.CopyFrom(msg.faps)
        return cls(id=msg.id, display_name=msg.display_name, role=msg.role, model_id=msg.model_id,
                   audio_sample_rate=msg.audio_sample_rate, faps=faps if msg.HasField("faps") else None,
                   muted=msg.muted, speaking=msg.speaking, node=node,
                   latency_samples=msg.algorithmic_latency_samples,
                   audio_encoding=msg.audio_encoding or pb.SAMPLE_ENCODING_PCM16LE, fap_batch_ms=msg.fap_batch_ms)

    @property
    def fap_rate(self) -> float:
        """Their FAP frames per second (0 if their FapStream is unknown)."""
        f = self.faps
        return f.sample_rate / f.frame_period_samples if f is not None and f.frame_period_samples else 0.0


def batch_frames(fap_batch_ms: float, fap_rate: float) -> int:
    """Frames per message for ``fap_batch_ms`` of frames at ``fap_rate`` fps (nearest whole number, >= 1)."""
    if fap_rate <= 0:
        return 1
    return max(1, int(math.floor(fap_batch_ms / 1000.0 * fap_rate + 0.5)))


def presence_bytes(event: int, info: ParticipantInfo) -> bytes:
    """``ServerMessage{presence}`` bytes; LEFT carries only the id."""
    participant = pb.Participant(id=info.id) if event == pb.Presence.EVENT_LEFT else info.to_pb()
    return codec.encode_message(pb.ServerMessage(presence=pb.Presence(event=event, participant=participant)))


# ───────────────────────────── per-receiver queue ─────────────────────────────


class ReceiverQueue:
    """Outgoing messages of one receiver: control first and never dropped (up to ``control_limit``), media
    bounded with drop-oldest (``media_limit``). Counters: ``sent``, ``sent_bytes``, ``dropped``, ``queued``."""

    def __init__(self, *, media_limit: int = 64, control_limit: int = 256) -> None:
        if media_limit < 1 or control_limit < 1:
            raise InputError(f"queue limits must be >= 1, got media {media_limit}, control {control_limit}")
        self.media_limit = media_limit
        self.control_limit = control_limit
        self._media: collections.deque[bytes] = collections.deque()
        self._control: collections.deque[bytes] = collections.deque()
        self._wakeup = asyncio.Event()
        self.closed = False
        self.sent = 0
        self.sent_bytes = 0
        self.dropped = 0
        self.dropped_bytes = 0
        self.enqueued = 0

    @property
    def queued(self) -> int:
        return len(self._media) + len(self._control)

    def put_media(self, data: bytes) -> bool:
        """Queue a media message; drops the oldest media message when full. False if closed or one was dropped."""
        if self.closed:
            return False
        dropped = False
        if len(self._media) >= self.media_limit:
            old = self._media.popleft()
            self.dropped += 1
            self.dropped_bytes += len(old)
            dropped = True
        self._media.append(data)
        self.enqueued += 1
        self._wake()
        return not dropped

    def put_control(self, data: bytes) -> None:
        """Queue a control message (room state, presence); raises ReceiverGone when the control backlog is full."""
        if self.closed:
            return
        if len(self._control) >= self.control_limit:
            raise ReceiverGone(f"receiver has {len(self._control)} control messages waiting (limit "
                               f"{self.control_limit}); it is not reading")
        self._control.append(data)
        self.enqueued += 1
        self._wake()

    def get_nowait(self) -> bytes | None:
        if self._control:
            return self._control.popleft()
        if self._media:
            return self._media.popleft()
        return None

    async def get(self) -> bytes | None:
        """The next message (control first); None once the queue is closed and empty."""
        while True:
            data = self.get_nowait()
            if data is not None:
                return data
            if self.closed:
                return None
            self._wakeup.clear()
            await self._wakeup.wait()

    def record_sent(self, n_bytes: int) -> None:
        self.sent += 1
        self.sent_bytes += n_bytes

    def close(self) -> None:
        """No more messages are accepted; ``get`` returns what is left, then None."""
        self.closed = True
        self._wake()

    def discard(self) -> int:
        """Drop everything queued (the socket is gone); returns how many messages were dropped."""
        n = self.queued
        self._media.clear()
        self._control.clear()
        return n

    def stats(self) -> dict[str, int]:
        return {"sent": self.sent, "sent_bytes": self.sent_bytes, "dropped": self.dropped,
                "dropped_bytes": self.dropped_bytes, "queued": self.queued}

    def _wake(self) -> None:
        self._wakeup.set()


# ───────────────────────────── voice activity ─────────────────────────────


class VoiceActivity:
    """The ``speaking`` flag from the audio energy: on when a chunk's RMS is above ``on_dbfs``, off after
    ``hangover_s`` below ``off_dbfs`` (hysteresis, so it does not flicker between words).

    ``push(samples, sample_rate) -> bool | None``: the new state when it changed, else None.
    """

    def __init__(self, *, on_dbfs: float = -40.0, off_dbfs: float = -46.0, hangover_s: float = 0.4) -> None:
        if off_dbfs > on_dbfs:
            raise InputError(f"off_dbfs {off_dbfs} must be <= on_dbfs {on_dbfs}")
        self.on_dbfs = on_dbfs
        self.off_dbfs = off_dbfs
        self.hangover_s = hangover_s
        self.speaking = False
        self._quiet_s = 0.0

    @staticmethod
    def level_dbfs(samples: np.ndarray) -> float:
        x = np.asarray(samples)
        if x.size == 0:
            return -math.inf
        scale = 32768.0 if x.dtype == np.int16 else 1.0
        rms = float(np.sqrt(np.mean(np.square(x, dtype=np.float64)))) / scale
        return 20.0 * math.log10(rms) if rms > 0 else -math.inf

    def push(self, samples: np.ndarray, sample_rate: int) -> bool | None:
        level = self.level_dbfs(samples)
        duration = len(samples) / float(sample_rate)
        if not self.speaking:
            if level >= self.on_dbfs:
                self.speaking, self._quiet_s = True, 0.0
                return True
            return None
        if level < self.off_dbfs:
            self._quiet_s += duration
            if self._quiet_s >= self.hangover_s:
                self.speaking = False
                return False
        else:
            self._quiet_s = 0.0
        return None

    def reset(self) -> bool | None:
        """Force silence (e.g. on mute); the new state if it changed."""
        if self.speaking:
            self.speaking, self._quiet_s = False, 0.0
            return False
        return None


# ───────────────────────────── rooms ─────────────────────────────


@dataclass(eq=False)
class Member:
    """A participant whose socket is on this instance."""

    room: str
    info: ParticipantInfo
    queue: ReceiverQueue
    joined_at: float = field(default_factory=time.monotonic)
    want_keyframe: bool = False
    gone: bool = False

    @property
    def id(self) -> int:
        return self.info.id

    def stats(self) -> dict:
        return {"id": self.info.id, "name": self.info.display_name, "role": ROLE_NAMES.get(self.info.role, "?"),
                "muted": self.info.muted, "speaking": self.info.speaking, "model": self.info.model_id,
                "node": self.info.node, "local": True, **self.queue.stats()}


@dataclass
class Room:
    name: str
    local: dict[int, Member] = field(default_factory=dict)
    remote: dict[int, ParticipantInfo] = field(default_factory=dict)
    version: int = 0
    """Bumped whenever someone joins or leaves (here or elsewhere): speakers then recompute the batchings in use."""
    _batchings: dict[float, tuple[int, set[int]]] = field(default_factory=dict)

    def batchings(self, fap_rate: float) -> set[int]:
        """Frames per message that someone in the room (here or on another instance) receives at ``fap_rate``."""
        cached = self._batchings.get(fap_rate)
        if cached is None or cached[0] != self.version:
            cached = (self.version, {p.batch_frames(fap_rate) for p in self.everyone()})
            self._batchings[fap_rate] = cached
        return cached[1]

    def __len__(self) -> int:
        return len(self.local) + len(self.remote)

    def everyone(self) -> list[ParticipantInfo]:
        return [m.info for m in self.local.values()] + list(self.remote.values())


class Hub:
    """Rooms of this instance: local members with their queues, remote participants as known, fan-out.

    Events the hub generates for other instances are returned to the caller (the cluster layer publishes
    them); the hub itself does no I/O.
    """

    def __init__(self, *, node: str = "local", media_queue: int = 64, control_queue: int = 256,
                 max_participants: int = 50) -> None:
        if max_participants < 1:
            raise InputError(f"max_participants must be >= 1, got {max_participants}")
        self.node = node
        self.media_queue = media_queue
        self.control_queue = control_queue
        self.max_participants = max_participants
        self.rooms: dict[str, Room] = {}
        self.relayed = 0  # messages put in receiver queues
        self.removed_dead = 0

    # ── membership ──

    def room(self, name: str) -> Room | None:
        return self.rooms.get(name)

    def check_capacity(self, name: str) -> None:
        room = self.rooms.get(name)
        if room is not None and len(room) >= self.max_participants:
            raise RoomFullError(f"room {name!r} is full: {len(room)} participants (limit {self.max_participants})")

    def join(self, name: str, info: ParticipantInfo) -> Member:
        """Add a local member (``info.id`` already allocated). The newcomer's queue gets nothing here; the
        caller sends them ``room_state(...)`` first. Everyone else local is told JOINED."""
        self.check_capacity(name)
        room = self.rooms.setdefault(name, Room(name))
        if info.id in room.local or info.id in room.remote:
            raise InputError(f"participant id {info.id} is already in room {name!r}")
        info.node = info.node or self.node
        member = Member(name, info, ReceiverQueue(media_limit=self.media_queue, control_limit=self.control_queue))
        self._tell_locals(room, presence_bytes(pb.Presence.EVENT_JOINED, info))
        room.local[info.id] = member
        room.version += 1
        self._keyframes_for(room)
        return member

    def room_state(self, member: Member) -> bytes:
        """``ServerMessage{room_state}`` for ``member``: their id and everyone else in the room."""
        room = self.rooms[member.room]
        others = [p.to_pb() for p in room.everyone() if p.id != member.id]
        others.sort(key=lambda p: p.id)
        return codec.encode_message(pb.ServerMessage(room_state=pb.RoomState(
            room=member.room, participant_id=member.id, participants=others)))

    def leave(self, member: Member, *, reason: str = "left") -> bool:
        """Remove a local member and tell the others LEFT. False if they were gone already."""
        if member.gone:
            return False
        member.gone = True
        member.queue.close()
        room = self.rooms.get(member.room)
        if room is None or room.local.get(member.id) is not member:
            return False
        del room.local[member.id]
        room.version += 1
        self._tell_locals(room, presence_bytes(pb.Presence.EVENT_LEFT, member.info))
        if reason == "dead":
            self.removed_dead += 1
        log.info("participant left", extra={"fields": {"room": member.room, "id": member.id, "reason": reason,
                                                       **member.queue.stats()}})
        self._maybe_drop(room)
        return True

    def update(self, member: Member, *, muted: bool | None = None, speaking: bool | None = None) -> bytes | None:
        """Change mute/speaking; tells the other locals UPDATED and returns the presence bytes (for other
        instances) when something changed, else None."""
        info = member.info
        changed = False
        if muted is not None and muted != info.muted:
            info.muted, changed = muted, True
        if speaking is not None and speaking != info.speaking:
            info.speaking, changed = speaking, True
        if not changed or member.gone:
            return None
        data = presence_bytes(pb.Presence.EVENT_UPDATED, info)
        room = self.rooms.get(member.room)
        if room is not None:
            self._tell_locals(room, data, exclude=member.id)
        return data

    # ── remote participants (other instances) ──

    def remote_presence(self, name: str, event: int, info: ParticipantInfo, data: bytes | None = None) -> bool:
        """Apply a presence event from another instance and forward it to the local members. False if it
        changed nothing (duplicate, or about a local member)."""
        room = self.rooms.get(name)
        if room is None or info.id in room.local:
            return False
        known = room.remote.get(info.id)
        if event == pb.Presence.EVENT_LEFT:
            if known is None:
                return False
            del room.remote[info.id]
            room.version += 1
            data = data or presence_bytes(event, info)
        else:
            if known is not None and _same(known, info):
                return False
            room.remote[info.id] = info
            room.version += 1
            if known is None:
                event = pb.Presence.EVENT_JOINED
                self._keyframes_for(room)
            data = presence_bytes(event, info) if data is None or known is None else data
        self._tell_locals(room, data)
        return True

    def seed_remote(self, name: str, participants: dict[int, ParticipantInfo]) -> None:
        """Learn who is in ``name`` on other instances before a local join (creates the room entry; existing
        local members are told about anyone new)."""
        room = self.rooms.get(name)
        if room is None:
            if participants:
                self.rooms[name] = Room(name, remote=dict(participants))
            return
        for pid, info in participants.items():
            if pid not in room.local and pid not in room.remote:
                self.remote_presence(name, pb.Presence.EVENT_JOINED, info)

    def drop_if_empty(self, name: str) -> None:
        room = self.rooms.get(name)
        if room is not None:
            self._maybe_drop(room)

    def sync_remote(self, name: str, participants: dict[int, ParticipantInfo]) -> int:
        """Make the room's remote table equal to ``participants`` (from the presence store), telling the
        local members each difference. Returns the number of changes."""
        room = self.rooms.get(name)
        if room is None:
            return 0
        changes = 0
        for pid in [p for p in room.remote if p not in participants]:
            changes += self.remote_presence(name, pb.Presence.EVENT_LEFT, room.remote[pid])
        for pid, info in participants.items():
            if pid not in room.local:
                changes += self.remote_presence(name, pb.Presence.EVENT_UPDATED, info)
        return changes

    def drop_remote_node(self, node: str) -> int:
        """Everyone held by instance ``node`` leaves (it died)."""
        n = 0
        for room in list(self.rooms.values()):
            for info in [i for i in room.remote.values() if i.node == node]:
                n += self.remote_presence(room.name, pb.Presence.EVENT_LEFT, info)
        return n

    # ── fan-out ──

    def relay(self, name: str, data: bytes, *, exclude: int | None = None) -> int:
        """Put a media message in every local member's queue (except ``exclude``); never blocks."""
        room = self.rooms.get(name)
        if room is None:
            return 0
        n = 0
        for pid, member in room.local.items():
            if pid != exclude:
                member.queue.put_media(data)
                n += 1
        self.relayed += n
        return n

    def relay_faps(self, name: str, speaker: int, frames: int, fap_rate: float, data: bytes) -> int:
        """A speaker's ParticipantFaps coded for ``frames`` frames per message: to the local members who receive
        that batching of a stream at ``fap_rate`` (everyone but the speaker); never blocks."""
        room = self.rooms.get(name)
        if room is None:
            return 0
        n = 0
        for pid, member in room.local.items():
            if pid != speaker and member.info.batch_frames(fap_rate) == frames:
                member.queue.put_media(data)
                n += 1
        self.relayed += n
        return n

    def remote_fap_rate(self, name: str, speaker: int) -> float:
        room = self.rooms.get(name)
        info = room.remote.get(speaker) if room is not None else None
        return info.fap_rate if info is not None else 0.0

    def _tell_locals(self, room: Room, data: bytes, *, exclude: int | None = None) -> None:
        dead = []
        for pid, member in room.local.items():
            if pid == exclude:
                continue
            try:
                member.queue.put_control(data)
            except ReceiverGone:
                dead.append(member)
        for member in dead:  # their control backlog overflowed: they are not reading at all
            member.queue.discard()
            self.leave(member, reason="dead")

    def _keyframes_for(self, room: Room) -> None:
        for member in room.local.values():
            member.want_keyframe = True

    def _maybe_drop(self, room: Room) -> None:
        if not room.local and self.rooms.get(room.name) is room:
            del self.rooms[room.name]

    def stats(self, name: str | None = None) -> dict:
        rooms = [self.rooms[name]] if name is not None and name in self.rooms else (
            [] if name is not None else list(self.rooms.values()))
        return {"node": self.node, "relayed": self.relayed, "removed_dead": self.removed_dead,
                "rooms": {r.name: {"participants": [m.stats() for m in r.local.values()] + [
                    {"id": i.id, "name": i.display_name, "role": ROLE_NAMES.get(i.role, "?"), "muted": i.muted,
                     "speaking": i.speaking, "model": i.model_id, "node": i.node, "local": False}
                    for i in r.remote.values()]} for r in rooms}}


def _same(a: ParticipantInfo, b: ParticipantInfo) -> bool:
    return a.to_pb() == b.to_pb() and a.node == b.node


# ───────────────────────────── the sender loop ─────────────────────────────


async def pump(member: Member, send: Callable[[bytes], Awaitable[None]], *,
               on_dead: Callable[[Member], object], stall_timeout_s: float = 30.0) -> None:
    """Send ``member``'s queue through ``send`` until the queue is closed and empty.

    A send that raises, or takes longer than ``stall_timeout_s`` (the peer stopped reading for that long),
    marks the socket dead: the queue is discarded and ``on_dead(member)`` is called (which removes the
    member and tells the others). Cancellation propagates.
    """
    queue = member.queue
    while True:
        data = await queue.get()
        if data is None:
            return
        try:
            async with asyncio.timeout(stall_timeout_s):
                await send(data)
        except Exception as exc:  # noqa: BLE001 - any failure of the transport means the socket is gone
            queue.discard()
            log.info("receiver socket dead", extra={"fields": {
                "room": member.room, "id": member.id,
                "why": "stalled" if isinstance(exc, TimeoutError) else type(exc).__name__}})
            if not member.gone:
                on_dead(member)
            return
        queue.record_sent(len(data))
