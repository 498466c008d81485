"""Golden vectors in proto/vectors: each decodes to its recorded meaning and re-encodes byte-identically;
each invalid vector raises its recorded error; the checked-in files are what make_vectors.py writes."""

from __future__ import annotations

import base64
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from google.protobuf import json_format

from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb

VECTORS = Path(__file__).resolve().parents[1] / "proto" / "vectors"
DOC = json.loads((VECTORS / "vectors.json").read_text(encoding="utf-8"))
ENVELOPES = {"ClientMessage": pb.ClientMessage, "ServerMessage": pb.ServerMessage}
DECODERS = {"ClientMessage": codec.decode_client_message, "ServerMessage": codec.decode_server_message}


def _frames(msg: pb.ClientMessage | pb.ServerMessage) -> pb.FapFrames:
    return msg.faps if msg.WhichOneof("message") == "faps" else msg.participant_faps.faps


def _decode(vec: dict, data: bytes):
    """Decode as the server does: a ClientMessage's AudioChunk as the connection's encoding (Opus vectors say so)."""
    if vec["envelope"] == "ClientMessage" and ("opus" in vec or "audio" in vec):
        audio = vec.get("audio", {"encoding": "SAMPLE_ENCODING_OPUS", "sample_rate": 16000})
        return codec.decode_client_message(data, encoding=pb.SampleEncoding.Value(audio["encoding"]),
                                           sample_rate=audio["sample_rate"])
    return DECODERS[vec["envelope"]](data)


@pytest.mark.parametrize("vec", DOC["vectors"], ids=lambda v: v["name"])
def test_vector_decodes_to_its_meaning_and_reencodes(vec: dict) -> None:
    data = (VECTORS / vec["file"]).read_bytes()
    assert len(data) == vec["size"]
    msg = _decode(vec, data)
    assert msg.WhichOneof("message") == vec["case"]
    assert json_format.MessageToDict(msg) == vec["json"]
    assert codec.encode_message(msg) == data
    # The meaning alone (JSON) rebuilds the same bytes: what a TypeScript encoder must reproduce.
    rebuilt = json_format.ParseDict(vec["json"], ENVELOPES[vec["envelope"]]())
    assert codec.encode_message(rebuilt) == data
    if "pcm16" in vec:
        chunk = msg.audio if vec["case"] == "audio" else msg.participant_audio.audio
        assert codec.unpack_pcm16(chunk.samples).tolist() == vec["pcm16"]
        assert codec.pack_pcm16(np.array(vec["pcm16"], dtype=np.int16)) == chunk.samples
    if "opus" in vec:
        from mouthpiece.wire import opus

        chunk = msg.audio if vec["case"] == "audio" else msg.participant_audio.audio
        meaning, packet = vec["opus"], chunk.samples
        assert packet[0] == meaning["toc"]
        assert opus.packet_samples(packet, 48000) == meaning["samples_48k"]
        assert opus.packet_samples(packet, 16000) == meaning["samples_16k"]
        assert bool(opus.libopus().opus_packet_has_lbrr(packet, len(packet))) == meaning["lbrr"]
        decoded = opus.OpusStreamDecoder(16000).decode(packet)
        assert len(decoded) == meaning["samples_16k"] and np.abs(decoded).max() > 0
    if "faps" in vec:
        meaning = vec["faps"]
        fmt = codec.FapFormat.from_pb(json_format.ParseDict(meaning["stream"], pb.FapStream()))
        frames = _frames(msg)
        prev = None if meaning["previous"] is None else np.array(meaning["previous"])
        q = codec.decode_fap_frames(frames, fmt.n_faps, previous=prev)
        assert q.reshape(-1).tolist() == [x for row in meaning["quantised"] for x in row]
        values = codec.dequantise_faps(q, fmt.quant_steps, dtype=np.float64)
        assert values.reshape(-1).tolist() == [x for row in meaning["values"] for x in row]
        again = codec.encode_fap_frames(np.array(meaning["quantised"], dtype=np.int64).reshape(-1, fmt.n_faps),
                                        first_frame=frames.first_frame, previous=prev)
        assert again.SerializeToString(deterministic=True) == frames.SerializeToString(deterministic=True)
        assert bool(frames.keyframe) == (prev is None and frames.n_frames > 0)


@pytest.mark.parametrize("vec", DOC["invalid"], ids=lambda v: v["name"])
def test_invalid_vector_raises_its_error(vec: dict) -> None:
    data = (VECTORS / vec["file"]).read_bytes()
    with pytest.raises(codec.WireError) as info:
        msg = _decode(vec, data)
        if "faps" in vec:
            fmt = codec.FapFormat.from_pb(json_format.ParseDict(vec["faps"]["stream"], pb.FapStream()))
            prev = vec["faps"]["previous"]
            codec.decode_fap_frames(_frames(msg), fmt.n_faps, previous=None if prev is None else np.array(prev))
    assert info.value.code.name == vec["error"], info.value.message


def test_vectors_cover_every_envelope_case() -> None:
    cases = {(v["envelope"], v["case"]) for v in DOC["vectors"]}
    for name, cls in ENVELOPES.items():
        for field in cls.DESCRIPTOR.oneofs_by_name["message"].fields:
            assert (name, field.name) in cases, f"no vector for {name}.{field.name}"


def test_checked_in_vectors_are_what_the_generator_writes(tmp_path: Path) -> None:
    subprocess.run([sys.executable, str(VECTORS / "make_vectors.py"), str(tmp_path)], check=True, timeout=60)
    fresh = sorted(p.name for p in tmp_path.iterdir())
    assert fresh == sorted(p.name for p in VECTORS.iterdir() if p.suffix in (".bin", ".json"))
    for name in fresh:
        assert (tmp_path / name).read_bytes() == (VECTORS / name).read_bytes(), (
            f"proto/vectors/{name} is stale: run .venv/bin/python proto/vectors/make_vectors.py")


def test_audio_vector_payload_is_base64_of_the_pcm() -> None:
    vec = next(v for v in DOC["vectors"] if v["name"] == "client_audio_max_length")
    raw = base64.b64decode(vec["json"]["audio"]["samples"])
    assert len(raw) == 2 * codec.MAX_AUDIO_CHUNK_SAMPLES
    assert np.frombuffer(raw, "<i2")[:4].tolist() == [-32768, 32767, 0, -1]
