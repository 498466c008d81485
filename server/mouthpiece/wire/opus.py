"""Opus on the wire: the server's streaming decoder (before synthesis) and a PyAV encoder for Python clients.

``Hello.encoding = SAMPLE_ENCODING_OPUS``: every ``AudioChunk.samples`` is one Opus packet (RFC 6716, mono,
2.5-120 ms; browsers send 20 ms with in-band FEC). The server decodes each packet at the model's rate into the
same int16 samples a PCM16 client would have sent, so synthesis, the FAP time base and
``ParticipantAudio.first_sample`` are counted in decoded samples; the packet itself is relayed to a room untouched.

Decoding: :class:`OpusStreamDecoder`, one per stream, holding one libopus decoder state; no process or thread
per chunk (one C call, ~20-40 us per 20 ms packet). A forward gap in ``AudioChunk.sequence`` (chunks the
client lost or dropped) is concealed rather than breaking the time base: the missing packets are replaced by
libopus' own loss concealment (PLC), and the last of them by the in-band FEC copy carried in the packet that
follows when it has one (LBRR). A packet libopus cannot parse or decode is ``BAD_MESSAGE`` naming the chunk.

The library is the libopus that PyAV ships (``av.libs/libopus-*.so``; the system ``libopus.so.0`` if PyAV's
is not found), called directly through ctypes: PyAV's decoder API (FFmpeg's libopus wrapper) always decodes
with ``decode_fec = 0`` and treats an empty packet as end of stream, so it can express neither FEC nor PLC.
``tests/test_opus.py`` checks that both decode the same packets to the same samples.

Encoding (Python side: tests, benchmarks, command-line clients): :func:`encode_opus` with PyAV's libopus
encoder (20 ms frames; ``application`` voip with FEC, or lowdelay = CELT only, see ``APPLICATIONS``).
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import glob
import os
from fractions import Fraction

import numpy as np

from mouthpiece.errors import AudioError
from mouthpiece.wire.codec import ErrorCode, WireError

OPUS_SAMPLE_RATES = (8000, 12000, 16000, 24000, 48000)
"""Rates libopus decodes to (and encodes from)."""
MAX_PACKET_MS = 120
MAX_PACKET_BYTES = 1275 * 3
"""Longest packet accepted: three maximal 20 ms frames (RFC 6716 allows more in theory; no encoder emits it)."""
DIGITAL_SILENCE_PEAK = 4
"""A packet that decodes to no sample above this (|x| <= 4 of 32768, -78 dBFS) was digital silence at the sender:
CELT reconstructs it as +-1-3 LSB of noise, which the face model's running normalisation and look-ahead turn into
sub-FAPU drift that crosses quantisation steps (a visibly twitching mouth in silence). Such packets are passed on
as exact zeros, as a PCM16 client's silence is; any real microphone's noise floor is far above it."""
MAX_CONCEAL_MS = 1000
"""A sequence gap longer than this is a broken client, not packet loss: OUT_OF_ORDER."""

_OK = 0
_GET_LAST_PACKET_DURATION = 4039
_RESET_STATE = 4028
_ERRORS = {-1: "bad argument", -2: "buffer too small", -3: "internal error", -4: "corrupted or invalid packet",
           -5: "unimplemented request", -6: "invalid state", -7: "memory allocation failed"}


class OpusUnavailable(RuntimeError):
    """No libopus could be loaded (neither PyAV's nor the system's)."""


@functools.cache
def libopus() -> ctypes.CDLL:
    """The libopus shared library PyAV ships (else the system's), with the prototypes used here."""
    candidates = []
    try:
        import av

        libs = os.path.join(os.path.dirname(os.path.dirname(av.__file__)), "av.libs")
        candidates += sorted(glob.glob(os.path.join(libs, "libopus-*.so*")))
    except ImportError:  # pragma: no cover - av is a dependency
        pass
    system = ctypes.util.find_library("opus")
    if system:
        candidates.append(system)
    for path in candidates:
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        vp, i32, u8p = ctypes.c_void_p, ctypes.c_int32, ctypes.c_char_p
        lib.opus_decoder_create.argtypes = [i32, ctypes.c_int, ctypes.POINTER(ctypes.c_int)]
        lib.opus_decoder_create.restype = vp
        lib.opus_decoder_destroy.argtypes = [vp]
        lib.opus_decoder_destroy.restype = None
        lib.opus_decode.argtypes = [vp, u8p, i32, ctypes.POINTER(ctypes.c_int16), ctypes.c_int, ctypes.c_int]
        lib.opus_decode.restype = ctypes.c_int
        lib.opus_packet_get_nb_samples.argtypes = [u8p, i32, i32]
        lib.opus_packet_get_nb_samples.restype = ctypes.c_int
        lib.opus_packet_get_nb_channels.argtypes = [u8p]
        lib.opus_packet_get_nb_channels.restype = ctypes.c_int
        lib.opus_get_version_string.restype = ctypes.c_char_p
        lib.opus_packet_parse.argtypes = [u8p, i32, ctypes.POINTER(ctypes.c_ubyte), vp,
                                          ctypes.POINTER(ctypes.c_int16), ctypes.POINTER(ctypes.c_int)]
        lib.opus_packet_parse.restype = ctypes.c_int
        if hasattr(lib, "opus_packet_has_lbrr"):
            lib.opus_packet_has_lbrr.argtypes = [u8p, i32]
            lib.opus_packet_has_lbrr.restype = ctypes.c_int
        return lib
    raise OpusUnavailable(f"libopus not found (tried {candidates or 'nothing'}); PyAV's wheel ships it")


def version() -> str:
    return libopus().opus_get_version_string().decode()


def packet_samples(packet: bytes, sample_rate: int, *, sequence: int | None = None) -> int:
    """Samples (at ``sample_rate``) one mono Opus packet decodes to; BAD_MESSAGE if it is not one."""
    where = "Opus packet" if sequence is None else f"AudioChunk {sequence}"
    if not packet:
        raise WireError(ErrorCode.BAD_MESSAGE, f"{where} is empty; an Opus chunk holds one packet (>= 1 byte)")
    if len(packet) > MAX_PACKET_BYTES:
        raise WireError(ErrorCode.MESSAGE_TOO_LARGE,
                        f"{where} is {len(packet)} bytes; an Opus packet has at most {MAX_PACKET_BYTES}")
    lib = libopus()
    toc, sizes = ctypes.c_ubyte(0), (ctypes.c_int16 * 48)()
    n = lib.opus_packet_parse(packet, len(packet), ctypes.byref(toc), None, sizes, None)  # the frame layout
    if n >= 0:
        n = lib.opus_packet_get_nb_samples(packet, len(packet), sample_rate)
    if n <= 0:
        why = "it holds no frames" if n == 0 else f"libopus says {_ERRORS.get(n, n)}"
        raise WireError(ErrorCode.BAD_MESSAGE, f"{where} ({len(packet)} bytes starting {packet[:4].hex()}) is not "
                                               f"an Opus packet: {why}")
    if n * 1000 > MAX_PACKET_MS * sample_rate:
        raise WireError(ErrorCode.BAD_MESSAGE,
                        f"{where} holds {n} samples at {sample_rate} Hz; an Opus packet holds 2.5-120 ms")
    if lib.opus_packet_get_nb_channels(packet) != 1:
        raise WireError(ErrorCode.BAD_MESSAGE, f"{where} is a stereo Opus packet; the stream is mono")
    return n


class OpusStreamDecoder:
    """One mono Opus stream → int16 samples at ``sample_rate``, with loss concealment across sequence gaps.

    ``decode(packet, lost=0)``: the samples of ``packet``, preceded by ``lost`` concealed packets (each as long
    as the last good one) when the caller saw a gap of ``lost`` chunks before it. A packet that decodes to no
    sample above ``silence_peak`` comes out as exact zeros (``DIGITAL_SILENCE_PEAK``; 0 = libopus' output as is). Counters: ``packets``,
    ``concealed_packets``, ``fec_packets`` (of the concealed, recovered from FEC), ``samples``.
    """

    def __init__(self, sample_rate: int = 16000, *, silence_peak: int = DIGITAL_SILENCE_PEAK) -> None:
        if sample_rate not in OPUS_SAMPLE_RATES:
            raise AudioError(f"Opus decodes at {OPUS_SAMPLE_RATES} Hz, not {sample_rate}")
        self.sample_rate = int(sample_rate)
        self.silence_peak = int(silence_peak)
        self._lib = libopus()
        err = ctypes.c_int(0)
        self._dec = self._lib.opus_decoder_create(self.sample_rate, 1, ctypes.byref(err))
        if not self._dec or err.value != _OK:
            raise OpusUnavailable(f"opus_decoder_create failed: {_ERRORS.get(err.value, err.value)}")
        self._max = self.sample_rate * MAX_PACKET_MS // 1000
        self._buf = (ctypes.c_int16 * self._max)()
        self._last_samples = self.sample_rate // 50  # 20 ms until a packet says otherwise
        self.packets = 0
        self.concealed_packets = 0
        self.fec_packets = 0
        self.samples = 0
        self.last_concealed = 0  # samples of concealment at the start of the last decode's output

    def __del__(self) -> None:
        dec, self._dec = getattr(self, "_dec", None), None
        if dec:
            self._lib.opus_decoder_destroy(dec)

    def max_conceal_packets(self) -> int:
        return max(1, MAX_CONCEAL_MS * self.sample_rate // (1000 * self._last_samples))

    def _run(self, data: bytes | None, n: int, fec: int, where: str) -> np.ndarray:
        got = self._lib.opus_decode(self._dec, data, len(data) if data else 0, self._buf, n, fec)
        if got < 0:
            raise WireError(ErrorCode.BAD_MESSAGE, f"{where} cannot be decoded: libopus says {_ERRORS.get(got, got)}")
        return np.frombuffer(self._buf, dtype=np.int16, count=got).copy()

    def decode(self, packet: bytes, *, lost: int = 0, sequence: int | None = None) -> np.ndarray:
        where = "Opus packet" if sequence is None else f"AudioChunk {sequence}"
        n = packet_samples(packet, self.sample_rate, sequence=sequence)
        parts = []
        self.last_concealed = 0
        if lost:
            if lost < 0 or lost > self.max_conceal_packets():
                raise WireError(ErrorCode.OUT_OF_ORDER, f"{where}: a gap of {lost} Opus packets is more than "
                                                        f"{MAX_CONCEAL_MS} ms to conceal")
            for _ in range(lost - 1):
                parts.append(self._run(None, self._last_samples, 0, where))
            has_fec = bool(self._lib.opus_packet_has_lbrr(packet, len(packet))) \
                if hasattr(self._lib, "opus_packet_has_lbrr") else True
            if has_fec:  # the packet's in-band copy of the one before it (PLC where it has none)
                parts.append(self._run(packet, self._last_samples, 1, where))
                self.fec_packets += 1
            else:
                parts.append(self._run(None, self._last_samples, 0, where))
            self.concealed_packets += lost
            self.last_concealed = sum(len(x) for x in parts)
        decoded = self._run(packet, n, 0, where)
        if self.silence_peak and int(np.abs(decoded.astype(np.int32)).max()) <= self.silence_peak:
            decoded[:] = 0
        parts.append(decoded)
        self._last_samples = n
        self.packets += 1
        out = parts[0] if len(parts) == 1 else np.concatenate(parts)
        self.samples += len(out)
        return out


APPLICATIONS = ("voip", "audio", "lowdelay")
"""libopus applications: ``voip`` / ``audio`` code speech with SILK (or hybrid) and can carry in-band FEC;
``lowdelay`` is CELT only (band energies coded explicitly, no FEC, 2.5 ms look-ahead). The face model's MFCCs
follow CELT far better: r 0.98 against 0.76 for voip at 24 kbit/s (``benchmarks/opus_fidelity.py``)."""


def encode_opus(samples: np.ndarray, sample_rate: int = 16000, *, bitrate: int = 24000, frame_ms: int = 20,
                fec: bool = True, packet_loss_percent: int = 10, application: str = "voip",
                vbr: bool = False) -> list[bytes]:
    """Mono int16 (or float in [-1, 1]) samples → Opus packets with PyAV's libopus encoder (CBR unless ``vbr``:
    VBR overshoots the asked bitrate by ~5 % on speech, CBR holds it, which is what a bandwidth budget needs).

    ``fec`` asks for in-band FEC (SILK's LBRR: ``voip``/``audio`` only). The last partial frame is padded by the
    encoder; the decoded stream starts with the encoder's look-ahead (``encoder_delay_samples``) of near-silence.
    """
    if application not in APPLICATIONS:
        raise AudioError(f"Opus application {application!r} is not one of {APPLICATIONS}")
    import av

    x = np.asarray(samples)
    if x.ndim != 1 or not len(x):
        raise AudioError(f"Opus input must be non-empty mono samples, got shape {x.shape}")
    if np.issubdtype(x.dtype, np.floating):
        x = np.clip(np.rint(x.astype(np.float64) * 32768.0), -32768, 32767)
    x = x.astype(np.int16)
    ctx = av.CodecContext.create("libopus", "w")
    ctx.sample_rate, ctx.layout, ctx.format, ctx.bit_rate = sample_rate, "mono", "s16", int(bitrate)
    ctx.time_base = Fraction(1, sample_rate)
    ctx.options = {"application": application, "frame_duration": str(frame_ms), "vbr": "on" if vbr else "off",
                   "fec": "1" if fec else "0", "packet_loss": str(packet_loss_percent if fec else 0)}
    ctx.open()
    step = sample_rate * frame_ms // 1000
    packets: list[bytes] = []
    for start in range(0, len(x), step):
        block = x[start:start + step]
        if len(block) < step:
            block = np.concatenate([block, np.zeros(step - len(block), np.int16)])
        frame = av.AudioFrame.from_ndarray(block[None, :], format="s16", layout="mono")
        frame.sample_rate, frame.pts = sample_rate, start
        packets += [bytes(p) for p in ctx.encode(frame)]
    packets += [bytes(p) for p in ctx.encode(None)]
    return packets


def encoder_delay_samples(sample_rate: int = 16000, application: str = "voip") -> int:
    """libopus' look-ahead: decoded sample ``t + delay`` is input sample ``t`` (Fs/400, + Fs/250 of delay
    compensation except for ``lowdelay``): 6.5 ms, or 2.5 ms for ``lowdelay``."""
    return sample_rate // 400 + (0 if application == "lowdelay" else sample_rate // 250)
