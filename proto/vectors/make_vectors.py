"""Write the golden wire vectors: proto/vectors/*.bin and their meaning in proto/vectors/vectors.json.

    .venv/bin/python proto/vectors/make_vectors.py            # rewrite proto/vectors/
    .venv/bin/python proto/vectors/make_vectors.py OUT_DIR    # write elsewhere (drift test)

Deterministic: the same code writes the same bytes. Every valid vector's entry holds
  name, file, envelope ("ClientMessage" | "ServerMessage"), case (the oneof case),
  json      — the envelope in canonical proto3 JSON (protobuf's MessageToDict / protobuf-es toJson:
              lowerCamelCase names, defaults omitted, enums by name, bytes base64, 64-bit ints as strings),
and, where it applies,
  faps      — {stream: FapStream JSON, previous: last quantised frame before this message or null,
               quantised: [[q per FAP] per frame], values: [[FAPU per FAP] per frame]} for FapFrames,
  pcm16     — [int16 samples] for AudioChunk payloads.
Invalid vectors ("invalid" list) hold name, file, envelope, the ErrorCode name a decoder must raise, and,
for FAP payload errors, the stream and previous frame to decode with.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import numpy as np
from google.protobuf import json_format

from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb

HERE = Path(__file__).resolve().parent


def _json(msg) -> dict:
    return json_format.MessageToDict(msg)


def _stream_json(fmt: codec.FapFormat) -> dict:
    return _json(fmt.to_pb())


def build() -> tuple[list[tuple[str, bytes, dict]], list[tuple[str, bytes, dict]]]:
    valid: list[tuple[str, bytes, dict]] = []
    invalid: list[tuple[str, bytes, dict]] = []

    def add(name: str, env, **extra) -> None:
        data = codec.encode_message(env)
        meta = {"envelope": type(env).__name__, "case": env.WhichOneof("message"), "json": _json(env)}
        meta.update(extra)
        valid.append((name, data, meta))

    def bad(name: str, envelope: str, data: bytes, error: codec.ErrorCode, reason: str, **extra) -> None:
        invalid.append((name, data, {"envelope": envelope, "error": error.name, "reason": reason, **extra}))

    # ── client → server ──
    add("client_hello", codec.hello(sample_rate=16000, fap_rate=25.0))
    add("client_hello_model_defaults", codec.hello(model_id="speaker-anna_v2", sample_rate=0, fap_rate=0.0))
    add("client_hello_batched", codec.hello(sample_rate=16000, fap_rate=25.0, fap_batch_ms=200.0))
    add("client_hello_unbatched", codec.hello(sample_rate=16000, fap_rate=25.0, fap_batch_ms=0.0))
    t = np.arange(160)
    tone = np.rint(8000 * np.sin(2 * np.pi * 440 * t / 16000)).astype(np.int16)
    add("client_audio_first", codec.audio_chunk(0, tone), pcm16=tone.tolist())
    n = codec.MAX_AUDIO_CHUNK_SAMPLES
    ramp = ((np.arange(n, dtype=np.int64) * 4099) % 65536 - 32768).astype(np.int16)
    ramp[:4] = [-32768, 32767, 0, -1]
    add("client_audio_max_length", codec.audio_chunk(123456, ramp), pcm16=ramp.tolist())
    add("client_end", codec.end())
    add("client_join_teacher", pb.ClientMessage(join=pb.Join(room="physics-101", display_name="Dr. Zoë Müller",
                                                             role=pb.ROLE_TEACHER)))
    add("client_join_student", pb.ClientMessage(join=pb.Join(room="physics-101", display_name="李明",
                                                             role=pb.ROLE_STUDENT)))
    add("client_leave", pb.ClientMessage(leave=pb.Leave()))
    add("client_mute_on", pb.ClientMessage(mute=pb.Mute(muted=True)))
    add("client_mute_off", pb.ClientMessage(mute=pb.Mute(muted=False)))

    # ── server → client ──
    fmt25 = codec.default_fap_format(keyframe_interval=25)
    ready = pb.Ready(protocol_version=codec.PROTOCOL_VERSION, model_id="default",
                     model_name="Default speaker-independent (16 states, paper preset)", sample_rate=16000,
                     encoding=pb.SAMPLE_ENCODING_PCM16LE, feature_rate=100.0,
                     algorithmic_latency_samples=1600, faps=fmt25.to_pb(),
                     max_audio_chunk_samples=codec.MAX_AUDIO_CHUNK_SAMPLES)
    add("server_ready", pb.ServerMessage(ready=ready))
    batched = pb.Ready()
    batched.CopyFrom(ready)
    batched.fap_batch_ms = 200.0
    add("server_ready_batched", pb.ServerMessage(ready=batched))

    def add_faps(name: str, fmt: codec.FapFormat, q: np.ndarray, first: int, previous: np.ndarray | None,
                 wrap=None) -> pb.FapFrames:
        q = np.asarray(q, dtype=np.int64).reshape(-1, fmt.n_faps)
        frames = codec.encode_fap_frames(q, first_frame=first, previous=previous)
        env = wrap(frames) if wrap else pb.ServerMessage(faps=frames)
        add(name, env, faps={"stream": _stream_json(fmt),
                             "previous": None if previous is None else [int(x) for x in previous],
                             "quantised": q.tolist(),
                             "values": codec.dequantise_faps(q, fmt.quant_steps, dtype=np.float64).tolist()})
        return frames

    # A smooth lip opening-closing at 25 fps: FAP 51 (upper lip down), 52 (lower lip up), 59/60 (corners up).
    k = np.arange(10)
    vals = np.stack([-40 * np.sin(np.pi * k / 9), -220 * np.sin(np.pi * k / 9),
                     30 * np.cos(np.pi * k / 9), 28 * np.cos(np.pi * k / 9)], axis=1)
    q = codec.quantise_faps(vals, fmt25.quant_steps)
    add_faps("server_faps_keyframe", fmt25, q[:5], 0, None)
    add_faps("server_faps_delta", fmt25, q[5:], 5, q[4])
    add_faps("server_faps_empty", fmt25, np.zeros((0, 4)), 10, None)
    add_faps("server_faps_single_keyframe", fmt25, q[:1], 250, None)
    big = np.array([[1000, -1000, 0, 5], [-3000, 2000, -(1 << 29), 5], [-(1 << 30) + 1, (1 << 30) - 1, 0, 4]])
    add_faps("server_faps_large_negative_deltas", fmt25, big, 11, np.array([1000, 1000, 1000, 1000]))
    add_faps("server_faps_extreme_keyframe", fmt25,
             np.array([[codec.MAX_QUANTISED, -codec.MAX_QUANTISED, 0, -1]]), 1 << 33, None)
    fmt100 = codec.default_fap_format(frame_period_samples=160, keyframe_interval=100)
    k = np.arange(20)
    v100 = np.stack([-30 * np.sin(np.pi * k / 19), -180 * np.sin(np.pi * k / 19) + 3 * (-1) ** k,
                     10 + 0 * k, -6 * np.sin(np.pi * k / 19)], axis=1)
    add_faps("server_faps_100fps_keyframe", fmt100, codec.quantise_faps(v100, fmt100.quant_steps), 4000, None)
    rich = codec.default_fap_format((3, 51, 52, 53, 54, 59, 60), keyframe_interval=0)
    add_faps("server_faps_seven_faps", rich, np.array([[10, -3, -50, 2, 2, 7, 7], [12, -4, -54, 2, 3, 7, 6]]),
             77, None)

    add("server_error_bad_message", codec.error_message(
        codec.ErrorCode.BAD_MESSAGE, "9 bytes starting 0aff01 are not a valid ClientMessage"))
    add("server_error_too_slow", codec.error_message(
        codec.ErrorCode.TOO_SLOW, "client read no frames for 5.0 s; 64 messages queued (limit 64)"))
    add("server_end", pb.ServerMessage(end=pb.End()))

    teacher = pb.Participant(id=1, display_name="Dr. Zoë Müller", role=pb.ROLE_TEACHER, speaking=True,
                             model_id="default", audio_sample_rate=16000,
                             audio_encoding=pb.SAMPLE_ENCODING_PCM16LE, faps=fmt25.to_pb())
    student = pb.Participant(id=7, display_name="李明", role=pb.ROLE_STUDENT, muted=True, model_id="li-ming",
                             audio_sample_rate=16000, audio_encoding=pb.SAMPLE_ENCODING_PCM16LE,
                             faps=rich.to_pb())
    add("server_room_state", pb.ServerMessage(room_state=pb.RoomState(room="physics-101", participant_id=8,
                                                                      participants=[teacher, student])))
    add("server_room_state_empty", pb.ServerMessage(room_state=pb.RoomState(room="solo", participant_id=1)))
    add("server_presence_joined", pb.ServerMessage(presence=pb.Presence(event=pb.Presence.EVENT_JOINED,
                                                                        participant=student)))
    upd = pb.Participant()
    upd.CopyFrom(teacher)
    upd.speaking, upd.muted = False, True
    add("server_presence_updated", pb.ServerMessage(presence=pb.Presence(event=pb.Presence.EVENT_UPDATED,
                                                                         participant=upd)))
    add("server_presence_left", pb.ServerMessage(presence=pb.Presence(event=pb.Presence.EVENT_LEFT,
                                                                      participant=pb.Participant(id=7))))
    add("server_participant_audio", pb.ServerMessage(participant_audio=pb.ParticipantAudio(
        participant=1, audio=pb.AudioChunk(sequence=42, samples=codec.pack_pcm16(tone)))), pcm16=tone.tolist())
    add_faps("server_participant_faps_keyframe", fmt25, q[:4], 500, None,
             wrap=lambda f: pb.ServerMessage(participant_faps=pb.ParticipantFaps(participant=1, faps=f)))
    add_faps("server_participant_faps_delta", fmt25, q[4:7], 504, q[3],
             wrap=lambda f: pb.ServerMessage(participant_faps=pb.ParticipantFaps(participant=1, faps=f)))
    # ParticipantAudio.first_sample (tag 3) and Participant.algorithmic_latency_samples (tag 16), added
    # compatibly: the vectors above stay byte-identical, these carry the new fields.
    add("server_participant_audio_first_sample", pb.ServerMessage(participant_audio=pb.ParticipantAudio(
        participant=1, audio=pb.AudioChunk(sequence=43, samples=codec.pack_pcm16(tone)),
        first_sample=(1 << 33) + 6880)), pcm16=tone.tolist())
    add("server_participant_audio_after_mute", pb.ServerMessage(participant_audio=pb.ParticipantAudio(
        participant=7, audio=pb.AudioChunk(sequence=900, samples=codec.pack_pcm16(tone)), first_sample=160)),
        pcm16=tone.tolist())
    lat_teacher = pb.Participant()
    lat_teacher.CopyFrom(teacher)
    lat_teacher.algorithmic_latency_samples = 1600
    lat_student = pb.Participant()
    lat_student.CopyFrom(student)
    lat_student.algorithmic_latency_samples = 2720
    add("server_room_state_latency", pb.ServerMessage(room_state=pb.RoomState(
        room="physics-101", participant_id=8, participants=[lat_teacher, lat_student])))
    add("server_presence_joined_latency", pb.ServerMessage(presence=pb.Presence(
        event=pb.Presence.EVENT_JOINED, participant=lat_student)))

    # Opus (Hello.encoding = SAMPLE_ENCODING_OPUS, added compatibly): one packet per AudioChunk, relayed as is.
    # The packets are constants (libopus 1.6.1 through PyAV, voip, 24 / 16 kbit/s, FEC on, from a 180 Hz
    # harmonic tone): encoders are free to differ, so the vectors pin bytes, not an encoder. ``opus`` gives what
    # the packet says without decoding it (RFC 6716 §3.1 TOC: samples at 48 and 16 kHz, frames; LBRR = FEC present).
    add("client_hello_opus", codec.hello(sample_rate=48000, fap_rate=25.0, encoding=pb.SAMPLE_ENCODING_OPUS,
                                         fap_batch_ms=200.0))
    for name, seq, hexdata in (("client_audio_opus_first", 0, OPUS_FIRST), ("client_audio_opus_fec", 1, OPUS_FEC),
                               ("client_audio_opus_60ms", 2, OPUS_60MS)):
        packet = bytes.fromhex(hexdata)
        add(name, codec.audio_chunk(seq, packet), opus=_opus_meta(packet))
    # code 3 (RFC 6716 §3.2.5) by hand: the two 20 ms packets above as one 40 ms packet, VBR, 3 bytes of padding
    first, fec = bytes.fromhex(OPUS_FIRST), bytes.fromhex(OPUS_FEC)
    assert first[0] == fec[0] and len(first) - 1 < 252
    code3 = bytes([first[0] | 3, 0x80 | 0x40 | 2, 3, len(first) - 1]) + first[1:] + fec[1:] + bytes(3)
    add("client_audio_opus_code3_vbr_padded", codec.audio_chunk(3, code3), opus=_opus_meta(code3))
    opus_ready = pb.Ready()
    opus_ready.CopyFrom(batched)
    opus_ready.encoding = pb.SAMPLE_ENCODING_OPUS
    add("server_ready_opus", pb.ServerMessage(ready=opus_ready))
    packet = bytes.fromhex(OPUS_FEC)
    add("server_participant_audio_opus", pb.ServerMessage(participant_audio=pb.ParticipantAudio(
        participant=1, audio=pb.AudioChunk(sequence=1, samples=packet), first_sample=320)), opus=_opus_meta(packet))
    opus_teacher = pb.Participant()
    opus_teacher.CopyFrom(lat_teacher)
    opus_teacher.audio_encoding = pb.SAMPLE_ENCODING_OPUS
    opus_teacher.fap_batch_ms = 200.0  # Participant.fap_batch_ms (tag 17): the batching they receive
    add("server_room_state_opus", pb.ServerMessage(room_state=pb.RoomState(
        room="physics-101", participant_id=8, participants=[opus_teacher, lat_student])))

    # ── invalid: a decoder must raise the named error ──
    E = codec.ErrorCode
    rng = np.random.default_rng(5)
    bad("invalid_garbage", "ClientMessage", bytes(rng.integers(0, 256, 37, dtype=np.uint8)), E.BAD_MESSAGE,
        "random bytes")
    bad("invalid_truncated", "ClientMessage", codec.encode_message(codec.hello())[:-3], E.BAD_MESSAGE,
        "a Hello cut short")
    bad("invalid_empty_frame", "ClientMessage", b"", E.BAD_MESSAGE, "zero-length frame: no case set")
    bad("invalid_unknown_case", "ClientMessage", bytes([0x7A, 0x00]), E.BAD_MESSAGE,
        "envelope with only field 15 (not a known case)")
    bad("invalid_wrong_wire_type", "ClientMessage", bytes([0x08, 0x01]), E.BAD_MESSAGE,
        "field 1 (hello) sent as a varint")
    bad("invalid_hello_version", "ClientMessage", codec.encode_message(codec.hello(protocol_version=2)),
        E.PROTOCOL_VERSION, "Hello.protocol_version 2")
    bad("invalid_hello_no_version", "ClientMessage", codec.encode_message(codec.hello(protocol_version=0)),
        E.PROTOCOL_VERSION, "Hello.protocol_version missing")
    bad("invalid_hello_unknown_encoding", "ClientMessage", codec.encode_message(codec.hello(encoding=3)),
        E.UNSUPPORTED_ENCODING, "encoding 3 is not a SampleEncoding")
    bad("invalid_hello_no_encoding", "ClientMessage",
        codec.encode_message(codec.hello(encoding=pb.SAMPLE_ENCODING_UNSPECIFIED)), E.UNSUPPORTED_ENCODING,
        "encoding unspecified")
    bad("invalid_hello_sample_rate", "ClientMessage", codec.encode_message(codec.hello(sample_rate=1000)),
        E.UNSUPPORTED_SAMPLE_RATE, "1000 Hz")
    bad("invalid_hello_fap_rate", "ClientMessage", codec.encode_message(codec.hello(fap_rate=1000.0)),
        E.UNSUPPORTED_FAP_RATE, "1000 fps")
    bad("invalid_hello_fap_batch", "ClientMessage", codec.encode_message(codec.hello(fap_batch_ms=-40.0)),
        codec.ErrorCode.BAD_MESSAGE, "fap_batch_ms outside 0..1000")
    bad("invalid_audio_odd_bytes", "ClientMessage",
        codec.encode_message(pb.ClientMessage(audio=pb.AudioChunk(sequence=3, samples=b"\x01\x02\x03"))),
        E.BAD_MESSAGE, "3 bytes of PCM16")
    bad("invalid_audio_empty", "ClientMessage", codec.encode_message(pb.ClientMessage(audio=pb.AudioChunk())),
        E.BAD_MESSAGE, "no samples")
    bad("invalid_audio_too_long", "ClientMessage",
        codec.encode_message(pb.ClientMessage(audio=pb.AudioChunk(
            sequence=1, samples=bytes(2 * codec.MAX_AUDIO_CHUNK_SAMPLES + 2)))),
        E.MESSAGE_TOO_LARGE, "MAX_AUDIO_CHUNK_SAMPLES + 1 samples")
    over = pb.ClientMessage(audio=pb.AudioChunk(sequence=1, samples=bytes(codec.MAX_MESSAGE_BYTES))).SerializeToString()
    bad("invalid_oversize_frame", "ClientMessage", over, E.MESSAGE_TOO_LARGE, "frame above MAX_MESSAGE_BYTES")
    bad("invalid_join_room", "ClientMessage", codec.encode_message(pb.ClientMessage(join=pb.Join(
        room="../etc", display_name="x", role=pb.ROLE_STUDENT))), E.BAD_MESSAGE, "room name with / and .")
    bad("invalid_join_role", "ClientMessage", codec.encode_message(pb.ClientMessage(join=pb.Join(
        room="r", display_name="x"))), E.BAD_MESSAGE, "role unspecified")
    bad("invalid_server_empty", "ServerMessage", b"", E.BAD_MESSAGE, "zero-length frame")
    opus_enc = {"encoding": "SAMPLE_ENCODING_OPUS", "sample_rate": 16000}

    def bad_opus(name: str, packet: bytes, error: codec.ErrorCode, reason: str) -> None:
        data = codec.encode_message(pb.ClientMessage(audio=pb.AudioChunk(sequence=4, samples=packet)))
        bad(name, "ClientMessage", data, error, reason, audio=opus_enc)

    bad_opus("invalid_audio_opus_empty", b"", E.BAD_MESSAGE, "no packet")
    bad_opus("invalid_audio_opus_no_frames", b"\x4b\x00", E.BAD_MESSAGE, "TOC code 3 with a frame count of 0")
    bad_opus("invalid_audio_opus_over_120ms", bytes([0x4B, 0x07]) + b"\x00" * 70, E.BAD_MESSAGE,
             "TOC code 3: 7 frames x 20 ms = 140 ms > 120 ms")
    bad_opus("invalid_audio_opus_code1_odd", bytes([0x49]) + b"\x00" * 9, E.BAD_MESSAGE,
             "TOC code 1 (two equal frames) with an odd payload length")
    bad_opus("invalid_audio_opus_stereo", bytes([0x4C]) + b"\x00" * 40, E.BAD_MESSAGE, "TOC stereo bit set")

    good = codec.encode_fap_frames(q[:5], first_frame=0, previous=None)

    def bad_faps(name: str, frames: pb.FapFrames, reason: str, previous=None) -> None:
        data = pb.ServerMessage(faps=frames).SerializeToString()
        bad(name, "ServerMessage", data, E.BAD_MESSAGE, reason, faps={
            "stream": _stream_json(fmt25), "previous": previous})

    cut = pb.FapFrames()
    cut.CopyFrom(good)
    cut.residuals = good.residuals[:-2]
    bad_faps("invalid_faps_truncated_residuals", cut, "residual bit stream cut short")
    extra = pb.FapFrames()
    extra.CopyFrom(good)
    extra.residuals = good.residuals + b"\x00"
    bad_faps("invalid_faps_extra_byte", extra, "a whole zero byte after the last value")
    padded = next(f for f in (codec.encode_fap_frames(q[:m], first_frame=0, previous=None) for m in (5, 4, 3, 6))
                  if 8 * len(f.residuals) > _bits_used(f, 4))  # one whose bit stream ends in padding
    padbits = pb.FapFrames()
    padbits.CopyFrom(padded)
    padbits.residuals = padded.residuals[:-1] + bytes([padded.residuals[-1] | 1])
    bad_faps("invalid_faps_nonzero_padding", padbits, "padding bit set")
    wrong_key = pb.FapFrames()
    wrong_key.CopyFrom(good)
    del wrong_key.keyframe[-1]
    bad_faps("invalid_faps_keyframe_count", wrong_key, "keyframe with 3 values for 4 FAPs")
    bad_faps("invalid_faps_delta_without_previous",
             codec.encode_fap_frames(q[5:], first_frame=5, previous=q[4]),
             "delta message decoded without a previous frame (fresh decoder must skip, strict decode raises)")
    return valid, invalid


OPUS_FIRST = ("48825a910346def67e0ad89af5707ef6cdb1d7597e75fa3bca49c3853a1bf5ef1034090e4862d1d6e8b51c68bdbd52c08e65f"
              "d6e66e487b6accffcf258e91680")
OPUS_FEC = ("48c39b5a1cfaebe4be6674e397bd8571562ef54e6e43bf97deaac43daa3b2608d41776668c6af504434d44a0d3ad1c6d0d156afd"
            "498a9550e0b4e2dfb2a3d8665e8de4091f47935fc8ef771422c64e7c08665b84f1c31bc0")
OPUS_60MS = ("58e7ac565a19992b2d8101949711c41e0b2a3141ffc7fcc9e246cb1d4f2d3ac785c65d630ff914288dd3ad923d7d7d0d85557eef4"
             "23fd70640eae54f67e53de370a72f2ac2cc1239b04867cf122c220a7bea0864936c90008e02adefaec29056bee47bb6bc5c1570")


def _opus_meta(packet: bytes) -> dict:
    """What a receiver can read from an Opus packet without decoding it, and its samples decoded at 16 kHz."""
    from mouthpiece.wire import opus

    lib = opus.libopus()
    return {"toc": packet[0], "samples_48k": opus.packet_samples(packet, 48000),
            "samples_16k": opus.packet_samples(packet, 16000),
            "frames": packet[0] & 3 and (2 if packet[0] & 3 in (1, 2) else packet[1] & 0x3F) or 1,
            "lbrr": bool(lib.opus_packet_has_lbrr(packet, len(packet)))}


def _bits_used(frames: pb.FapFrames, n_faps: int) -> int:
    """Bits the residuals of ``frames`` actually use (to find the padding)."""
    n_values = frames.n_frames - (1 if frames.keyframe else 0)
    bits = format(int.from_bytes(frames.residuals, "big"), f"0{8 * len(frames.residuals)}b")
    pos = 0
    for _ in range(n_faps):
        k = int(bits[pos:pos + 5], 2)
        pos += 5
        for _ in range(n_values):
            pos = bits.index("1", pos) + 1 + k
    return pos


def write(out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    valid, invalid = build()
    doc = {
        "protocol_version": codec.PROTOCOL_VERSION,
        "schema": "proto/mouthpiece/v1/stream.proto",
        "generator": "proto/vectors/make_vectors.py",
        "limits": {"max_message_bytes": codec.MAX_MESSAGE_BYTES,
                   "max_audio_chunk_samples": codec.MAX_AUDIO_CHUNK_SAMPLES,
                   "max_fap_frames_per_message": codec.MAX_FAP_FRAMES_PER_MESSAGE,
                   "max_quantised": codec.MAX_QUANTISED},
        "vectors": [], "invalid": []}
    for key, items in (("vectors", valid), ("invalid", invalid)):
        for name, data, meta in items:
            (out / f"{name}.bin").write_bytes(data)
            doc[key].append({"name": name, "file": f"{name}.bin", "size": len(data), **meta})
    (out / "vectors.json").write_text(json.dumps(doc, indent=1, ensure_ascii=False) + "\n", encoding="utf-8")


if __name__ == "__main__":
    write(Path(sys.argv[1]) if len(sys.argv) > 1 else HERE)
