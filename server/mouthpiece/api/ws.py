"""WebSocket ``/ws/synthesize``: PCM16 or Opus audio in (decoded by ``wire.hello.AudioDecoder``), FAP frames out (wire format: proto/mouthpiece/v1).

Two engines (``Settings.engine``), the same wire behaviour:

``batch`` (default): every connection is one stream of a shared :class:`mouthpiece.synth.batch.StreamBatch`
per model (``mouthpiece.synth.engine.BatchEngine``)::

    Hello ─▶ Ready    AudioChunk ─▶ batch.push    (every tick_ms: batch.tick ─▶ FapFrames of every stream)
    End ─▶ batch.flush ─▶ FapFrames, End, 1000    disconnect / error ─▶ batch.remove

Models the batch refuses (``deltas > 0``, any ``InputError``) fall back to ``session`` for that connection.

``session``: one :class:`mouthpiece.synth.stream.StreamSession` per connection, pushed inline::

    client Hello ─▶ Ready     AudioChunk ─▶ session.push ─▶ FapFrames     End ─▶ flush ─▶ FapFrames, End, 1000

Everything the client can get wrong becomes ``Error{code, message}`` followed by close code
``4000 + code`` (``mouthpiece.wire.codec.CloseCode``); only that connection ends.

Batch engine: the tick task must never wait for one client, so it hands a stream's frames to
:meth:`Connection.deliver` (synchronous): encoded into the send queue while it has room, else into a per-connection
backlog that a drainer task moves into the queue under the same rule as below (wait at most
``send_timeout_s``, then ``TOO_SLOW``). While a backlog exists the receive loop reads no more audio, and no
stream may push more than one chunk limit between two ticks, so the backlog is bounded by one chunk's frames.

Backpressure: outgoing messages go through a bounded queue (``Settings.send_queue_frames`` WebSocket
messages) drained by one sender task. The sender blocks when the transport's buffer is full (the client does
not read). When the queue is full the receive loop waits for room (which also stops reading the client's
audio: TCP pushes back on a client that sends faster than real time); if no room appears within
``Settings.send_timeout_s`` the client is disconnected with ``TOO_SLOW`` (4012). Memory per connection is
bounded by the queue plus the transport's 64 KiB high-water mark.

Session engine: ``session.push`` runs inline on the event loop: one 10-100 ms chunk costs well under a millisecond
(benchmarks/ws_load.py measures it), less than a thread-pool hand-off.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import time
from typing import Any

import numpy as np
from fastapi import APIRouter, WebSocket

from mouthpiece.errors import ModelError
from mouthpiece.synth.engine import BatchStream, open_batched_or_session
from mouthpiece.wire.batching import FrameBatcher
from mouthpiece.wire.hello import open_stream
from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb
from mouthpiece.wire.codec import ErrorCode, WireError

log = logging.getLogger("mouthpiece.api.ws")
router = APIRouter()

_SENTINEL = None
"""Put in the send queue by :meth:`Connection.drain`: the sender stops once everything queued before it is sent."""


class SessionCounter:
    """Active WebSocket sessions of this process, against ``Settings.max_sessions``."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self.active = 0
        self.total = 0

    def try_acquire(self) -> bool:
        if self.active >= self.limit:
            return False
        self.active += 1
        self.total += 1
        return True

    def release(self) -> None:
        self.active -= 1


def _idle_error(timeout: float) -> WireError:
    return WireError(ErrorCode.IDLE_TIMEOUT, f"no message from the client for {timeout:g} s (idle timeout)")


class _Disconnected(Exception):
    def __init__(self, code: int | None) -> None:
        super().__init__(f"client disconnected (code {code})")
        self.code = code


class Connection:
    """One /ws/synthesize connection: protocol state, the session, the bounded send queue."""

    def __init__(self, ws: WebSocket, settings, registry, engine=None) -> None:
        self.ws = ws
        self.settings = settings
        self.registry = registry
        self.engine = engine  # BatchEngine, or None: one StreamSession per connection
        self.batched = False
        self._backlog: collections.deque[bytes] = collections.deque()
        self._drainer: asyncio.Task | None = None
        self._fatal: BaseException | None = None  # set by the tick side; the conversation task raises it
        self.main: asyncio.Task | None = None
        self.queue: asyncio.Queue[bytes | None] = asyncio.Queue(maxsize=settings.send_queue_frames)
        self.sender: asyncio.Task | None = None
        self.session = None
        self.encoder: codec.FapEncoder | None = None
        self.audio = None  # wire.hello.AudioDecoder after Hello: PCM16LE or Opus → samples, sequence rules
        self.model_id = ""
        self.frames_out = 0
        self.bytes_in = 0
        self.bytes_out = 0
        self.started = time.monotonic()
        self._send_failed: BaseException | None = None
        self._waiting_since: float | None = None  # loop time receive() started waiting (default timeout only)
        self._idle_timer: asyncio.TimerHandle | None = None

    # ── receiving ──

    async def receive(self, timeout: float | None = None) -> pb.ClientMessage:
        """The next client message; ``IDLE_TIMEOUT`` after ``timeout`` s (default ``idle_timeout_s``) without one.

        The default idle timeout is one timer per connection that re-arms itself (``_check_idle``), not an
        ``asyncio.timeout`` per message: at ~25 audio chunks per second per stream that timer churn was a
        visible part of the server's per-message cost. An explicit ``timeout`` (the grace period after End) uses
        ``asyncio.timeout``.
        """
        if timeout is None:
            loop = asyncio.get_running_loop()
            self._waiting_since = loop.time()
            if self._idle_timer is None:
                self._idle_timer = loop.call_at(self._waiting_since + self.settings.idle_timeout_s, self._check_idle)
            try:
                message = await self.ws.receive()
            finally:
                self._waiting_since = None
        else:
            try:
                async with asyncio.timeout(timeout):
                    message = await self.ws.receive()
            except TimeoutError:
                raise _idle_error(timeout) from None
        if message["type"] == "websocket.disconnect":
            raise _Disconnected(message.get("code"))
        data = message.get("bytes")
        if data is None:
            data = message.get("text", "")
        else:
            self.bytes_in += len(data)
            if len(data) > self.settings.max_message_bytes:
                raise WireError(ErrorCode.MESSAGE_TOO_LARGE, f"message of {len(data)} bytes exceeds the limit "
                                                             f"of {self.settings.max_message_bytes} bytes")
        audio = self.audio
        return codec.decode_client_message(data, max_audio_samples=self.settings.max_audio_chunk_samples,
                                           encoding=audio.encoding if audio else pb.SAMPLE_ENCODING_PCM16LE,
                                           sample_rate=audio.sample_rate if audio else 16000)

    def _check_idle(self) -> None:
        """The idle timer fired: end the conversation if it has been waiting for a message for too long."""
        loop, limit = asyncio.get_running_loop(), self.settings.idle_timeout_s
        since = self._waiting_since
        if since is not None and loop.time() - since >= limit:
            self._idle_timer = None
            self._abort(_idle_error(limit))
            return
        self._idle_timer = loop.call_at((since if since is not None else loop.time()) + limit, self._check_idle)

    def stop_idle_timer(self) -> None:
        if self._idle_timer is not None:
            self._idle_timer.cancel()
            self._idle_timer = None

    # ── sending ──

    async def _send_loop(self) -> None:
        try:
            while True:
                data = await self.queue.get()
                if data is _SENTINEL:
                    return
                await self.ws.send_bytes(data)
                self.bytes_out += len(data)
        except asyncio.CancelledError:
            raise
        except BaseException as exc:  # the socket died; the receive side sees the disconnect
            self._send_failed = exc

    async def enqueue(self, message: pb.ServerMessage) -> None:
        """Queue a message for the sender; wait (bounded) while the queue is full, then give up: TOO_SLOW."""
        if self._send_failed is not None:
            raise _Disconnected(None)
        await self._put(codec.encode_message(message))

    def _parts(self, block, producer: str) -> list[np.ndarray]:
        """A block's frames as message-sized parts, once checked to continue the stream where it stands."""
        expected = self.encoder.next_frame + self.batcher.held
        if block.first_index != expected:
            raise RuntimeError(f"{producer} produced frame {block.first_index}, the encoder expected {expected}")
        return self.batcher.add(block.values)

    async def emit(self, block) -> None:
        if len(block) == 0:
            return
        for part in self._parts(block, "session"):
            await self.enqueue(pb.ServerMessage(faps=self.encoder.encode(part)))
        self.frames_out += len(block)

    # ── batch engine: frames arrive from the tick task ──

    def deliver(self, block) -> None:
        """A FapBlock from the tick task (None: the batch failed). Never blocks and never raises."""
        if self._fatal is not None or self._send_failed is not None:
            return
        try:
            if block is None:
                raise RuntimeError("the batch tick failed (see the server log)")
            if len(block) == 0:
                return
            self._deliver_parts(self._parts(block, "batch"))
            self.frames_out += len(block)
        except Exception as exc:  # noqa: BLE001 - a bug: this connection ends with INTERNAL, the others go on
            log.exception("delivering a batch block failed")
            self._abort(WireError(ErrorCode.INTERNAL, f"internal error: {type(exc).__name__}: {exc}"[:500]))

    def _deliver_parts(self, parts: list[np.ndarray]) -> None:
        """Encode message-sized parts and queue them without waiting (a backlog beyond the queue)."""
        for part in parts:
            data = codec.encode_message(pb.ServerMessage(faps=self.encoder.encode(part)))
            if not self._backlog:
                try:
                    self.queue.put_nowait(data)
                    continue
                except asyncio.QueueFull:
                    pass
            self._backlog.append(data)
        if self._backlog and self._drainer is None:
            self._drainer = asyncio.create_task(self._drain_backlog(), name="mouthpiece-ws-backlog")

    def _abort(self, exc: BaseException) -> None:
        """End the conversation from outside its task: it raises ``exc`` (see ``_run_conversation``)."""
        if self._fatal is None:
            self._fatal = exc
        if self.main is not None and self.main is not asyncio.current_task() and not self.main.done():
            self.main.cancel()

    async def _put(self, data: bytes) -> None:
        """``enqueue`` for already encoded bytes: wait (bounded) for room, then TOO_SLOW."""
        if self._send_failed is not None:
            raise _Disconnected(None)
        try:
            self.queue.put_nowait(data)
            return
        except asyncio.QueueFull:
            pass
        timeout = self.settings.send_timeout_s
        try:
            async with asyncio.timeout(timeout):
                await self.queue.put(data)
        except TimeoutError:
            raise WireError(ErrorCode.TOO_SLOW, f"the client is not reading its FAP frames: "
                                                f"{self.queue.qsize()} messages have waited {timeout:g} s to be "
                                                f"sent (limit {self.queue.maxsize})") from None

    async def _drain_backlog(self) -> None:
        try:
            while self._backlog:
                await self._put(self._backlog[0])
                self._backlog.popleft()
        except (WireError, _Disconnected) as exc:
            self._abort(exc)
        finally:
            self._drainer = None

    async def wait_backlog(self) -> None:
        """Wait until the tick side's frames are all in the send queue (raises what stopped them)."""
        drainer = self._drainer
        if drainer is not None:
            await asyncio.shield(drainer)
        if self._fatal is not None:
            raise self._fatal

    async def drain(self, timeout: float) -> bool:
        """Let the sender finish what is queued, then stop it. True if everything was sent.

        Gives up when the sender makes no progress for ``timeout`` seconds (the client stopped reading).
        """
        if self.sender is None:
            return True
        try:
            try:
                self.queue.put_nowait(_SENTINEL)
            except asyncio.QueueFull:
                async with asyncio.timeout(timeout):
                    await self.queue.put(_SENTINEL)
            while not self.sender.done():
                before = self.bytes_out
                done, _ = await asyncio.wait({self.sender}, timeout=timeout)
                if not done and self.bytes_out == before:
                    return False
            return self._send_failed is None
        except TimeoutError:
            return False
        finally:
            await self.stop_sender()

    async def stop_sender(self) -> None:
        if self.sender is not None and not self.sender.done():
            self.sender.cancel()
            try:
                await self.sender
            except (asyncio.CancelledError, Exception):
                pass
        self.sender = None

    # ── the conversation ──

    async def run(self) -> None:
        first = await self.receive()
        case = first.WhichOneof("message")
        if case != "hello":
            raise WireError(ErrorCode.UNEXPECTED_MESSAGE, f"the first message must be Hello, got {case}")
        await self.start(first.hello)
        self.sender = asyncio.create_task(self._send_loop(), name="mouthpiece-ws-send")
        while True:
            msg = await self.receive()
            case = msg.WhichOneof("message")
            if case == "audio":
                await self.on_audio(msg.audio)
            elif case == "end":
                await self.on_end()
                return
            elif case == "hello":
                raise WireError(ErrorCode.UNEXPECTED_MESSAGE, "a second Hello on the same connection; "
                                                              "open a new connection for a new stream")
            else:
                raise WireError(ErrorCode.UNEXPECTED_MESSAGE, f"{case} is not accepted on /ws/synthesize "
                                                              f"(only AudioChunk and End after Hello)")

    async def start(self, hello: pb.Hello) -> None:
        try:
            model_id = self.registry.resolve(hello.model_id)
        except LookupError as exc:
            raise WireError(ErrorCode.UNKNOWN_MODEL, str(exc)) from None
        try:
            model = await self.registry.get_synthesis_model(model_id)
        except ModelError as exc:
            raise WireError(ErrorCode.UNKNOWN_MODEL, f"model {model_id!r} cannot be loaded: {exc}") from None
        opened = open_stream(model, hello, model_id=model_id, model_name=model.name,
                             max_audio_chunk_samples=self.settings.max_audio_chunk_samples,
                             make_stream=self._make_stream if self.engine is not None else None,
                             fap_batch_ms=self.settings.fap_batch_ms)
        session, fmt, ready = opened.session, opened.fmt, opened.ready
        self.session, self.model_id = session, model_id
        self.encoder = codec.FapEncoder(fmt)
        self.audio = opened.audio_decoder()
        self.batcher = FrameBatcher(opened.frames_per_message, len(model.fap_ids))
        data = codec.encode_message(pb.ServerMessage(ready=ready))
        await self.ws.send_bytes(data)
        self.bytes_out += len(data)
        log.info("session started", extra={"fields": {
            "model": model_id, "fap_rate": fmt.fap_rate, "latency_ms": round(session.latency_ms, 1),
            "fap_batch_ms": round(ready.fap_batch_ms, 1), "encoding": pb.SampleEncoding.Name(ready.encoding),
            "engine": "batch" if self.batched else "session", "client": _client(self.ws)}})

    def _make_stream(self, model, output_rate: float):
        """open_stream's factory: a stream of the model's batch, or a StreamSession if the batch refuses it."""
        stream = open_batched_or_session(self.engine, model, output_rate, self.deliver)
        if isinstance(stream, BatchStream):
            self.session, self.batched = stream, True  # closed by close_stream() whatever happens next
        return stream

    def close_stream(self) -> None:
        """Leave the batch (a disconnect, an error, or after End); nothing for a StreamSession."""
        if isinstance(self.session, BatchStream):
            self.session.close()
        if self._drainer is not None:
            self._drainer.cancel()
            self._drainer = None
        self._backlog.clear()

    async def on_audio(self, chunk: pb.AudioChunk) -> None:
        samples = self.audio.decode(chunk)
        if self.batched:
            if self._drainer is not None or self._fatal is not None:
                await self.wait_backlog()  # the client is behind: read no more audio until it catches up
            await self.session.push(samples)
        else:
            await self.emit(self.session.push(samples))

    async def on_end(self) -> None:
        if self.batched:
            await self.wait_backlog()
            self.deliver(self.session.flush())
            self._deliver_parts(self.batcher.flush())
            await self.wait_backlog()
        else:
            await self.emit(self.session.flush())
            for part in self.batcher.flush():
                await self.enqueue(pb.ServerMessage(faps=self.encoder.encode(part)))
        await self.enqueue(pb.ServerMessage(end=pb.End()))
        if not await self.drain(timeout=self.settings.send_timeout_s):
            if self._send_failed is not None:
                raise _Disconnected(None)
            raise WireError(ErrorCode.TOO_SLOW, f"the client stopped reading before the last FAP frames and End "
                                                f"were sent ({self.queue.qsize()} messages waiting)")
        # The stream is over; a message the client still sends is a protocol error, not silently dropped.
        try:
            msg = await self.receive(timeout=self.settings.end_grace_s)
        except WireError as exc:
            if exc.code is ErrorCode.IDLE_TIMEOUT:
                await self.close(codec.CloseCode.NORMAL)
                return
            raise
        raise WireError(ErrorCode.UNEXPECTED_MESSAGE,
                        f"{msg.WhichOneof('message')} received after End; the stream is over")

    # ── ending ──

    async def close(self, code: int, reason: str = "") -> None:
        try:
            async with asyncio.timeout(self.settings.error_send_timeout_s):
                await self.ws.close(code=int(code), reason=reason)
        except (TimeoutError, RuntimeError, OSError):
            pass
        except Exception:  # starlette's WebSocketDisconnect and friends: the socket is gone already
            pass

    async def fail(self, error: WireError) -> None:
        """Send ``Error`` and close with ``4000 + code``; never raises."""
        if error.code is ErrorCode.TOO_SLOW:
            await self.stop_sender()  # the queue cannot drain; drop it
        else:
            await self.drain(timeout=1.0)  # frames already computed go out before the error
        try:
            async with asyncio.timeout(self.settings.error_send_timeout_s):
                await self.ws.send_bytes(codec.encode_message(error.to_message()))
        except Exception:  # noqa: BLE001 - the client is gone or not reading: just close
            pass
        await self.close(error.close_code, reason=error.code.name.lower())


def _client(ws: WebSocket) -> str:
    client = ws.client
    return f"{client.host}:{client.port}" if client else ""


async def _run_conversation(conn: Connection) -> None:
    """``conn.run()``; a cancellation from the tick side (``Connection._abort``) becomes its exception."""
    conn.main = asyncio.current_task()
    try:
        await conn.run()
    except asyncio.CancelledError:
        if conn._fatal is not None and conn.main.uncancel() == 0:
            raise conn._fatal from None
        raise
    finally:
        conn.main = None


@router.websocket("/ws/synthesize")
async def synthesize(websocket: WebSocket) -> None:
    """Audio in, FAP frames out. Protocol: proto/mouthpiece/v1/stream.proto; close codes: proto/README.md."""
    app = websocket.app
    settings, registry, sessions = app.state.settings, app.state.registry, app.state.sessions
    await websocket.accept()
    engine = getattr(app.state, "engine", None) if settings.engine == "batch" else None
    conn = Connection(websocket, settings, registry, engine)
    if not sessions.try_acquire():
        log.warning("session refused: at the limit", extra={"fields": {"limit": sessions.limit}})
        await conn.fail(WireError(ErrorCode.TOO_MANY_SESSIONS,
                                  f"the server is at its limit of {sessions.limit} concurrent sessions; retry later"))
        return
    outcome: dict[str, Any] = {"result": "ok"}
    try:
        await _run_conversation(conn)
    except WireError as exc:
        outcome = {"result": "error", "code": exc.code.name, "message": exc.message}
        await conn.fail(exc)
    except _Disconnected as exc:
        outcome = {"result": "disconnected", "close_code": exc.code}
    except Exception as exc:  # noqa: BLE001 - a bug: tell the client what failed, keep the server up
        log.exception("session failed")
        outcome = {"result": "internal", "message": f"{type(exc).__name__}: {exc}"}
        await conn.fail(WireError(ErrorCode.INTERNAL, f"internal error: {type(exc).__name__}: {exc}"[:500]))
    finally:
        conn.stop_idle_timer()
        conn.close_stream()
        await conn.stop_sender()
        sessions.release()
        log.info("session ended", extra={"fields": {
            **outcome, "model": conn.model_id, "frames_out": conn.frames_out, "bytes_in": conn.bytes_in,
            "bytes_out": conn.bytes_out, "seconds": round(time.monotonic() - conn.started, 3),
            "client": _client(websocket)}})
