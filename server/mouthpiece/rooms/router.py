"""WebSocket ``/ws/classroom/{room}``: each participant's voice drives their face for everyone in the room.

Conversation (binary protobuf envelopes, proto/mouthpiece/v1/stream.proto)::

    C: Hello{model_id?, sample_rate, encoding}     S: Ready (the participant's model, FapStream, latency)
    C: Join{room, display_name, role}              S: RoomState (my id, everyone else with their FapStream)
    C: AudioChunk × N (own microphone)             S: Presence / ParticipantAudio / ParticipantFaps of the others,
    C: Mute{muted}                                    FapFrames of my own face
    C: Leave (or End: flush my last frames first)  S: close 1000

Each participant's audio is synthesised with the model chosen in Hello (the default model if none) as one stream
of the app's shared :class:`~mouthpiece.synth.engine.BatchEngine` (``Settings.engine = "batch"``, the default: the
frames come from its tick task), or in a :class:`~mouthpiece.synth.StreamSession` of its own (``"session"``, or
a model the batch refuses); either way the frames are the same. The server relays, to every other participant of the room, the AudioChunk unchanged
(``ParticipantAudio``) and the FAP frames coded once by that speaker's :class:`~mouthpiece.wire.codec.FapEncoder`
(``ParticipantFaps``; a keyframe is forced whenever someone joins). Messages are serialised once and shared
by every receiver's bounded queue (see :mod:`mouthpiece.rooms.hub`): a slow receiver loses its oldest media
messages (counted), a dead or stalled one is removed and the others get ``Presence LEFT``.

While muted, the participant's audio is neither relayed nor synthesised, so the relayed audio and the FAP
time base stay aligned (frame n depicts relayed sample n × frame_period_samples); relayed AudioChunk
sequence numbers then jump. Every ``ParticipantAudio`` carries ``first_sample``: the number of the speaker's
samples pushed into their stream before this chunk, i.e. the chunk's exact place in the FAP time base
(contiguous across a mute, since muted audio is not counted; a receiver that sees it jump lost chunks in its
queue). ``Participant.algorithmic_latency_samples`` is the speaker's stream's ``latency_samples``. After Join there is no idle timeout (a listener sends nothing); dead peers are
found by WebSocket pings and by the send stall timeout.

``build_rooms_router(settings)`` returns the router with its lifespan (hub + backend + cluster); the app
factory includes it. ``GET /api/rooms`` and ``GET /api/rooms/{room}`` show this instance's view with the
per-receiver counters (sent, dropped, queued).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from fastapi import APIRouter, Request, WebSocket
from pydantic import Field
from pydantic_settings import BaseSettings, SettingsConfigDict

from mouthpiece.errors import InputError, ModelError
from mouthpiece.rooms.backend import backend_from_url
from mouthpiece.rooms.cluster import Cluster
from mouthpiece.rooms.hub import Hub, Member, ParticipantInfo, RoomFullError, VoiceActivity, pump
from mouthpiece.synth.engine import BatchStream, open_batched_or_session
from mouthpiece.wire.batching import FrameBatcher
from mouthpiece.wire.hello import open_stream
from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb
from mouthpiece.wire.codec import ErrorCode, WireError

log = logging.getLogger("mouthpiece.rooms")

CLOSE_TIMEOUT_S = 3.0


class RoomOptions(BaseSettings):
    """Classroom limits (environment ``MOUTHPIECE_ROOM_<NAME>``). The Redis URL is ``Settings.redis_url``."""

    model_config = SettingsConfigDict(env_prefix="MOUTHPIECE_ROOM_", extra="forbid")

    max_participants: int = Field(50, ge=1, le=10000, description="participants per room (all instances)")
    media_queue: int = Field(64, ge=1, description="relayed audio/FAP messages queued per receiver before "
                                                   "the oldest is dropped")
    control_queue: int = Field(256, ge=1, description="presence messages queued per receiver before it is "
                                                      "removed as not reading")
    stall_timeout_s: float = Field(20.0, gt=0, description="a send blocked this long marks the receiver dead")
    own_faps: bool = Field(True, description="send each participant the FapFrames of their own face")
    fap_rate: float = Field(25.0, ge=0, le=200, description="FAP frames per second of a speaker whose Hello asks "
                                                          "for 0 (0 here = the model's feature rate)")
    fap_batch_ms: float = Field(0.0, ge=0, le=1000, description="FAP frames held per message for a participant "
                                                               "whose Hello does not set fap_batch_ms (ms)")
    redis_prefix: str = Field("mouthpiece:", description="prefix of every Redis key and channel")
    heartbeat_s: float = Field(2.0, gt=0, description="instance heartbeat and presence re-sync period")
    node_ttl_s: float = Field(8.0, gt=0, description="an instance silent this long is considered dead")
    connect_wait_s: float = Field(1.0, ge=0, description="at start-up, wait this long for the backend")


@dataclass
class ResolvedModel:
    model_id: str
    model: Any  # mouthpiece.synth.SynthesisModel
    name: str


ModelProvider = Callable[[Any, str], Awaitable[ResolvedModel]]
"""``await provider(app, model_id)`` → the resolved model; raises LookupError (unknown) or ModelError."""


async def registry_models(app, model_id: str) -> ResolvedModel:
    """The default provider: the api's model registry in ``app.state.registry``."""
    registry = app.state.registry
    resolved = registry.resolve(model_id)
    model = await registry.get_synthesis_model(resolved)
    return ResolvedModel(resolved, model, getattr(model, "name", resolved))


class _Disconnected(Exception):
    pass


@dataclass
class _FapOut:
    """A speaker's frames for one batching: held until a message's worth, then coded by its own encoder."""

    batcher: FrameBatcher
    encoder: codec.FapEncoder


class ClassroomConnection:
    """One participant's socket: protocol state, their synthesis stream and FapEncoder, their hub member."""

    def __init__(self, ws: WebSocket, room: str, cluster: Cluster, options: RoomOptions, settings,
                 provider: ModelProvider) -> None:
        self.ws = ws
        self.room = room
        self.cluster = cluster
        self.options = options
        self.settings = settings
        self.provider = provider
        self.session = None  # a BatchStream of the app's BatchEngine (frames via _deliver) or a StreamSession
        self.batched = False
        self.fatal: BaseException | None = None  # set from the tick task when this stream's batch failed
        self._outs_version = -1
        self.batch_ms = 0.0  # the batching this participant receives relayed FAP frames with (Hello or default)
        self.fmt: codec.FapFormat | None = None
        self.sample_rate = 16000
        self.model_id = ""
        self.member: Member | None = None
        self.vad = VoiceActivity()
        self.audio = None  # wire.hello.AudioDecoder after Hello: PCM16LE or Opus → samples, sequence rules
        self.outs: dict[int, _FapOut] = {}  # frames per message → this speaker's frames coded for that batching
        self.own_frames = 1  # frames per message of the participant's own FapFrames (and what they receive)
        self.samples_pushed = 0  # samples fed to self.session: the FAP time base, and ParticipantAudio.first_sample
        self.sender: asyncio.Task | None = None
        self.runner: asyncio.Task | None = None
        self.dead = False
        self.bytes_in = 0
        self.frames_out = 0

    # ── receiving ──

    async def receive(self, timeout: float | None) -> pb.ClientMessage:
        if timeout is None:  # after Join (a listener sends nothing): no timeout context per message
            message = await self.ws.receive()
        else:
            try:
                async with asyncio.timeout(timeout):
                    message = await self.ws.receive()
            except TimeoutError:
                raise WireError(ErrorCode.IDLE_TIMEOUT, f"no message from the client for {timeout:g} s "
                                                        f"(idle timeout before Join)") from None
        if message["type"] == "websocket.disconnect":
            raise _Disconnected()
        data = message.get("bytes")
        if data is None:
            data = message.get("text", "")
        else:
            self.bytes_in += len(data)
            limit = self.settings.max_message_bytes
            if len(data) > limit:
                raise WireError(ErrorCode.MESSAGE_TOO_LARGE,
                                f"message of {len(data)} bytes exceeds the limit of {limit} bytes")
        audio = self.audio
        return codec.decode_client_message(data, max_audio_samples=self.settings.max_audio_chunk_samples,
                                           encoding=audio.encoding if audio else pb.SAMPLE_ENCODING_PCM16LE,
                                           sample_rate=audio.sample_rate if audio else 16000)

    # ── the conversation ──

    async def run(self) -> None:
        idle = self.settings.idle_timeout_s
        first = await self.receive(idle)
        case = first.WhichOneof("message")
        if case != "hello":
            raise WireError(ErrorCode.UNEXPECTED_MESSAGE, f"the first message must be Hello, got {case}")
        await self.start(first.hello)
        msg = await self.receive(idle)
        case = msg.WhichOneof("message")
        if case != "join":
            raise WireError(ErrorCode.UNEXPECTED_MESSAGE, f"after Ready the client must send Join, got {case}")
        await self.join(msg.join)
        while True:
            msg = await self.receive(None)
            case = msg.WhichOneof("message")
            if case == "audio":
                await self.on_audio(msg.audio)
                await asyncio.sleep(0)  # let the senders run between chunks that arrived in a burst
            elif case == "mute":
                self.on_mute(msg.mute.muted)
            elif case == "leave":
                await self.finish()
                return
            elif case == "end":
                self.emit(self.session.flush())
                self.flush_faps()
                await self.finish()
                return
            else:
                raise WireError(ErrorCode.UNEXPECTED_MESSAGE,
                                f"{case} is not accepted after Join (AudioChunk, Mute, Leave or End)")

    async def start(self, hello: pb.Hello) -> None:
        try:
            resolved = await self.provider(self.ws.app, hello.model_id)
        except LookupError as exc:
            raise WireError(ErrorCode.UNKNOWN_MODEL, str(exc).strip("'\"")) from None
        except ModelError as exc:
            raise WireError(ErrorCode.UNKNOWN_MODEL, f"model {hello.model_id!r} cannot be loaded: {exc}") from None
        engine = getattr(self.ws.app.state, "engine", None)
        if hello.fap_rate == 0 and self.options.fap_rate > 0:  # rooms: the rate a face needs, not the model's
            asked = pb.Hello()
            asked.CopyFrom(hello)
            asked.fap_rate = min(self.options.fap_rate, float(resolved.model.feature_config.frame_rate))
            hello = asked
        self.batch_ms = hello.fap_batch_ms if hello.HasField("fap_batch_ms") else self.options.fap_batch_ms
        opened = open_stream(resolved.model, hello, model_id=resolved.model_id, model_name=resolved.name,
                             max_audio_chunk_samples=self.settings.max_audio_chunk_samples,
                             make_stream=lambda model, rate: self._open(engine, model, rate),
                             fap_batch_ms=self.options.fap_batch_ms)
        self.session, self.fmt, ready = opened.session, opened.fmt, opened.ready
        self.own_frames = opened.frames_per_message
        self.audio = opened.audio_decoder()
        self.sample_rate, self.model_id = opened.sample_rate, resolved.model_id
        await self.ws.send_bytes(codec.encode_message(pb.ServerMessage(ready=ready)))

    def _open(self, engine, model, output_rate: float):
        """open_stream's factory: this speaker's stream in the model's shared batch (or a StreamSession)."""
        stream = open_batched_or_session(engine, model, output_rate, self._deliver)
        if isinstance(stream, BatchStream):
            self.session, self.batched = stream, True  # left by cleanup() whatever happens next
        return stream

    def _deliver(self, block) -> None:
        """Frames from the batch engine's tick task (None: the batch failed). Never raises into the tick."""
        try:
            if block is None:
                raise RuntimeError("the batch tick failed (see the server log)")
            self.emit(block)
        except Exception as exc:  # noqa: BLE001 - this participant ends with INTERNAL; the room goes on
            if self.fatal is None:
                self.fatal = exc
            if self.runner is not None and not self.runner.done():
                self.runner.cancel()

    async def join(self, join: pb.Join) -> None:
        if join.room != self.room:
            raise WireError(ErrorCode.BAD_MESSAGE, f"Join.room {join.room!r} differs from the room in the URL "
                                                   f"{self.room!r}")
        info = ParticipantInfo(id=0, display_name=join.display_name, role=join.role, model_id=self.model_id,
                               audio_sample_rate=self.sample_rate, faps=self.fmt.to_pb(),
                               latency_samples=int(self.session.latency_samples),
                               audio_encoding=self.audio.encoding, fap_batch_ms=self.batch_ms)
        try:
            self.member = await self.cluster.join(self.room, info)
        except RoomFullError as exc:
            raise WireError(ErrorCode.ROOM_FULL, str(exc)) from None
        self.sender = asyncio.create_task(
            pump(self.member, self.ws.send_bytes, on_dead=self._on_dead,
                 stall_timeout_s=self.options.stall_timeout_s), name=f"mouthpiece-room-send-{self.member.id}")
        log.info("participant joined", extra={"fields": {
            "room": self.room, "id": self.member.id, "name": info.display_name, "model": self.model_id,
            "role": "teacher" if join.role == pb.ROLE_TEACHER else "student", "node": self.cluster.node}})

    async def on_audio(self, chunk: pb.AudioChunk) -> None:
        member = self.member
        if member.info.muted or member.gone:
            self.audio.skip(chunk)
            return
        samples = self.audio.decode(chunk)  # Opus: decoded (with any concealment of lost chunks before it)
        change = self.vad.push(samples, self.sample_rate)
        if change is not None:
            self.cluster.update(member, speaking=change)
        # where the chunk itself starts: after the concealment of chunks the speaker lost (a jump a receiver sees)
        first_sample = self.samples_pushed + self.audio.concealed_samples
        self.cluster.relay(member, codec.encode_message(pb.ServerMessage(
            participant_audio=pb.ParticipantAudio(participant=member.id, audio=chunk, first_sample=first_sample))))
        self.samples_pushed += len(samples)
        if self.batched:
            await self.session.push(samples)  # its frames come through _deliver at the next tick
        else:
            self.emit(self.session.push(samples))

    def emit(self, block) -> None:
        """This speaker's new frames: coded once per batching in use in the room, relayed to who receives it."""
        n = len(block)
        if n == 0 or self.member is None:
            return
        member = self.member
        if block.first_index != self.frames_out:
            raise RuntimeError(f"the stream produced frame {block.first_index}, expected {self.frames_out}")
        self._update_outs()
        if member.want_keyframe:
            for out in self.outs.values():
                out.encoder.force_keyframe()
            member.want_keyframe = False
        values = np.asarray(block.values)
        for frames, out in self.outs.items():
            self._send(frames, out.batcher.add(values))
        self.frames_out += n

    def flush_faps(self) -> None:
        """End: the frames still held for a batching go out."""
        if self.member is not None:
            for frames, out in self.outs.items():
                self._send(frames, out.batcher.flush())

    def _update_outs(self) -> None:
        """One (batcher, encoder) per batching someone in the room receives (+ the speaker's own)."""
        room = self.cluster.hub.room(self.member.room)
        if room is None:
            return
        if self._outs_version == room.version and self.outs:
            return
        wanted = set(room.batchings(self.fmt.fap_rate)) | ({self.own_frames} if self.options.own_faps else set())
        for frames in [f for f in self.outs if f not in wanted]:
            del self.outs[frames]  # frames it still holds were for nobody
        for frames in sorted(wanted - set(self.outs)):
            self.outs[frames] = _FapOut(FrameBatcher(frames, self.fmt.n_faps),
                                        codec.FapEncoder(self.fmt, first_frame=self.frames_out))
        self._outs_version = room.version

    def _send(self, frames: int, parts: list[np.ndarray]) -> None:
        member, own = self.member, self.options.own_faps and frames == self.own_frames
        out = self.outs[frames]
        for part in parts:
            faps = out.encoder.encode(part)
            self.cluster.relay_faps(member, frames, self.fmt.fap_rate, codec.encode_message(pb.ServerMessage(
                participant_faps=pb.ParticipantFaps(participant=member.id, faps=faps))))
            if own:
                member.queue.put_media(codec.encode_message(pb.ServerMessage(faps=faps)))

    def on_mute(self, muted: bool) -> None:
        speaking = False if muted and self.vad.reset() is False else None
        self.cluster.update(self.member, muted=muted, speaking=speaking)

    async def finish(self) -> None:
        """Leave the room, let the queued messages go out, close 1000."""
        if self.member is not None:
            self.cluster.leave(self.member, reason="left")
        if self.sender is not None:
            with contextlib.suppress(TimeoutError, asyncio.CancelledError, Exception):
                async with asyncio.timeout(CLOSE_TIMEOUT_S):
                    await asyncio.shield(self.sender)
        await self.close(codec.CloseCode.NORMAL)

    # ── ending ──

    def _on_dead(self, member: Member) -> None:
        """The pump found the socket dead or stalled: remove the member, stop reading from it."""
        self.dead = True
        self.cluster.leave(member, reason="dead")
        if self.runner is not None and not self.runner.done():
            self.runner.cancel()

    async def stop_sender(self) -> None:
        if self.sender is not None and not self.sender.done():
            self.sender.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self.sender

    async def close(self, code: int, reason: str = "") -> None:
        with contextlib.suppress(Exception):
            async with asyncio.timeout(CLOSE_TIMEOUT_S):
                await self.ws.close(code=int(code), reason=reason)

    async def fail(self, error: WireError) -> None:
        if self.member is not None:
            self.cluster.leave(self.member, reason=error.code.name.lower())
        await self.stop_sender()
        with contextlib.suppress(Exception):
            async with asyncio.timeout(CLOSE_TIMEOUT_S):
                await self.ws.send_bytes(codec.encode_message(error.to_message()))
        await self.close(error.close_code, reason=error.code.name.lower())

    async def cleanup(self) -> None:
        if self.batched:
            self.session.close()  # leave the batch (idempotent; End has already flushed it)
        if self.member is not None:
            self.cluster.leave(self.member, reason="dead" if self.dead else "disconnected")
        await self.stop_sender()


def build_rooms_router(settings=None, *, model_provider: ModelProvider | None = None,
                       options: RoomOptions | None = None) -> APIRouter:
    """The classroom router with its lifespan. ``settings``: the api ``Settings`` (redis_url, limits); if
    None, ``app.state.settings`` is used when the app starts. ``options``: default from the environment."""
    options = options or RoomOptions()
    provider = model_provider or registry_models

    @contextlib.asynccontextmanager
    async def lifespan(app) -> AsyncIterator[None]:
        app_settings = settings or app.state.settings
        hub = Hub(media_queue=options.media_queue, control_queue=options.control_queue,
                  max_participants=options.max_participants)
        backend = backend_from_url(app_settings.redis_url, prefix=options.redis_prefix)
        cluster = Cluster(hub, backend, heartbeat_s=options.heartbeat_s, node_ttl_s=options.node_ttl_s)
        await cluster.start(wait_s=0 if backend.local_only else options.connect_wait_s)
        app.state.rooms = cluster
        log.info("classroom ready", extra={"fields": {"backend": cluster.stats()["backend"], "up": cluster.up,
                                                      "node": cluster.node}})
        try:
            yield
        finally:
            await cluster.stop()

    router = APIRouter(lifespan=lifespan)

    @router.websocket("/ws/classroom/{room}")
    async def classroom(websocket: WebSocket, room: str) -> None:
        """A classroom participant. Protocol: proto/README.md (Hello, Join, AudioChunk, Mute, Leave)."""
        app = websocket.app
        app_settings = settings or app.state.settings
        await websocket.accept()
        conn = ClassroomConnection(websocket, room, app.state.rooms, options, app_settings, provider)
        sessions = getattr(app.state, "sessions", None)
        if sessions is not None and not sessions.try_acquire():
            await conn.fail(WireError(ErrorCode.TOO_MANY_SESSIONS, f"the server is at its limit of "
                                                                   f"{sessions.limit} concurrent sessions"))
            return
        started = time.monotonic()
        outcome: dict[str, Any] = {"result": "ok"}
        try:
            if not codec._ROOM_RE.fullmatch(room):
                raise WireError(ErrorCode.BAD_MESSAGE,
                                f"room {room[:80]!r} in the URL must be 1-64 characters of A-Z a-z 0-9 _ -")
            conn.runner = asyncio.create_task(conn.run(), name="mouthpiece-room-recv")
            try:
                await conn.runner
            except asyncio.CancelledError:
                if conn.fatal is not None:  # the batch failed for this stream: INTERNAL below
                    raise conn.fatal from None
                if not conn.dead:
                    raise
                outcome = {"result": "removed", "why": "socket dead or stalled"}
        except WireError as exc:
            outcome = {"result": "error", "code": exc.code.name, "message": exc.message}
            await conn.fail(exc)
        except _Disconnected:
            outcome = {"result": "disconnected"}
        except Exception as exc:  # noqa: BLE001 - a bug: tell the client, keep the room up
            log.exception("classroom session failed")
            outcome = {"result": "internal", "message": f"{type(exc).__name__}: {exc}"}
            await conn.fail(WireError(ErrorCode.INTERNAL, f"internal error: {type(exc).__name__}: {exc}"[:500]))
        finally:
            if conn.runner is not None and not conn.runner.done():
                conn.runner.cancel()
            await conn.cleanup()
            if sessions is not None:
                sessions.release()
            stats = conn.member.queue.stats() if conn.member is not None else {}
            log.info("classroom session ended", extra={"fields": {
                **outcome, "room": room, "id": conn.member.id if conn.member else None, "model": conn.model_id,
                "frames_out": conn.frames_out, "bytes_in": conn.bytes_in,
                "seconds": round(time.monotonic() - started, 3), **stats}})

    @router.get("/api/rooms", tags=["rooms"])
    async def list_rooms(request: Request) -> dict:
        """This instance's rooms (local members with their queue counters; remote participants as known)
        and the state of the fan-out backend."""
        cluster: Cluster = request.app.state.rooms
        return {"cluster": cluster.stats(), **cluster.hub.stats()}

    @router.get("/api/rooms/{room}", tags=["rooms"])
    async def get_room(room: str, request: Request) -> dict:
        cluster: Cluster = request.app.state.rooms
        stats = cluster.hub.stats(room)
        return {"room": room, "cluster": cluster.stats(),
                "participants": stats["rooms"].get(room, {"participants": []})["participants"]}

    return router
