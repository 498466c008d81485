"""Event-loop lag: how late the server's event loop wakes up, the delay every stream of the process shares.

:class:`LoopLagMonitor` is one task that sleeps ``period_s`` at a time and records how much later than asked it
woke (a busy loop, a long tick, a garbage collection, or the process not being scheduled). The last
``window`` wake-ups are kept; ``/healthz`` reports their p50 / p99 / max, and ``benchmarks/ws_load.py`` reads them
after each level to tell the server's own delays from the clients' and the network's.
"""

from __future__ import annotations

import asyncio
import contextlib

import numpy as np


def lag_summary(lags_s: np.ndarray) -> dict[str, float]:
    """p50 / p99 / max of lateness samples (s) in ms; zeros when there are none."""
    if not len(lags_s):
        return {"p50": 0.0, "p99": 0.0, "max": 0.0, "n": 0}
    ms = 1000.0 * np.asarray(lags_s, dtype=np.float64)
    return {"p50": round(float(np.percentile(ms, 50)), 3), "p99": round(float(np.percentile(ms, 99)), 3),
            "max": round(float(ms.max()), 3), "n": int(len(ms))}


class LoopLagMonitor:
    """Samples the running loop's wake-up lateness every ``period_s`` into a ring of ``window`` samples."""

    def __init__(self, period_s: float = 0.01, window: int = 6000) -> None:
        if not period_s > 0 or window < 1:
            raise ValueError(f"period_s must be > 0 and window >= 1, got {period_s!r}, {window!r}")
        self.period_s = float(period_s)
        self._ring = np.zeros(int(window))
        self._count = 0
        self._task: asyncio.Task | None = None

    def record(self, lag_s: float) -> None:
        self._ring[self._count % len(self._ring)] = max(0.0, lag_s)
        self._count += 1

    def samples(self) -> np.ndarray:
        """The kept samples (s), oldest first."""
        n = min(self._count, len(self._ring))
        start = self._count % len(self._ring) if self._count > len(self._ring) else 0
        return np.roll(self._ring, -start)[:n]

    def summary(self) -> dict[str, float]:
        return lag_summary(self.samples())

    async def _run(self) -> None:
        loop = asyncio.get_running_loop()
        while True:
            due = loop.time() + self.period_s
            await asyncio.sleep(self.period_s)
            self.record(loop.time() - due)

    def start(self) -> None:
        if self._task is None or self._task.done():
            self._task = asyncio.get_running_loop().create_task(self._run(), name="mouthpiece-loop-lag")

    async def stop(self) -> None:
        task, self._task = self._task, None
        if task is not None:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task
