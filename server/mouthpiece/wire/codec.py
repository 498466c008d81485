"""Encode, decode and validate wire messages (proto/mouthpiece/v1/stream.proto); FAP and PCM16 coding.

Pure functions over the generated classes in :mod:`mouthpiece.wire.stream_pb2`, plus two small stateful
objects per FAP stream (:class:`FapEncoder`, :class:`FapDecoder`) that only carry the delta-coding state.
No I/O. Everything a peer can get wrong raises :class:`WireError` with an :class:`ErrorCode` (the same
numbers as the proto ``ErrorCode``) and a message that names the bad value; the WebSocket layer turns it
into an ``Error`` message and the close code ``4000 + code`` (:func:`close_code`).

FAP payload coding (proto/README.md has the full description):

* quantisation: ``q = floor(value / step + 0.5)``, ``value = q * step`` (FAPU); one integer step per FAP.
* keyframe messages carry the absolute ``q`` of their first frame (``FapFrames.keyframe``, zigzag varints).
* every other value is the delta to the previous frame of the same FAP, zigzag-mapped and Rice-coded
  (``FapFrames.residuals``): per FAP a 5-bit parameter ``k``, then per value ``u >> k`` zero bits, a one
  bit, and the low ``k`` bits of ``u``; bits MSB-first, the last byte padded with zero bits.
"""

from __future__ import annotations

import enum
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
from google.protobuf import unknown_fields
from google.protobuf.message import DecodeError

from mouthpiece.errors import AudioError, InputError
from mouthpiece.wire import stream_pb2 as pb

__all__ = [
    "PROTOCOL_VERSION",
    "MAX_MESSAGE_BYTES",
    "MAX_AUDIO_CHUNK_SAMPLES",
    "MAX_FAP_FRAMES_PER_MESSAGE",
    "MAX_QUANTISED",
    "ErrorCode",
    "CloseCode",
    "close_code",
    "WireError",
    "FapFormat",
    "FAP_TABLE",
    "default_fap_format",
    "check_quant_steps",
    "choose_frame_period",
    "quantise_faps",
    "dequantise_faps",
    "zigzag_encode",
    "zigzag_decode",
    "rice_encode",
    "rice_decode",
    "encode_fap_frames",
    "decode_fap_frames",
    "FapEncoder",
    "FapDecoder",
    "pack_pcm16",
    "unpack_pcm16",
    "pcm16_to_float",
    "encode_message",
    "decode_client_message",
    "decode_server_message",
    "validate_hello",
    "validate_audio_chunk",
    "validate_join",
    "expect_sequence",
    "sequence_gap",
    "hello",
    "audio_chunk",
    "end",
    "error_message",
]

PROTOCOL_VERSION = 1
"""The protocol version this code speaks (``Hello.protocol_version`` / ``Ready.protocol_version``)."""

MAX_MESSAGE_BYTES = 65536
"""Largest serialised envelope either side accepts (one WebSocket binary frame)."""

MAX_AUDIO_CHUNK_SAMPLES = 16384
"""Largest AudioChunk: 16384 PCM16 samples = 32768 bytes (1.02 s at 16 kHz)."""

MAX_FAP_FRAMES_PER_MESSAGE = 1024
"""Largest ``FapFrames.n_frames`` (10 s at 100 fps)."""

MAX_QUANTISED = (1 << 30) - 1
"""Quantised FAP values lie in ``[-MAX_QUANTISED, MAX_QUANTISED]``, so every delta fits a sint32."""

MIN_SAMPLE_RATE, MAX_SAMPLE_RATE = 8000, 48000
MAX_FAP_RATE = 200.0
MAX_FAP_BATCH_MS = 1000.0
AUDIO_ENCODINGS = (pb.SAMPLE_ENCODING_PCM16LE, pb.SAMPLE_ENCODING_OPUS)
"""What ``Hello.encoding`` may choose: PCM16LE samples, or one Opus packet per AudioChunk (``wire.opus``)."""
"""Largest Hello.fap_batch_ms: FAP frames held per message, in ms of frames."""
_RICE_K_BITS = 5
_MAX_RICE_K = (1 << _RICE_K_BITS) - 1


# ───────────────────────────── errors and close codes ─────────────────────────────


class ErrorCode(enum.IntEnum):
    """The proto ``ErrorCode`` without its prefix (``ErrorCode.BAD_MESSAGE == pb.ERROR_CODE_BAD_MESSAGE``)."""

    UNSPECIFIED = 0
    BAD_MESSAGE = 1
    UNEXPECTED_MESSAGE = 2
    PROTOCOL_VERSION = 3
    UNKNOWN_MODEL = 4
    UNSUPPORTED_ENCODING = 5
    UNSUPPORTED_SAMPLE_RATE = 6
    UNSUPPORTED_FAP_RATE = 7
    MESSAGE_TOO_LARGE = 8
    OUT_OF_ORDER = 9
    TOO_MANY_SESSIONS = 10
    IDLE_TIMEOUT = 11
    TOO_SLOW = 12
    UNAUTHORIZED = 13
    ROOM_FULL = 14
    INTERNAL = 15
    SHUTTING_DOWN = 16


class CloseCode(enum.IntEnum):
    """WebSocket close codes the server uses: 1000/1001, and 4000 + ErrorCode after an Error message."""

    NORMAL = 1000
    GOING_AWAY = 1001
    BAD_MESSAGE = 4001
    UNEXPECTED_MESSAGE = 4002
    PROTOCOL_VERSION = 4003
    UNKNOWN_MODEL = 4004
    UNSUPPORTED_ENCODING = 4005
    UNSUPPORTED_SAMPLE_RATE = 4006
    UNSUPPORTED_FAP_RATE = 4007
    MESSAGE_TOO_LARGE = 4008
    OUT_OF_ORDER = 4009
    TOO_MANY_SESSIONS = 4010
    IDLE_TIMEOUT = 4011
    TOO_SLOW = 4012
    UNAUTHORIZED = 4013
    ROOM_FULL = 4014
    INTERNAL = 4015
    SHUTTING_DOWN = 4016


def close_code(code: ErrorCode | int) -> CloseCode:
    """The WebSocket close code that follows an ``Error`` with ``code`` (4000 + code)."""
    code = ErrorCode(code)
    if code is ErrorCode.UNSPECIFIED:
        raise ValueError("ErrorCode.UNSPECIFIED has no close code; pick a real error code")
    return CloseCode(4000 + int(code))


class WireError(InputError):
    """A message from the peer is malformed or not allowed now. ``code`` is an :class:`ErrorCode`."""

    def __init__(self, code: ErrorCode | int, message: str) -> None:
        super().__init__(message)
        self.code = ErrorCode(code)
        self.message = message

    @property
    def close_code(self) -> CloseCode:
        return close_code(self.code)

    def to_message(self) -> pb.ServerMessage:
        """The ``ServerMessage(error=...)`` to send before closing with :attr:`close_code`."""
        return error_message(self.code, self.message)

    def __repr__(self) -> str:
        return f"WireError({self.code.name}, {self.message!r})"


# ───────────────────────────── FAP stream format ─────────────────────────────

_UNIT_NAMES = {"MNS": pb.FAP_UNIT_MNS, "MW": pb.FAP_UNIT_MW, "ENS": pb.FAP_UNIT_ENS, "ES": pb.FAP_UNIT_ES,
               "IRISD": pb.FAP_UNIT_IRISD, "AU": pb.FAP_UNIT_AU}

# FAP id → (unit, range low, range high in FAPU, quantisation step in FAPU).
# Ranges: lip and jaw displacements stay within one mouth-nose separation / mouth width of neutral,
# i.e. ±1024 FAPU (MNS = MNS0/1024, MW = MW0/1024).
# Step 8 FAPU → max error 4 FAPU = 0.2 % of the 2048-FAPU range (requirement: < 1 %; RMS error
# 8/sqrt(12) = 2.3 FAPU), i.e. 0.12 mm at MNS0 = 30 mm: a quarter of a pixel on a 500-px face, and
# several times below the noise of the training tracks themselves (MediaPipe on 160-256 px video:
# ~1 px ≈ 10-17 FAPU; EMA coils ~0.5 mm ≈ 17 FAPU). It is MPEG-4 FBA's own default step for these
# FAPs (2) at fap_quant 4. Halving it to 4 costs ~1 bit per value (~+90 bit/s for 4 FAPs at 25 fps) and
# puts real lip tracks just over the 1 kbit/s budget (benchmarks/bandwidth.py measures both).
FAP_TABLE: Mapping[int, tuple[str, float, float, int]] = {
    3: ("MNS", -1024.0, 1024.0, 8),   # open_jaw
    4: ("MNS", -1024.0, 1024.0, 8),   # lower_t_midlip
    5: ("MNS", -1024.0, 1024.0, 8),   # raise_b_midlip
    51: ("MNS", -1024.0, 1024.0, 8),  # lower_t_midlip_o
    52: ("MNS", -1024.0, 1024.0, 8),  # raise_b_midlip_o
    53: ("MW", -1024.0, 1024.0, 8),   # stretch_l_cornerlip_o
    54: ("MW", -1024.0, 1024.0, 8),   # stretch_r_cornerlip_o
    55: ("MNS", -1024.0, 1024.0, 8),  # lower_t_lip_lm_o
    56: ("MNS", -1024.0, 1024.0, 8),  # lower_t_lip_rm_o
    57: ("MNS", -1024.0, 1024.0, 8),  # raise_b_lip_lm_o
    58: ("MNS", -1024.0, 1024.0, 8),  # raise_b_lip_rm_o
    59: ("MNS", -1024.0, 1024.0, 8),  # raise_l_cornerlip_o
    60: ("MNS", -1024.0, 1024.0, 8),  # raise_r_cornerlip_o
}


def check_quant_steps(steps: Sequence[int], ranges: Sequence[tuple[float, float]], *,
                      fap_ids: Sequence[int] | None = None, max_error_fraction: float = 0.01) -> None:
    """Raise ``ValueError`` unless every step's max error (step/2) is below ``max_error_fraction`` of its range."""
    if len(steps) != len(ranges):
        raise ValueError(f"got {len(steps)} quantisation steps for {len(ranges)} FAP ranges")
    for i, (step, (lo, hi)) in enumerate(zip(steps, ranges)):
        name = f"FAP {fap_ids[i]}" if fap_ids is not None else f"FAP #{i}"
        if not (hi > lo):
            raise ValueError(f"{name}: range ({lo}, {hi}) is empty")
        if int(step) != step or step < 1:
            raise ValueError(f"{name}: quantisation step {step!r} is not a positive integer")
        if step / 2 >= max_error_fraction * (hi - lo):
            raise ValueError(f"{name}: step {step} FAPU gives max error {step / 2} FAPU, not below "
                             f"{max_error_fraction:.0%} of its range {hi - lo:g} FAPU")


@dataclass(frozen=True)
class FapFormat:
    """How a FAP stream is coded: the Python side of ``pb.FapStream``.

    Frame ``n`` of the stream depicts audio sample ``n * frame_period_samples`` at ``sample_rate``.
    """

    fap_ids: tuple[int, ...]
    units: tuple[int, ...]            # pb.FapUnit values, one per FAP
    quant_steps: tuple[int, ...]      # FAPU per step, one per FAP
    sample_rate: int = 16000
    frame_period_samples: int = 640
    keyframe_interval: int = 25

    def __post_init__(self) -> None:
        n = len(self.fap_ids)
        if n == 0:
            raise ValueError("a FAP stream needs at least one FAP id")
        if len(set(self.fap_ids)) != n:
            raise ValueError(f"FAP ids {self.fap_ids} contain duplicates")
        if len(self.units) != n or len(self.quant_steps) != n:
            raise ValueError(f"got {n} FAP ids, {len(self.units)} units and {len(self.quant_steps)} "
                             f"quantisation steps; they must be equal")
        for fap, unit, step in zip(self.fap_ids, self.units, self.quant_steps):
            if not 1 <= fap <= 68:
                raise ValueError(f"FAP id {fap} is not an MPEG-4 FAP (1..68)")
            if unit not in _UNIT_NAMES.values():
                raise ValueError(f"FAP {fap}: unit {unit} is not a known FapUnit")
            if int(step) != step or step < 1:
                raise ValueError(f"FAP {fap}: quantisation step {step!r} is not a positive integer")
        if self.sample_rate < 1:
            raise ValueError(f"sample_rate {self.sample_rate} must be positive")
        if self.frame_period_samples < 1:
            raise ValueError(f"frame_period_samples {self.frame_period_samples} must be positive")
        if self.keyframe_interval < 0:
            raise ValueError(f"keyframe_interval {self.keyframe_interval} must be >= 0")

    @property
    def n_faps(self) -> int:
        return len(self.fap_ids)

    @property
    def fap_rate(self) -> float:
        """FAP frames per second."""
        return self.sample_rate / self.frame_period_samples

    def frame_sample(self, frame: int) -> int:
        """Audio sample index (at ``sample_rate``) that stream frame ``frame`` depicts."""
        return frame * self.frame_period_samples

    def to_pb(self) -> pb.FapStream:
        return pb.FapStream(fap_ids=self.fap_ids, units=self.units, quant_steps=self.quant_steps,
                            sample_rate=self.sample_rate, frame_period_samples=self.frame_period_samples,
                            keyframe_interval=self.keyframe_interval)

    @classmethod
    def from_pb(cls, msg: pb.FapStream) -> FapFormat:
        """Read a ``FapStream``; a malformed one raises ``WireError(BAD_MESSAGE)``."""
        try:
            return cls(tuple(msg.fap_ids), tuple(msg.units), tuple(msg.quant_steps), msg.sample_rate,
                       msg.frame_period_samples, msg.keyframe_interval)
        except ValueError as exc:
            raise WireError(ErrorCode.BAD_MESSAGE, f"FapStream: {exc}") from None


def default_fap_format(fap_ids: Sequence[int] = (51, 52, 59, 60), *, sample_rate: int = 16000,
                       frame_period_samples: int = 640, keyframe_interval: int = 25,
                       table: Mapping[int, tuple[str, float, float, int]] = FAP_TABLE) -> FapFormat:
    """The format for ``fap_ids`` with units and steps from ``table`` (checked against its ranges)."""
    missing = [f for f in fap_ids if f not in table]
    if missing:
        raise ValueError(f"FAP ids {missing} are not in the FAP table (known: {sorted(table)})")
    rows = [table[f] for f in fap_ids]
    steps = [r[3] for r in rows]
    check_quant_steps(steps, [(r[1], r[2]) for r in rows], fap_ids=fap_ids)
    return FapFormat(tuple(int(f) for f in fap_ids), tuple(_UNIT_NAMES[r[0]] for r in rows),
                     tuple(int(s) for s in steps), sample_rate, frame_period_samples, keyframe_interval)


def choose_frame_period(sample_rate: int, fap_rate: float, *, default_rate: float) -> int:
    """Samples per FAP frame for a requested ``fap_rate`` (0 = ``default_rate``): the nearest integer period.

    Raises ``WireError(UNSUPPORTED_FAP_RATE)`` for a rate that is not finite, negative, or above
    ``MAX_FAP_RATE``.
    """
    if not math.isfinite(fap_rate) or fap_rate < 0 or fap_rate > MAX_FAP_RATE:
        raise WireError(ErrorCode.UNSUPPORTED_FAP_RATE,
                        f"Hello.fap_rate {fap_rate!r} is outside 0 (model default) .. {MAX_FAP_RATE:g} fps")
    rate = fap_rate or default_rate
    return max(1, int(math.floor(sample_rate / rate + 0.5)))


# ───────────────────────────── quantisation and residual coding ─────────────────────────────


def quantise_faps(values: np.ndarray, steps: Sequence[int]) -> np.ndarray:
    """FAP values ``(n_frames, n_faps)`` in FAPU → int32 steps, ``q = floor(v / step + 0.5)``."""
    rows = _float_rows(values, len(steps))
    return np.array(_quantise_rows(rows, steps), dtype=np.int32).reshape(len(rows), len(steps))


def _float_rows(values: np.ndarray, n_faps: int) -> list[list[float]]:
    """``(n_frames, n_faps)`` FAP values as Python lists, after checking the shape."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise InputError(f"FAP values must be (n_frames, n_faps), got shape {v.shape}")
    if v.shape[1] != n_faps:
        raise InputError(f"got {v.shape[1]} FAPs per frame, expected {n_faps}")
    return v.tolist()


def _quantise_rows(rows: list[list[float]], steps: Sequence[int]) -> list[list[int]]:
    """:func:`quantise_faps` on rows of ``len(steps)`` values: the encoder's per-message path (a frame or a few
    per message, where a dozen numpy calls would cost more than the arithmetic). Same float64 operations as numpy."""
    steps = [float(x) for x in steps]
    out = []
    for t, row in enumerate(rows):
        q_row = []
        for f, (x, step) in enumerate(zip(row, steps)):
            if not math.isfinite(x):
                raise InputError(f"FAP value at frame {t}, FAP #{f} is {x}, not finite")
            q = math.floor(x / step + 0.5)
            if q > MAX_QUANTISED or q < -MAX_QUANTISED:
                raise InputError(f"FAP value {x} at frame {t}, FAP #{f} is beyond ±{MAX_QUANTISED} steps")
            q_row.append(q)
        out.append(q_row)
    return out


def dequantise_faps(q: np.ndarray, steps: Sequence[int], *, dtype: type = np.float32) -> np.ndarray:
    """Quantised ``(n_frames, n_faps)`` → FAPU values ``q * step`` (product in float64, then ``dtype``)."""
    return (np.asarray(q, dtype=np.float64) * np.asarray(steps, dtype=np.float64)).astype(dtype)


def zigzag_encode(d: np.ndarray) -> np.ndarray:
    """Signed → unsigned (0, -1, 1, -2, … → 0, 1, 2, 3, …), as protobuf's sint32."""
    d = np.asarray(d, dtype=np.int64)
    return ((d << 1) ^ (d >> 63)).astype(np.uint64)


def zigzag_decode(u: np.ndarray) -> np.ndarray:
    u = np.asarray(u, dtype=np.uint64)
    return ((u >> np.uint64(1)).astype(np.int64) ^ -((u & np.uint64(1)).astype(np.int64)))


def _rice_k(values: Sequence[int]) -> int:
    """The k in 0..31 with the fewest bits for ``values`` (ties → smallest k).

    bits(k) = sum(u >> k) + (k + 1)·n, and bits(k + 1) - bits(k) = n - sum(ceil((u >> k) / 2)) never decreases
    with k (u >> k only shrinks), so bits is convex in k: the first k whose next step does not save is the
    smallest minimiser.
    """
    n = len(values)
    if n == 1:
        x, k = values[0], 0
        while k < _MAX_RICE_K and (x + 1) >> 1 > 1:
            x >>= 1
            k += 1
        return k
    k = 0
    while k < _MAX_RICE_K and sum(((x >> k) + 1) >> 1 for x in values) > n:
        k += 1
    return k


def rice_encode(channels) -> bytes:
    """Rice-code unsigned values ``(n_values, n_channels)``; per channel a 5-bit k, then its values.

    Returns b"" when there are no values. The encoder's k is the bit-count minimum (ties → smallest),
    which makes the output canonical.
    """
    u = np.asarray(channels, dtype=np.uint64)
    if u.ndim != 2 or u.shape[0] == 0:
        return b""
    return _rice_encode_columns(u.T.tolist())


def _rice_encode_columns(columns: list[list[int]]) -> bytes:
    acc, nbits = 0, 0  # the bit string so far, as one integer (first bit most significant)
    for col in columns:
        k = _rice_k(col)
        acc, nbits = (acc << _RICE_K_BITS) | k, nbits + _RICE_K_BITS
        mask, one = (1 << k) - 1, 1 << k
        for x in col:
            q = x >> k
            acc = (acc << (q + 1 + k)) | one | (x & mask)  # q zeros, a one, k remainder bits
            nbits += q + 1 + k
    pad = -nbits % 8
    return (acc << pad).to_bytes((nbits + pad) // 8, "big")


def rice_decode(data: bytes, n_values: int, n_channels: int) -> np.ndarray:
    """Inverse of :func:`rice_encode` → uint64 ``(n_values, n_channels)``; strict (canonical padding)."""
    if n_values == 0:
        if data:
            raise WireError(ErrorCode.BAD_MESSAGE,
                            f"FapFrames.residuals has {len(data)} bytes but codes no values")
        return np.zeros((0, n_channels), dtype=np.uint64)
    bits = format(int.from_bytes(data, "big"), f"0{8 * len(data)}b") if data else ""
    out = np.zeros((n_values, n_channels), dtype=np.uint64)
    pos, nbits = 0, len(bits)
    for c in range(n_channels):
        if pos + _RICE_K_BITS > nbits:
            raise WireError(ErrorCode.BAD_MESSAGE,
                            f"FapFrames.residuals ends before the Rice parameter of FAP #{c}")
        k = int(bits[pos:pos + _RICE_K_BITS], 2)
        pos += _RICE_K_BITS
        for i in range(n_values):
            one = bits.find("1", pos)
            if one < 0 or one + 1 + k > nbits:
                raise WireError(ErrorCode.BAD_MESSAGE,
                                f"FapFrames.residuals ends inside value {i} of FAP #{c}")
            q = one - pos
            r = int(bits[one + 1:one + 1 + k], 2) if k else 0
            value = (q << k) | r
            if value >= 1 << 32:
                raise WireError(ErrorCode.BAD_MESSAGE,
                                f"FapFrames.residuals value {i} of FAP #{c} ({value}) exceeds 32 bits")
            out[i, c] = value
            pos = one + 1 + k
    rest = nbits - pos
    if rest >= 8 or "1" in bits[pos:]:
        raise WireError(ErrorCode.BAD_MESSAGE,
                        f"FapFrames.residuals has {rest} bits after the last value; expected < 8 zero bits")
    return out


def encode_fap_frames(q, *, first_frame: int, previous=None) -> pb.FapFrames:
    """Code quantised frames ``(n_frames, n_faps)`` int; ``previous`` = last frame before them, or None
    for a keyframe (absolute first frame)."""
    q = np.asarray(q, dtype=np.int64)
    if q.ndim != 2:
        raise InputError(f"quantised FAP frames must be (n_frames, n_faps), got shape {q.shape}")
    return _encode_rows(q.tolist(), q.shape[1], first_frame=first_frame,
                        previous=None if previous is None else np.asarray(previous, dtype=np.int64).ravel().tolist())


def _encode_rows(rows: list[list[int]], n_faps: int, *, first_frame: int,
                 previous: list[int] | None) -> pb.FapFrames:
    """:func:`encode_fap_frames` on Python lists (the per-message path of :class:`FapEncoder`)."""
    n_frames = len(rows)
    if n_frames > MAX_FAP_FRAMES_PER_MESSAGE:
        raise InputError(f"{n_frames} FAP frames in one message; at most {MAX_FAP_FRAMES_PER_MESSAGE}")
    peak = max((abs(x) for row in rows for x in row), default=0)
    if peak > MAX_QUANTISED:
        raise InputError(f"quantised FAP value {peak} is beyond ±{MAX_QUANTISED}")
    if first_frame < 0:
        raise InputError(f"first_frame {first_frame} must be >= 0")
    msg = pb.FapFrames(first_frame=first_frame, n_frames=n_frames)
    if n_frames == 0:
        return msg
    if previous is None:
        msg.keyframe.extend(rows[0])
        prev, rows = rows[0], rows[1:]
    else:
        if len(previous) != n_faps:
            raise InputError(f"previous frame has {len(previous)} FAPs, frames have {n_faps}")
        prev = previous
    columns: list[list[int]] = [[] for _ in range(n_faps)]
    for row in rows:
        for col, x, p in zip(columns, row, prev):
            d = x - p
            col.append(d << 1 if d >= 0 else (-d << 1) - 1)  # zigzag, as protobuf's sint32
        prev = row
    if rows:
        msg.residuals = _rice_encode_columns(columns)
    return msg


def decode_fap_frames(msg: pb.FapFrames, n_faps: int, *, previous: np.ndarray | None) -> np.ndarray:
    """Quantised frames ``(n_frames, n_faps)`` int32 from a FapFrames message.

    ``previous`` is the last decoded frame of the stream (needed unless ``msg`` is a keyframe).
    """
    n_frames = msg.n_frames
    if n_frames > MAX_FAP_FRAMES_PER_MESSAGE:
        raise WireError(ErrorCode.MESSAGE_TOO_LARGE,
                        f"FapFrames.n_frames {n_frames} exceeds {MAX_FAP_FRAMES_PER_MESSAGE}")
    key = list(msg.keyframe)
    if n_frames == 0:
        if key or msg.residuals:
            raise WireError(ErrorCode.BAD_MESSAGE, "FapFrames with n_frames 0 carries values")
        return np.zeros((0, n_faps), dtype=np.int32)
    if key:
        if len(key) != n_faps:
            raise WireError(ErrorCode.BAD_MESSAGE,
                            f"FapFrames.keyframe has {len(key)} values, expected {n_faps} (one per FAP)")
        start = np.asarray(key, dtype=np.int64)
        deltas = zigzag_decode(rice_decode(msg.residuals, n_frames - 1, n_faps))
        q = np.concatenate([start[None, :], start[None, :] + np.cumsum(deltas, axis=0)])
    else:
        if previous is None:
            raise WireError(ErrorCode.BAD_MESSAGE,
                            f"FapFrames at frame {msg.first_frame} is not a keyframe and there is no "
                            f"previous frame to add its deltas to")
        prev = np.asarray(previous, dtype=np.int64).reshape(-1)
        deltas = zigzag_decode(rice_decode(msg.residuals, n_frames, n_faps))
        q = prev[None, :] + np.cumsum(deltas, axis=0)
    if np.abs(q).max() > MAX_QUANTISED:
        raise WireError(ErrorCode.BAD_MESSAGE,
                        f"FapFrames at frame {msg.first_frame} decodes to {int(np.abs(q).max())} steps, "
                        f"beyond ±{MAX_QUANTISED}")
    return q.astype(np.int32)


class FapEncoder:
    """Per-stream FAP coder: float frames in, ``FapFrames`` out; carries the previous frame and frame index.

    A message is a keyframe when it is the first, or when ``keyframe_interval`` frames (of the format)
    have passed since the last keyframe; ``keyframe_interval == 0`` makes every message a keyframe.
    """

    def __init__(self, fmt: FapFormat, *, first_frame: int = 0) -> None:
        self.format = fmt
        self.next_frame = first_frame
        self._previous: np.ndarray | None = None
        self._last_key: int | None = None

    def encode(self, values: np.ndarray) -> pb.FapFrames:
        """Frames ``(n_frames, n_faps)`` in FAPU (the next ones of the stream) → one FapFrames message."""
        steps = self.format.quant_steps
        return self._encode_rows(_quantise_rows(_float_rows(values, len(steps)), steps), len(steps))

    def encode_quantised(self, q: np.ndarray) -> pb.FapFrames:
        q = np.asarray(q)
        if q.ndim != 2 or q.shape[1] != self.format.n_faps:
            raise InputError(f"FAP frames must be (n_frames, {self.format.n_faps}), got shape {q.shape}")
        return self._encode_rows(q.astype(np.int64).tolist(), q.shape[1])

    def _encode_rows(self, rows: list[list[int]], n_faps: int) -> pb.FapFrames:
        """Rows already checked against the format (by ``encode`` / ``encode_quantised``)."""
        interval = self.format.keyframe_interval
        key = (self._previous is None or interval == 0
               or self.next_frame - (self._last_key or 0) >= interval)
        msg = _encode_rows(rows, n_faps, first_frame=self.next_frame, previous=None if key else self._previous)
        if rows:
            if key:
                self._last_key = self.next_frame
            self._previous = rows[-1]
            self.next_frame += len(rows)
        return msg

    def force_keyframe(self) -> None:
        """Make the next non-empty message a keyframe (e.g. when a listener joins)."""
        self._previous = None


class FapDecoder:
    """Per-stream FAP decoder; skips messages it cannot decode yet (late join, after a gap).

    ``push`` returns ``(first_frame, values)`` with values float32 ``(n_frames, n_faps)`` in FAPU, or
    None when the message was skipped (counted in ``skipped``) or empty.
    """

    def __init__(self, fmt: FapFormat) -> None:
        self.format = fmt
        self.skipped = 0
        self._previous: np.ndarray | None = None
        self._expected: int | None = None

    def push(self, msg: pb.FapFrames) -> tuple[int, np.ndarray] | None:
        if msg.n_frames == 0:
            decode_fap_frames(msg, self.format.n_faps, previous=None)  # validates
            return None
        if self._expected is not None and msg.first_frame != self._expected:
            self._previous = None  # a gap (dropped messages) or a jump: wait for the next keyframe
        if not msg.keyframe and self._previous is None:
            self.skipped += 1
            self._expected = None
            return None
        q = decode_fap_frames(msg, self.format.n_faps, previous=self._previous)
        self._previous = q[-1].astype(np.int64)
        self._expected = msg.first_frame + msg.n_frames
        return msg.first_frame, dequantise_faps(q, self.format.quant_steps)


# ───────────────────────────── PCM16 ─────────────────────────────


def pack_pcm16(samples: np.ndarray) -> bytes:
    """Mono samples → PCM16LE bytes. int16 is taken as is; floats in [-1, 1] are scaled by 32768,
    rounded and clipped to [-32768, 32767]."""
    x = np.asarray(samples)
    if x.ndim != 1:
        raise AudioError(f"audio must be mono 1-D samples, got shape {x.shape}")
    if x.dtype == np.int16:
        return x.astype("<i2", copy=False).tobytes()
    if not np.issubdtype(x.dtype, np.floating):
        raise AudioError(f"audio samples must be int16 or float, got {x.dtype}")
    if not np.all(np.isfinite(x)):
        raise AudioError(f"audio sample {int(np.argmax(~np.isfinite(x)))} is not finite")
    return np.clip(np.rint(x.astype(np.float64) * 32768.0), -32768, 32767).astype("<i2").tobytes()


def unpack_pcm16(data: bytes) -> np.ndarray:
    """PCM16LE bytes → int16 samples (native byte order)."""
    if len(data) % 2:
        raise WireError(ErrorCode.BAD_MESSAGE, f"PCM16 audio has an odd byte length {len(data)}")
    return np.frombuffer(data, dtype="<i2").astype(np.int16)


def pcm16_to_float(data: bytes) -> np.ndarray:
    """PCM16LE bytes → float32 samples in [-1, 1) (divided by 32768)."""
    return (unpack_pcm16(data).astype(np.float32) / np.float32(32768.0))


# ───────────────────────────── envelopes: encode, decode, validate ─────────────────────────────


def encode_message(msg: pb.ClientMessage | pb.ServerMessage) -> bytes:
    """Serialise an envelope deterministically; refuses an empty envelope or one above MAX_MESSAGE_BYTES."""
    if not isinstance(msg, (pb.ClientMessage, pb.ServerMessage)):
        raise TypeError(f"expected a ClientMessage or ServerMessage, got {type(msg).__name__}")
    if msg.WhichOneof("message") is None:
        raise InputError(f"{type(msg).__name__} has no message case set")
    data = msg.SerializeToString(deterministic=True)
    if len(data) > MAX_MESSAGE_BYTES:
        raise InputError(f"{type(msg).__name__}.{msg.WhichOneof('message')} is {len(data)} bytes, "
                         f"above MAX_MESSAGE_BYTES {MAX_MESSAGE_BYTES}")
    return data


def _parse(cls: type, data: bytes | bytearray | memoryview | str, what: str):
    if isinstance(data, str):
        raise WireError(ErrorCode.BAD_MESSAGE,
                        f"got a text frame ({len(data)} chars); {what} travels in binary frames only")
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(ErrorCode.BAD_MESSAGE, f"expected bytes for a {what}, got {type(data).__name__}")
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(ErrorCode.MESSAGE_TOO_LARGE,
                        f"message of {len(data)} bytes exceeds the limit of {MAX_MESSAGE_BYTES} bytes")
    if len(data) == 0:
        raise WireError(ErrorCode.BAD_MESSAGE, f"empty frame: a {what} has exactly one message case set")
    msg = cls()
    try:
        msg.ParseFromString(bytes(data))
    except DecodeError:
        raise WireError(ErrorCode.BAD_MESSAGE,
                        f"{len(data)} bytes starting {bytes(data[:8]).hex()} are not a valid {what}") from None
    if msg.WhichOneof("message") is None:
        fields = sorted({f.field_number for f in unknown_fields.UnknownFieldSet(msg)})
        raise WireError(ErrorCode.BAD_MESSAGE,
                        f"{what} has no known message case (unknown or mistyped field numbers {fields})")
    return msg


_ROOM_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")


def validate_hello(msg: pb.Hello) -> pb.Hello:
    """Check a Hello on its own (the server then checks the model id and rate against its registry)."""
    if msg.protocol_version == 0:
        raise WireError(ErrorCode.PROTOCOL_VERSION,
                        f"Hello.protocol_version is missing (0); this server speaks {PROTOCOL_VERSION}")
    if msg.protocol_version != PROTOCOL_VERSION:
        raise WireError(ErrorCode.PROTOCOL_VERSION, f"Hello.protocol_version {msg.protocol_version} "
                        f"is not supported; this server speaks {PROTOCOL_VERSION}")
    if msg.encoding == pb.SAMPLE_ENCODING_UNSPECIFIED:
        raise WireError(ErrorCode.UNSUPPORTED_ENCODING,
                        "Hello.encoding is unspecified; send SAMPLE_ENCODING_PCM16LE")
    if msg.encoding not in AUDIO_ENCODINGS:
        raise WireError(ErrorCode.UNSUPPORTED_ENCODING, f"Hello.encoding {msg.encoding} is unknown; send "
                                                        f"SAMPLE_ENCODING_PCM16LE (1) or SAMPLE_ENCODING_OPUS (2)")
    if msg.sample_rate and not MIN_SAMPLE_RATE <= msg.sample_rate <= MAX_SAMPLE_RATE:
        raise WireError(ErrorCode.UNSUPPORTED_SAMPLE_RATE, f"Hello.sample_rate {msg.sample_rate} Hz is "
                        f"outside {MIN_SAMPLE_RATE}..{MAX_SAMPLE_RATE} Hz (or 0 for the model's rate)")
    rate = msg.fap_rate
    if not math.isfinite(rate) or rate < 0 or rate > MAX_FAP_RATE:
        raise WireError(ErrorCode.UNSUPPORTED_FAP_RATE,
                        f"Hello.fap_rate {rate!r} is outside 0 (model default) .. {MAX_FAP_RATE:g} fps")
    if msg.HasField("fap_batch_ms") and not (math.isfinite(msg.fap_batch_ms)
                                              and 0 <= msg.fap_batch_ms <= MAX_FAP_BATCH_MS):
        raise WireError(ErrorCode.BAD_MESSAGE, f"Hello.fap_batch_ms {msg.fap_batch_ms!r} is outside "
                        f"0 (every frame at once) .. {MAX_FAP_BATCH_MS:g} ms")
    if len(msg.model_id) > 128 or any(not ch.isprintable() for ch in msg.model_id):
        raise WireError(ErrorCode.BAD_MESSAGE,
                        f"Hello.model_id {msg.model_id[:40]!r} is not a model id (printable, ≤ 128 chars)")
    return msg


def validate_audio_chunk(msg: pb.AudioChunk, *, max_samples: int = MAX_AUDIO_CHUNK_SAMPLES,
                         encoding: int = pb.SAMPLE_ENCODING_PCM16LE, sample_rate: int = 16000) -> pb.AudioChunk:
    """Check an AudioChunk: PCM16LE samples (even, non-zero length, ≤ ``max_samples``), or with ``encoding`` OPUS
    one mono Opus packet of 2.5-120 ms (its TOC parsed by libopus) of ≤ ``max_samples`` at ``sample_rate``."""
    if encoding == pb.SAMPLE_ENCODING_OPUS:
        from mouthpiece.wire.opus import packet_samples

        n = packet_samples(msg.samples, sample_rate, sequence=msg.sequence)
        if n > max_samples:
            raise WireError(ErrorCode.MESSAGE_TOO_LARGE,
                            f"AudioChunk {msg.sequence} decodes to {n} samples; at most {max_samples}")
        return msg
    n = len(msg.samples)
    if n == 0:
        raise WireError(ErrorCode.BAD_MESSAGE, f"AudioChunk {msg.sequence} has no samples")
    if n % 2:
        raise WireError(ErrorCode.BAD_MESSAGE,
                        f"AudioChunk {msg.sequence} has {n} bytes; PCM16 needs an even byte count")
    if n // 2 > max_samples:
        raise WireError(ErrorCode.MESSAGE_TOO_LARGE,
                        f"AudioChunk {msg.sequence} has {n // 2} samples; at most {max_samples}")
    return msg


def validate_join(msg: pb.Join) -> pb.Join:
    if not _ROOM_RE.fullmatch(msg.room):
        raise WireError(ErrorCode.BAD_MESSAGE,
                        f"Join.room {msg.room[:80]!r} must be 1-64 characters of A-Z a-z 0-9 _ -")
    name = msg.display_name
    if not name.strip() or len(name) > 64 or any(not ch.isprintable() for ch in name):
        raise WireError(ErrorCode.BAD_MESSAGE,
                        f"Join.display_name {name[:80]!r} must be 1-64 printable characters")
    if msg.role not in (pb.ROLE_STUDENT, pb.ROLE_TEACHER):
        raise WireError(ErrorCode.BAD_MESSAGE,
                        f"Join.role {msg.role} must be ROLE_STUDENT (1) or ROLE_TEACHER (2)")
    return msg


def expect_sequence(expected: int, chunk: pb.AudioChunk) -> int:
    """Check ``chunk.sequence == expected``; returns the next expected sequence number."""
    if chunk.sequence != expected:
        raise WireError(ErrorCode.OUT_OF_ORDER,
                        f"AudioChunk.sequence {chunk.sequence} received, expected {expected}")
    return expected + 1


def sequence_gap(expected: int, chunk: pb.AudioChunk) -> int:
    """Opus streams: how many chunks were skipped before ``chunk`` (they are concealed); a chunk from the past
    (a repeat or a reordering) is OUT_OF_ORDER."""
    if chunk.sequence < expected:
        raise WireError(ErrorCode.OUT_OF_ORDER,
                        f"AudioChunk.sequence {chunk.sequence} received, expected {expected} or later")
    return chunk.sequence - expected


def decode_client_message(data: bytes | bytearray | memoryview | str, *,
                          max_audio_samples: int = MAX_AUDIO_CHUNK_SAMPLES,
                          encoding: int = pb.SAMPLE_ENCODING_PCM16LE, sample_rate: int = 16000) -> pb.ClientMessage:
    """Bytes of one WebSocket frame → a validated ClientMessage, or WireError. ``encoding``/``sample_rate``: what
    the connection's Hello chose (AudioChunks are checked as PCM16LE or as Opus packets at that rate)."""
    msg = _parse(pb.ClientMessage, data, "ClientMessage")
    case = msg.WhichOneof("message")
    if case == "hello":
        validate_hello(msg.hello)
    elif case == "audio":
        validate_audio_chunk(msg.audio, max_samples=max_audio_samples, encoding=encoding, sample_rate=sample_rate)
    elif case == "join":
        validate_join(msg.join)
    return msg


def decode_server_message(data: bytes | bytearray | memoryview | str) -> pb.ServerMessage:
    """Bytes of one WebSocket frame → a ServerMessage (structural checks; FAP values need the FapStream)."""
    msg = _parse(pb.ServerMessage, data, "ServerMessage")
    case = msg.WhichOneof("message")
    if case == "ready":
        FapFormat.from_pb(msg.ready.faps)
    elif case == "faps" and msg.faps.n_frames > MAX_FAP_FRAMES_PER_MESSAGE:
        raise WireError(ErrorCode.MESSAGE_TOO_LARGE,
                        f"FapFrames.n_frames {msg.faps.n_frames} exceeds {MAX_FAP_FRAMES_PER_MESSAGE}")
    return msg


# ───────────────────────────── builders ─────────────────────────────


def hello(*, model_id: str = "", sample_rate: int = 16000, fap_rate: float = 0.0,
          encoding: int = pb.SAMPLE_ENCODING_PCM16LE, protocol_version: int = PROTOCOL_VERSION,
          fap_batch_ms: float | None = None) -> pb.ClientMessage:
    """A Hello; ``fap_batch_ms`` None leaves the field unset (the server's default batching)."""
    msg = pb.Hello(protocol_version=protocol_version, model_id=model_id, sample_rate=sample_rate,
                   encoding=encoding, fap_rate=fap_rate)
    if fap_batch_ms is not None:
        msg.fap_batch_ms = fap_batch_ms
    return pb.ClientMessage(hello=msg)


def audio_chunk(sequence: int, samples: np.ndarray | bytes) -> pb.ClientMessage:
    data = samples if isinstance(samples, bytes) else pack_pcm16(samples)
    return pb.ClientMessage(audio=pb.AudioChunk(sequence=sequence, samples=data))


def end() -> pb.ClientMessage:
    return pb.ClientMessage(end=pb.End())


def error_message(code: ErrorCode | int, message: str) -> pb.ServerMessage:
    return pb.ServerMessage(error=pb.Error(code=int(code), message=message))
