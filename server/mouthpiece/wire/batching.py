"""FAP frame batching: hold frames until one message's worth (``Hello.fap_batch_ms``), shared by both sockets."""

from __future__ import annotations

import numpy as np

from mouthpiece.wire import codec


class FrameBatcher:
    """Holds FAP frames until ``min_frames`` are ready, so that one message carries several frames.

    Fewer, larger FapFrames messages cost less per frame on the wire (framing, keyframes) and in the server
    (per-message handling), at up to ``min_frames - 1`` frame periods of extra latency.  1 = send at once.
    """

    def __init__(self, min_frames: int, n_faps: int):
        self.min_frames = max(1, int(min_frames))
        self._held = np.empty((0, n_faps))

    def add(self, values: np.ndarray) -> list[np.ndarray]:
        """Frames ready to send now, as message-sized parts (each <= MAX_FAP_FRAMES_PER_MESSAGE)."""
        values = np.asarray(values)
        if self.min_frames == 1 and not len(self._held):
            ready, self._held = values, self._held[:0]
        else:
            held = np.vstack([self._held, values])
            n = len(held) - len(held) % self.min_frames
            ready, self._held = held[:n], held[n:]
        return self._parts(ready)

    def flush(self) -> list[np.ndarray]:
        ready, self._held = self._held, self._held[:0]
        return self._parts(ready)

    @property
    def held(self) -> int:
        return len(self._held)

    @staticmethod
    def _parts(values: np.ndarray) -> list[np.ndarray]:
        step = codec.MAX_FAP_FRAMES_PER_MESSAGE
        return [values[i:i + step] for i in range(0, len(values), step)]
