"""`BatchEngine`: the /ws/synthesize streams of one model processed together by one tick task.

One :class:`mouthpiece.synth.batch.StreamBatch` per (model, output decimation step); a connection's audio is
``batch.push`` (a copy into the stream's ring, no computation) and one task calls ``batch.tick()`` every
``Settings.tick_ms`` for every batch that received audio since its last tick, handing each stream its FapBlock
through the stream's ``deliver`` callback (which feeds the connection's bounded send queue). ``End`` is
``batch.flush`` (synchronous, the stream's remaining frames), a disconnect is ``batch.remove``.

Models ``StreamBatch`` refuses (``deltas > 0`` or any other ``InputError``) are not handled here:
:meth:`BatchEngine.open` raises ``InputError`` and the caller falls back to a per-stream ``StreamSession``.

Bounded buffers: a stream may push at most ``max_pending_samples`` between two ticks; a connection that has
more waits for the next tick (:meth:`BatchStream.push` is a coroutine), which also stops reading that client's
socket, so a client sending faster than real time is paced by TCP instead of buffered.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Callable

import numpy as np

from mouthpiece.errors import InputError
from mouthpiece.synth.batch import StreamBatch
from mouthpiece.synth.stream import FapBlock

log = logging.getLogger("mouthpiece.synth.engine")

Deliver = Callable[[FapBlock | None], None]
"""Receives each tick's FapBlock of one stream, or None once when the stream failed (its batch's tick raised)."""


def open_batched_or_session(engine: BatchEngine | None, model, output_rate: float, deliver: Deliver):
    """A stream of ``model`` at ``output_rate``: a ``BatchStream`` of the engine's shared batch (its frames come
    through ``deliver`` from the tick task; ``await push``), or, without an engine or for a model the batch
    refuses, a ``StreamSession`` (its frames are what ``push`` returns)."""
    from mouthpiece.synth.stream import StreamSession  # noqa: PLC0415

    if engine is not None:
        try:
            return engine.open(model, output_rate, deliver)
        except InputError as exc:
            log.info("batch engine refused the model; per-stream session", extra={"fields": {
                "model": model.name, "reason": str(exc)}})
    return StreamSession(model, input_rate=int(model.feature_config.sr), output_rate=output_rate)


class BatchStream:
    """One connection's stream in a shared batch: ``await push(samples)``, ``flush()``, ``close()``."""

    def __init__(self, engine: BatchEngine, entry: _Entry, deliver: Deliver) -> None:
        self.engine = engine
        self._entry = entry
        self.batch = entry.batch
        self.sid = entry.batch.add()
        entry.deliver[self.sid] = deliver
        self._pending = 0  # samples pushed since the last tick of this batch
        self._tick_seen = entry.ticks
        self.closed = False

    @property
    def latency_samples(self) -> int:
        return self.batch.latency_samples

    @property
    def latency_ms(self) -> float:
        return self.batch.latency_ms

    @property
    def fap_ids(self) -> tuple[int, ...]:
        return self.batch.fap_ids

    async def push(self, samples: np.ndarray) -> None:
        """Buffer audio for the next tick; waits for ticks while this stream's pending audio would overflow."""
        entry, limit = self._entry, self.engine.max_pending_samples
        n = int(np.size(samples))
        if n > limit:
            raise InputError(f"an audio chunk of {n} samples exceeds the batch's {limit} samples per tick")
        while True:
            if self.closed:
                raise InputError("the stream is closed")
            if entry.ticks != self._tick_seen:
                self._tick_seen, self._pending = entry.ticks, 0
            if self._pending + n <= limit:
                break
            await entry.ticked.wait_next()
        self.batch.push(self.sid, samples)
        self._pending += n
        entry.dirty = True
        self.engine.wake()

    def flush(self) -> FapBlock:
        """The stream's remaining frames (audio pushed since the last tick included); the stream ends."""
        self.closed = True
        self._entry.deliver.pop(self.sid, None)
        block = self.batch.flush(self.sid)
        self.engine._maybe_drop(self._entry)
        return block

    def close(self) -> None:
        """Drop the stream without its remaining frames (disconnects, errors). Idempotent."""
        if self.closed:
            return
        self.closed = True
        self._entry.deliver.pop(self.sid, None)
        try:
            self.batch.remove(self.sid)
        except InputError:
            pass
        self.engine._maybe_drop(self._entry)


class _TickSignal:
    """Wakes every coroutine waiting for the next tick of one batch."""

    def __init__(self) -> None:
        self._future: asyncio.Future | None = None

    async def wait_next(self) -> None:
        if self._future is None or self._future.done():
            self._future = asyncio.get_running_loop().create_future()
        await asyncio.shield(self._future)

    def fire(self) -> None:
        if self._future is not None and not self._future.done():
            self._future.set_result(None)
        self._future = None


class _Entry:
    def __init__(self, key, model, batch: StreamBatch) -> None:
        self.key = key
        self.model = model  # held so that id(model) in the key stays unique while the entry lives
        self.batch = batch
        self.deliver: dict[int, Deliver] = {}
        self.dirty = False
        self.ticks = 0
        self.ticked = _TickSignal()


class BatchEngine:
    """Per-model ``StreamBatch`` es and the task that ticks them every ``tick_ms``."""

    def __init__(self, tick_ms: float = 5.0, *, max_pending_samples: int = 16384) -> None:
        if not tick_ms > 0:
            raise InputError(f"tick_ms must be > 0, got {tick_ms!r}")
        self.tick_s = float(tick_ms) / 1000.0
        self.max_pending_samples = int(max_pending_samples)
        self._entries: dict[tuple, _Entry] = {}
        self._task: asyncio.Task | None = None
        self._wake: asyncio.Event | None = None
        self.ticks = 0
        self.tick_seconds = 0.0  # CPU-ish wall time spent inside ticks (for logs / benchmarks)

    # ── streams ──

    def open(self, model, output_rate: float, deliver: Deliver) -> BatchStream:
        """A stream of ``model`` at ``output_rate`` FAP frames/s; raises InputError if StreamBatch refuses it."""
        key = (id(model), float(output_rate))
        entry = self._entries.get(key)
        if entry is None or entry.model is not model:
            batch = StreamBatch(model, output_rate=output_rate, backend="numpy",
                                max_pending_samples=self.max_pending_samples)
            entry = self._entries[key] = _Entry(key, model, batch)
        self._ensure_task()
        return BatchStream(self, entry, deliver)

    def _maybe_drop(self, entry: _Entry) -> None:
        if len(entry.batch) == 0 and self._entries.get(entry.key) is entry:
            del self._entries[entry.key]
            entry.ticked.fire()

    # ── the tick task ──

    def wake(self) -> None:
        if self._wake is not None:
            self._wake.set()

    def _ensure_task(self) -> None:
        if self._task is None or self._task.done():
            self._wake = asyncio.Event()
            self._task = asyncio.create_task(self._run(), name="mouthpiece-batch-tick")

    async def start(self) -> None:
        self._ensure_task()

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None and not task.done():
            task.cancel()
            try:
                await task
            except asyncio.CancelledError:
                pass
        for entry in list(self._entries.values()):
            entry.ticked.fire()

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        due = loop.time() + self.tick_s
        while True:
            if not any(e.dirty for e in self._entries.values()):
                # idle: sleep until some stream pushes audio, then tick on the regular grid
                self._wake.clear()
                await self._wake.wait()
                now = loop.time()
                due = max(due, now)
            delay = due - loop.time()
            if delay > 0:
                await asyncio.sleep(delay)
            self.tick_once()
            due += self.tick_s
            now = loop.time()
            if due < now:  # fell behind (an overloaded core): do not burst, keep the grid
                due = now + self.tick_s - ((now - due) % self.tick_s)

    def tick_once(self) -> None:
        """One tick of every batch that received audio; each stream's block goes to its deliver callback."""
        t0 = time.perf_counter()
        for entry in list(self._entries.values()):
            if not entry.dirty:
                continue
            entry.dirty = False
            try:
                blocks = entry.batch.tick(pushed_only=True)
            except Exception:  # noqa: BLE001 - a bug must not stop the other models' streams
                log.exception("batch tick failed", extra={"fields": {"streams": len(entry.batch)}})
                blocks = {}
                for deliver in list(entry.deliver.values()):
                    deliver(None)  # None: the stream failed
            entry.ticks += 1
            deliver_of = entry.deliver
            for sid, block in blocks.items():
                deliver = deliver_of.get(sid)
                if deliver is not None and len(block):
                    deliver(block)
            entry.ticked.fire()
        self.ticks += 1
        self.tick_seconds += time.perf_counter() - t0
