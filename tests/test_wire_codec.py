"""mouthpiece.wire.codec: FAP quantisation and residual coding, PCM16, envelope validation."""

from __future__ import annotations

import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from mouthpiece.errors import AudioError, InputError
from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb

E = codec.ErrorCode
FMT = codec.default_fap_format()


def _trajectory(rng: np.random.Generator, n: int) -> np.ndarray:
    t = np.arange(n) / 25.0
    base = np.stack([-40 * np.sin(2 * np.pi * 4 * t), -220 * np.abs(np.sin(2 * np.pi * 2.3 * t)),
                     30 * np.cos(2 * np.pi * 1.1 * t), 28 * np.cos(2 * np.pi * 1.3 * t)], axis=1)
    return base + rng.normal(0, 3, base.shape)


# ── quantisation ──

def test_quantisation_error_is_below_one_percent_of_each_range(rng) -> None:
    for fap in codec.FAP_TABLE:
        _, lo, hi, step = codec.FAP_TABLE[fap]
        v = rng.uniform(lo, hi, (5000, 1))
        err = np.abs(codec.dequantise_faps(codec.quantise_faps(v, [step]), [step], dtype=np.float64) - v)
        assert err.max() <= step / 2 + 1e-9
        assert err.max() < 0.01 * (hi - lo), f"FAP {fap}"


def test_quantise_rounds_half_up_and_names_bad_values() -> None:
    assert codec.quantise_faps(np.array([[2.0, -2.0, 1.9, -6.0]]), [4, 4, 4, 4]).tolist() == [[1, 0, 0, -1]]
    with pytest.raises(InputError, match=r"frame 1, FAP #2 is nan"):
        codec.quantise_faps(np.array([[0, 0, 0, 0], [0, 0, np.nan, 0]], float), FMT.quant_steps)
    with pytest.raises(InputError, match="got 3 FAPs per frame, expected 4"):
        codec.quantise_faps(np.zeros((2, 3)), FMT.quant_steps)
    with pytest.raises(InputError, match="beyond"):
        codec.quantise_faps(np.full((1, 4), 1e12), FMT.quant_steps)


def test_check_quant_steps_refuses_a_step_too_coarse_for_its_range() -> None:
    codec.check_quant_steps([20], [(-1024, 1024)])  # max error 10 < 20.48
    with pytest.raises(ValueError, match=r"FAP 51: step 41 FAPU gives max error 20.5 FAPU, not below 1%"):
        codec.check_quant_steps([41], [(-1024, 1024)], fap_ids=[51])
    with pytest.raises(ValueError, match="not a positive integer"):
        codec.check_quant_steps([0], [(0, 10)])
    table = dict(codec.FAP_TABLE)
    table[51] = ("MNS", -300.0, 300.0, 8)  # range 600: error 4 < 1 % (6): accepted
    codec.default_fap_format(table=table)
    table[51] = ("MNS", -200.0, 200.0, 8)  # range 400 → error 4 = 1 %: refused
    with pytest.raises(ValueError, match="FAP 51"):
        codec.default_fap_format(table=table)


# ── residual coding ──

@settings(max_examples=60, deadline=None)
@given(arrays(np.int64, st.tuples(st.integers(0, 12), st.integers(1, 5)),
              elements=st.integers(-(1 << 31) + 1, (1 << 31) - 1)))
def test_rice_roundtrip_any_sint32_deltas(d: np.ndarray) -> None:
    u = codec.zigzag_encode(d)
    assert u.max(initial=0) < 1 << 32
    data = codec.rice_encode(u)
    assert np.array_equal(codec.zigzag_decode(codec.rice_decode(data, d.shape[0], d.shape[1])), d)


def test_zigzag_matches_protobuf_sint32() -> None:
    assert codec.zigzag_encode(np.array([0, -1, 1, -2, 2, 2147483647, -2147483648])).tolist() == \
        [0, 1, 2, 3, 4, 4294967294, 4294967295]


def test_rice_picks_the_cheapest_parameter() -> None:
    # All zeros: k = 0, one bit per value; 5 header bits + 3 bits = 1 byte.
    assert codec.rice_encode(np.zeros((3, 1), np.uint64)) == bytes([0b00000111])
    # Values 4, 5: k = 1 and k = 2 both cost 8 bits → the smaller k wins:
    # "00001" + "00 1 0" + "00 1 1" = 13 bits, padded with 3 zero bits.
    assert codec.rice_encode(np.array([[4], [5]], np.uint64)) == bytes([0b00001001, 0b00011000])
    # Values 12, 13, 14: k = 3 (2 + 3 bits each) beats k = 2 (4 + 2) → "00011" + "01 100" "01 101" "01 110".
    assert codec.rice_encode(np.array([[12], [13], [14]], np.uint64)) == bytes(
        [0b00011011, 0b00011010, 0b11100000])


@settings(max_examples=200, deadline=None)
@given(arrays(np.uint64, st.tuples(st.integers(1, 30), st.integers(1, 4)),
              elements=st.one_of(st.integers(0, 40), st.integers(0, (1 << 32) - 1))))
def test_rice_length_is_the_brute_force_minimum(u: np.ndarray) -> None:
    """The encoder's k per channel (found by a convexity shortcut) costs exactly what the cheapest of all 32
    parameters costs: the coded length equals the brute-force optimum, bit for bit."""
    n = u.shape[0]
    best = 0
    for col in u.T.astype(object):
        best += 5 + min(sum(int(x) >> k for x in col) + (k + 1) * n for k in range(32))
    assert len(codec.rice_encode(u)) == (best + 7) // 8
    assert np.array_equal(codec.rice_decode(codec.rice_encode(u), n, u.shape[1]), u)
    for c in range(u.shape[1]):  # and the smallest such k (canonical): the 5-bit header of a 1-channel code
        col = [int(x) for x in u[:, c]]
        costs = [sum(x >> k for x in col) + (k + 1) * n for k in range(32)]
        assert codec.rice_encode(u[:, c:c + 1])[0] >> 3 == costs.index(min(costs))


def test_rice_decode_rejects_bad_streams() -> None:
    good = codec.rice_encode(np.array([[4], [5]], np.uint64))
    with pytest.raises(codec.WireError, match="ends inside value 0 of FAP #0"):
        codec.rice_decode(good[:1], 2, 1)
    with pytest.raises(codec.WireError, match="after the last value"):
        codec.rice_decode(good + b"\x00", 2, 1)
    with pytest.raises(codec.WireError, match="after the last value"):
        codec.rice_decode(bytes([good[0], good[1] | 1]), 2, 1)
    with pytest.raises(codec.WireError, match="codes no values"):
        codec.rice_decode(b"\x00", 0, 4)
    with pytest.raises(codec.WireError, match="exceeds 32 bits"):
        codec.rice_decode(bytes([0b11111001, 0, 0, 0, 0]), 1, 1)  # k = 31, quotient 2 → 2 << 31 = 2**32


def test_fap_frames_roundtrip_with_keyframe_and_deltas(rng) -> None:
    q = codec.quantise_faps(_trajectory(rng, 10), FMT.quant_steps)
    key = codec.encode_fap_frames(q[:5], first_frame=0, previous=None)
    delta = codec.encode_fap_frames(q[5:], first_frame=5, previous=q[4])
    assert list(key.keyframe) == q[0].tolist() and not delta.keyframe
    assert np.array_equal(codec.decode_fap_frames(key, 4, previous=None), q[:5])
    assert np.array_equal(codec.decode_fap_frames(delta, 4, previous=q[4]), q[5:])
    with pytest.raises(codec.WireError, match="not a keyframe and there is no previous frame"):
        codec.decode_fap_frames(delta, 4, previous=None)
    with pytest.raises(codec.WireError, match="keyframe has 4 values, expected 3"):
        codec.decode_fap_frames(key, 3, previous=None)


def test_encoder_decoder_stream_with_periodic_keyframes_and_late_joiner(rng) -> None:
    fmt = codec.default_fap_format(keyframe_interval=10)
    values = _trajectory(rng, 60)
    enc = codec.FapEncoder(fmt)
    msgs = [enc.encode(values[i:i + 4]) for i in range(0, 60, 4)]
    keys = [m.first_frame for m in msgs if m.keyframe]
    assert keys == [0, 12, 24, 36, 48]  # first message, then the first message ≥ 10 frames after a keyframe
    assert [m.first_frame for m in msgs] == list(range(0, 60, 4))

    full = codec.FapDecoder(fmt)
    out = np.concatenate([full.push(m)[1] for m in msgs])
    assert np.abs(out - values).max() <= 4.0 + 1e-4  # step 8 → at most 4 FAPU
    late = codec.FapDecoder(fmt)  # joins at message 4 (frame 16): skips until the keyframe at 24
    got = [late.push(m) for m in msgs[4:]]
    assert [g is None for g in got[:2]] == [True, True] and late.skipped == 2
    assert got[2][0] == 24 and np.array_equal(got[2][1], out[24:28])

    gap = codec.FapDecoder(fmt)  # drops a message (drop-oldest queue): resyncs at the next keyframe
    results = [gap.push(m) for i, m in enumerate(msgs) if i != 7]
    frames = [r[0] for r in results if r is not None]
    assert 28 not in frames and 32 not in frames and 36 in frames
    assert gap.skipped == 1


def test_every_message_keyframe_when_interval_zero(rng) -> None:
    enc = codec.FapEncoder(codec.default_fap_format(keyframe_interval=0))
    assert all(enc.encode(v).keyframe for v in np.split(_trajectory(rng, 12), 4))


def test_empty_and_force_keyframe(rng) -> None:
    enc = codec.FapEncoder(FMT)
    enc.encode(_trajectory(rng, 3))
    empty = enc.encode(np.zeros((0, 4)))
    assert empty.n_frames == 0 and empty.first_frame == 3 and not empty.keyframe and not empty.residuals
    assert not enc.encode(_trajectory(rng, 2)).keyframe
    enc.force_keyframe()
    m = enc.encode(_trajectory(rng, 2))
    assert m.keyframe and m.first_frame == 5
    assert codec.FapDecoder(FMT).push(empty) is None
    with pytest.raises(InputError, match="got 3 FAPs per frame, expected 4"):
        enc.encode(np.zeros((2, 3)))
    with pytest.raises(InputError, match=r"must be \(n_frames, 4\)"):
        enc.encode_quantised(np.zeros((2, 3), np.int32))


def test_fap_format_roundtrip_and_validation() -> None:
    assert codec.FapFormat.from_pb(FMT.to_pb()) == FMT
    assert FMT.fap_rate == 25.0 and FMT.frame_sample(3) == 1920
    with pytest.raises(codec.WireError, match="got 2 FAP ids, 1 units"):
        codec.FapFormat.from_pb(pb.FapStream(fap_ids=[51, 52], units=[1], quant_steps=[4, 4],
                                             sample_rate=16000, frame_period_samples=640))
    with pytest.raises(ValueError, match="FAP id 99"):
        codec.FapFormat((99,), (pb.FAP_UNIT_MNS,), (4,))
    with pytest.raises(ValueError, match="frame_period_samples 0"):
        codec.FapFormat((51,), (pb.FAP_UNIT_MNS,), (4,), 16000, 0)


def test_choose_frame_period() -> None:
    assert codec.choose_frame_period(16000, 25.0, default_rate=100.0) == 640
    assert codec.choose_frame_period(16000, 0.0, default_rate=100.0) == 160
    assert codec.choose_frame_period(16000, 30.0, default_rate=100.0) == 533
    with pytest.raises(codec.WireError, match="fap_rate -1.0") as info:
        codec.choose_frame_period(16000, -1.0, default_rate=100.0)
    assert info.value.code is E.UNSUPPORTED_FAP_RATE


# ── PCM16 ──

def test_pcm16_roundtrip_and_scaling() -> None:
    x = np.array([-32768, -1, 0, 1, 32767], np.int16)
    data = codec.pack_pcm16(x)
    assert data == b"\x00\x80\xff\xff\x00\x00\x01\x00\xff\x7f"
    assert np.array_equal(codec.unpack_pcm16(data), x)
    f = codec.pcm16_to_float(data)
    assert f.dtype == np.float32 and f[0] == -1.0
    assert codec.pack_pcm16(f) == data  # k/32768 floats come back exactly
    assert codec.pack_pcm16(np.array([2.0, -2.0])) == codec.pack_pcm16(np.array([32767, -32768], np.int16))
    with pytest.raises(AudioError, match="sample 1 is not finite"):
        codec.pack_pcm16(np.array([0.0, np.inf]))
    with pytest.raises(AudioError, match="mono"):
        codec.pack_pcm16(np.zeros((2, 2)))
    with pytest.raises(codec.WireError, match="odd byte length 3"):
        codec.unpack_pcm16(b"abc")


# ── envelopes ──

def _code(data, decoder=codec.decode_client_message) -> codec.WireError:
    with pytest.raises(codec.WireError) as info:
        decoder(data)
    return info.value


def test_client_roundtrip() -> None:
    for msg in (codec.hello(model_id="m1"), codec.audio_chunk(7, np.zeros(160, np.int16)), codec.end(),
                pb.ClientMessage(join=pb.Join(room="r-1", display_name="Ann", role=pb.ROLE_TEACHER)),
                pb.ClientMessage(mute=pb.Mute(muted=True)), pb.ClientMessage(leave=pb.Leave())):
        assert codec.decode_client_message(codec.encode_message(msg)) == msg


@pytest.mark.parametrize("data, code, text", [
    ("hello", E.BAD_MESSAGE, "text frame"),
    (b"", E.BAD_MESSAGE, "empty frame"),
    (b"\xff\xff\xff\xff", E.BAD_MESSAGE, "bytes starting ffffffff are not a valid ClientMessage"),
    (b"\x7a\x00", E.BAD_MESSAGE, r"no known message case \(unknown or mistyped field numbers \[15\]\)"),
    (b"\x08\x01", E.BAD_MESSAGE, r"field numbers \[1\]"),
    (bytes(codec.MAX_MESSAGE_BYTES + 1), E.MESSAGE_TOO_LARGE, "65537 bytes exceeds the limit of 65536"),
])
def test_bad_frames(data, code, text) -> None:
    err = _code(data)
    assert err.code is code
    assert err.close_code == 4000 + int(code)
    assert re.search(text, err.message), err.message


@pytest.mark.parametrize("kwargs, code, text", [
    ({"protocol_version": 0}, E.PROTOCOL_VERSION, r"protocol_version is missing \(0\); this server speaks 1"),
    ({"protocol_version": 3}, E.PROTOCOL_VERSION, "protocol_version 3 is not supported"),
    ({"encoding": pb.SAMPLE_ENCODING_UNSPECIFIED}, E.UNSUPPORTED_ENCODING, "unspecified"),
    ({"encoding": 3}, E.UNSUPPORTED_ENCODING, "encoding 3 is unknown"),
    ({"encoding": 9}, E.UNSUPPORTED_ENCODING, "encoding 9 is unknown"),
    ({"sample_rate": 96000}, E.UNSUPPORTED_SAMPLE_RATE, "sample_rate 96000 Hz"),
    ({"fap_rate": float("nan")}, E.UNSUPPORTED_FAP_RATE, "fap_rate nan"),
    ({"fap_rate": 500.0}, E.UNSUPPORTED_FAP_RATE, "fap_rate 500.0"),
    ({"model_id": "x" * 200}, E.BAD_MESSAGE, "is not a model id"),
])
def test_bad_hello(kwargs, code, text) -> None:
    err = _code(codec.encode_message(codec.hello(**kwargs)))
    assert err.code is code
    assert re.search(text, err.message), err.message


def test_hello_defaults_are_accepted() -> None:
    msg = codec.decode_client_message(codec.encode_message(codec.hello(sample_rate=0, fap_rate=0.0)))
    assert msg.hello.sample_rate == 0 and msg.hello.model_id == ""


def test_bad_audio_and_sequence() -> None:
    chunk = lambda s, n: codec.encode_message(pb.ClientMessage(audio=pb.AudioChunk(sequence=s, samples=bytes(n))))
    assert _code(chunk(4, 3)).message == "AudioChunk 4 has 3 bytes; PCM16 needs an even byte count"
    assert _code(chunk(0, 0)).message == "AudioChunk 0 has no samples"
    err = _code(chunk(2, 2 * codec.MAX_AUDIO_CHUNK_SAMPLES + 2))
    assert err.code is E.MESSAGE_TOO_LARGE and "16385 samples; at most 16384" in err.message
    assert codec.decode_client_message(chunk(2, 2 * codec.MAX_AUDIO_CHUNK_SAMPLES))
    assert codec.decode_client_message(chunk(1, 640), max_audio_samples=320)  # a server limit below the max
    err = _code(chunk(1, 642), lambda d: codec.decode_client_message(d, max_audio_samples=320))
    assert "321 samples; at most 320" in err.message
    nxt = codec.expect_sequence(0, pb.AudioChunk(sequence=0))
    with pytest.raises(codec.WireError, match="sequence 5 received, expected 1") as info:
        codec.expect_sequence(nxt, pb.AudioChunk(sequence=5))
    assert info.value.code is E.OUT_OF_ORDER


@pytest.mark.parametrize("join, text", [
    (pb.Join(room="", display_name="a", role=pb.ROLE_STUDENT), "Join.room ''"),
    (pb.Join(room="a b", display_name="a", role=pb.ROLE_STUDENT), "Join.room 'a b'"),
    (pb.Join(room="r", display_name="  ", role=pb.ROLE_STUDENT), "display_name '  '"),
    (pb.Join(room="r", display_name="a\x00", role=pb.ROLE_STUDENT), "display_name"),
    (pb.Join(room="r", display_name="a", role=pb.ROLE_UNSPECIFIED), "Join.role 0"),
])
def test_bad_join(join, text) -> None:
    err = _code(codec.encode_message(pb.ClientMessage(join=join)))
    assert err.code is E.BAD_MESSAGE and text in err.message


def test_server_messages_and_errors() -> None:
    err = codec.WireError(E.TOO_SLOW, "client read nothing for 5 s")
    data = codec.encode_message(err.to_message())
    back = codec.decode_server_message(data)
    assert back.error.code == pb.ERROR_CODE_TOO_SLOW and back.error.message == "client read nothing for 5 s"
    assert err.close_code == codec.CloseCode.TOO_SLOW == 4012
    assert isinstance(err, InputError)
    with pytest.raises(ValueError, match="UNSPECIFIED has no close code"):
        codec.close_code(E.UNSPECIFIED)
    bad_ready = pb.ServerMessage(ready=pb.Ready(faps=pb.FapStream(fap_ids=[51], units=[1], quant_steps=[0],
                                                                  sample_rate=16000, frame_period_samples=640)))
    assert "quantisation step 0" in _code(bad_ready.SerializeToString(), codec.decode_server_message).message
    big = pb.ServerMessage(faps=pb.FapFrames(n_frames=codec.MAX_FAP_FRAMES_PER_MESSAGE + 1))
    assert _code(big.SerializeToString(), codec.decode_server_message).code is E.MESSAGE_TOO_LARGE
    with pytest.raises(InputError, match="no message case set"):
        codec.encode_message(pb.ServerMessage())
    with pytest.raises(InputError, match="above MAX_MESSAGE_BYTES"):
        codec.encode_message(pb.ClientMessage(audio=pb.AudioChunk(samples=bytes(codec.MAX_MESSAGE_BYTES))))


def test_unknown_fields_inside_a_known_case_are_tolerated() -> None:
    # Forward compatibility: a newer client adds field 99 to Hello; this server still understands it.
    data = codec.encode_message(codec.hello())
    inner = pb.Hello.FromString(codec.encode_message(codec.hello())[2:]).SerializeToString() + b"\x98\x06\x01"
    newer = bytes([0x0A, len(inner)]) + inner
    assert codec.decode_client_message(newer).hello.sample_rate == 16000
    assert len(newer) == len(data) + 3


def test_wire_fap_table_units_agree_with_the_fap_table() -> None:
    from mouthpiece import faps

    for fap_id, (unit, _, _, _) in codec.FAP_TABLE.items():
        assert faps.FAP_TABLE[fap_id].unit == unit, f"FAP {fap_id}"
