"""Protocol negotiation: the one place where a client's Hello becomes a StreamSession, its FAP format
and the Ready reply, for both sockets (/ws/synthesize and /ws/classroom/{room})."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from mouthpiece.errors import InputError
from mouthpiece.synth import StreamSession, SynthesisModel
from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb
from mouthpiece.wire.codec import ErrorCode, WireError


def choose_output_step(feature_rate: float, fap_rate: float) -> int:
    """Decimation step from the model's feature rate to the FAP rate a client asked for (0 = feature rate).

    The output rate must divide the feature rate (an exact decimation of the smoothed track), so the server
    picks the nearest such rate: step = round(feature_rate / fap_rate) >= 1.
    """
    if not math.isfinite(fap_rate) or fap_rate < 0 or fap_rate > feature_rate + 1e-9:
        raise WireError(ErrorCode.UNSUPPORTED_FAP_RATE,
                        f"Hello.fap_rate {fap_rate!r} is outside 0 (model default) .. {feature_rate:g} fps, "
                        f"the model's feature rate")
    if fap_rate == 0:
        return 1
    return max(1, int(math.floor(feature_rate / fap_rate + 0.5)))


def batch_frames(fap_batch_ms: float, fap_rate: float) -> int:
    """FAP frames per message for ``fap_batch_ms`` of frames at ``fap_rate`` fps (nearest whole number, >= 1)."""
    return max(1, int(math.floor(fap_batch_ms / 1000.0 * fap_rate + 0.5)))


@dataclass
class OpenedStream:
    session: Any
    """The stream: a StreamSession, or what ``open_stream``'s ``make_stream`` returned (e.g. a batch stream)."""
    fmt: codec.FapFormat
    ready: pb.Ready
    frames_per_message: int = 1
    """FAP frames the caller holds for one FapFrames message (Ready.fap_batch_ms in frames)."""

    @property
    def sample_rate(self) -> int:
        return int(self.ready.sample_rate)

    @property
    def encoding(self) -> int:
        return int(self.ready.encoding)

    def audio_decoder(self) -> AudioDecoder:
        """This stream's AudioChunk payload → int16 samples at ``sample_rate`` (PCM16LE or Opus)."""
        return AudioDecoder(self.encoding, self.sample_rate)


class AudioDecoder:
    """One stream's AudioChunks → int16 samples at the model rate, with the sequence rules of its encoding.

    PCM16LE: sequence numbers without gaps (else OUT_OF_ORDER). Opus: a forward gap is concealed by the
    decoder (``wire.opus.OpusStreamDecoder``), a chunk from the past is OUT_OF_ORDER.
    """

    def __init__(self, encoding: int, sample_rate: int) -> None:
        self.encoding, self.sample_rate = int(encoding), int(sample_rate)
        self.expected_seq = 0
        self.concealed_samples = 0
        """Of the samples the last ``decode`` returned, how many lead in as concealment of lost chunks."""
        self.opus = None
        if self.encoding == pb.SAMPLE_ENCODING_OPUS:
            from mouthpiece.wire.opus import OpusStreamDecoder

            self.opus = OpusStreamDecoder(self.sample_rate)

    def skip(self, chunk: pb.AudioChunk) -> None:
        """A chunk that is not synthesised (rooms: sent while muted): the sequence rules only, no concealment
        of it later (Opus: the decoder resumes at the next decoded packet as after a loss)."""
        if self.opus is None:
            self.expected_seq = codec.expect_sequence(self.expected_seq, chunk)
        else:
            codec.sequence_gap(self.expected_seq, chunk)
            self.expected_seq = chunk.sequence + 1

    def decode(self, chunk: pb.AudioChunk) -> np.ndarray:
        if self.opus is None:
            self.expected_seq = codec.expect_sequence(self.expected_seq, chunk)
            return codec.unpack_pcm16(chunk.samples)
        lost = codec.sequence_gap(self.expected_seq, chunk)
        samples = self.opus.decode(chunk.samples, lost=lost, sequence=chunk.sequence)
        self.expected_seq = chunk.sequence + 1
        self.concealed_samples = self.opus.last_concealed
        return samples


def open_stream(model: SynthesisModel, hello: pb.Hello, *, model_id: str, model_name: str,
                max_audio_chunk_samples: int,
                make_stream: Callable[[SynthesisModel, float], Any] | None = None,
                fap_batch_ms: float = 0.0) -> OpenedStream:
    """Validate ``hello`` against ``model`` and build the session, FAP format and Ready message.

    ``fap_batch_ms``: the batching the caller applies when ``hello`` does not set ``Hello.fap_batch_ms``
    (0 = none); a caller that never batches (rooms) ignores ``frames_per_message``.

    ``make_stream(model, output_rate)`` builds the stream instead of ``StreamSession(model, input_rate=sr,
    output_rate=output_rate)``; whatever it returns must have ``latency_samples`` (Ready reports it).

    Raises WireError (UNSUPPORTED_SAMPLE_RATE, UNSUPPORTED_FAP_RATE, UNKNOWN_MODEL) with a message that
    names the value.
    """
    config = model.feature_config
    sr = int(config.sr)
    if hello.encoding == pb.SAMPLE_ENCODING_OPUS:
        # Opus packets decode at any of libopus' rates, whatever rate the client encoded from: the server decodes
        # at the model's rate (Ready.sample_rate, the FAP time base). Hello.sample_rate is the encoder's input rate.
        from mouthpiece.wire.opus import OPUS_SAMPLE_RATES

        if sr not in OPUS_SAMPLE_RATES:
            raise WireError(ErrorCode.UNSUPPORTED_ENCODING, f"model {model_id!r} runs at {sr} Hz, which Opus "
                                                            f"cannot decode to; send SAMPLE_ENCODING_PCM16LE")
        if hello.sample_rate not in (0, *OPUS_SAMPLE_RATES):
            raise WireError(ErrorCode.UNSUPPORTED_SAMPLE_RATE,
                            f"Hello.sample_rate {hello.sample_rate} Hz is not an Opus rate {OPUS_SAMPLE_RATES} "
                            f"(or 0)")
    elif hello.sample_rate not in (0, sr):
        raise WireError(ErrorCode.UNSUPPORTED_SAMPLE_RATE,
                        f"Hello.sample_rate {hello.sample_rate} Hz: model {model_id!r} runs at {sr} Hz; "
                        f"resample on the client (or send 0 to use the model's rate)")
    feature_rate = float(config.frame_rate)
    step = choose_output_step(feature_rate, hello.fap_rate)
    try:
        if make_stream is None:
            session = StreamSession(model, input_rate=sr, output_rate=feature_rate / step)
        else:
            session = make_stream(model, feature_rate / step)
        fmt = codec.default_fap_format(model.fap_ids, sample_rate=sr,
                                       frame_period_samples=int(config.hop_length) * step,
                                       keyframe_interval=max(1, int(round(feature_rate / step))))
    except InputError as exc:
        raise WireError(ErrorCode.UNSUPPORTED_FAP_RATE, f"Hello.fap_rate {hello.fap_rate!r}: {exc}") from None
    except ValueError as exc:
        raise WireError(ErrorCode.UNKNOWN_MODEL, f"model {model_id!r} cannot be streamed: {exc}") from None
    fap_rate = feature_rate / step
    frames = batch_frames(hello.fap_batch_ms if hello.HasField("fap_batch_ms") else fap_batch_ms, fap_rate)
    ready = pb.Ready(protocol_version=codec.PROTOCOL_VERSION, model_id=model_id, model_name=model_name,
                     sample_rate=sr, encoding=hello.encoding, feature_rate=feature_rate,
                     algorithmic_latency_samples=int(session.latency_samples), faps=fmt.to_pb(),
                     max_audio_chunk_samples=max_audio_chunk_samples,
                     fap_batch_ms=0.0 if frames == 1 else frames * 1000.0 / fap_rate)
    return OpenedStream(session, fmt, ready, frames)
