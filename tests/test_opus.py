"""The Opus decoder the server runs before synthesis (mouthpiece.wire.opus), on real speech encoded by PyAV:
equal to PyAV's own libopus decoder, concealment keeps the time base across a sequence gap, bad packets are
clear errors."""

from __future__ import annotations

import numpy as np
import pytest

from mouthpiece.wire import codec, opus
from mouthpiece.wire import stream_pb2 as pb
from mouthpiece.wire.codec import ErrorCode, WireError
from mouthpiece.wire.hello import AudioDecoder
from api_support import speech_samples

SR = 16000


@pytest.fixture(scope="module")
def speech() -> np.ndarray:
    y = speech_samples("arctic_a0007.wav")
    return np.clip(np.rint(y * 32768.0), -32768, 32767).astype(np.int16)


@pytest.fixture(scope="module")
def packets(speech) -> list[bytes]:
    return opus.encode_opus(speech, SR, bitrate=24000)


def aligned_corr(a: np.ndarray, b: np.ndarray, delay: int) -> float:
    n = min(len(a), len(b) - delay)
    return float(np.corrcoef(a[:n].astype(float), b[delay:delay + n].astype(float))[0, 1])


def test_cbr_holds_the_bitrate_vbr_varies(speech):
    for app in ("voip", "lowdelay"):
        cbr = opus.encode_opus(speech, SR, bitrate=24000, application=app)
        assert {len(p) for p in cbr[1:-1]} == {60}, app  # 24 kbit/s x 20 ms = 60 bytes
        vbr = opus.encode_opus(speech, SR, bitrate=24000, application=app, vbr=True)
        assert len({len(p) for p in vbr}) > 10, app
    assert not any(opus.libopus().opus_packet_has_lbrr(p, len(p))
                   for p in opus.encode_opus(speech, SR, application="lowdelay"))  # CELT only: no FEC
    assert opus.encoder_delay_samples(SR, "lowdelay") == 40 and opus.encoder_delay_samples(SR) == 104


def test_encoder_makes_20ms_packets_at_the_asked_bitrate(speech, packets):
    seconds = len(speech) / SR
    assert len(packets) == int(np.ceil(len(speech) / 320)) + 1  # + the encoder's look-ahead flushed at the end
    assert all(opus.packet_samples(p, SR) == 320 for p in packets)
    kbps = sum(map(len, packets)) * 8 / seconds / 1000
    assert 15 < kbps < 30, kbps
    assert any(opus.libopus().opus_packet_has_lbrr(p, len(p)) for p in packets)  # in-band FEC is on


def test_decoder_equals_pyav_libopus_decoder(packets):
    """Same packets, same samples as PyAV's decoder (FFmpeg's libopus wrapper decodes at 48 kHz)."""
    import av

    ctx = av.CodecContext.create("libopus", "r")
    ctx.layout = "mono"
    theirs = []
    for p in packets:
        for frame in ctx.decode(av.Packet(p)):
            assert frame.sample_rate == 48000 and frame.format.name == "s16"
            theirs.append(frame.to_ndarray().reshape(-1))
    ours = opus.OpusStreamDecoder(48000, silence_peak=0)
    mine = np.concatenate([ours.decode(p) for p in packets])
    np.testing.assert_array_equal(mine, np.concatenate(theirs))


def test_decoded_speech_is_the_original_after_the_encoder_delay(speech, packets):
    dec = opus.OpusStreamDecoder(SR)
    out = np.concatenate([dec.decode(p) for p in packets])
    assert len(out) == 320 * len(packets) and dec.samples == len(out) and dec.packets == len(packets)
    delay = opus.encoder_delay_samples(SR)
    lags = range(0, 300, 2)
    best = max(lags, key=lambda k: aligned_corr(speech, out, k))
    assert abs(best - delay) <= 2, best
    assert aligned_corr(speech, out, delay) > 0.8  # a perceptual codec: waveform r 0.88 at 24 kbit/s


def test_a_sequence_gap_is_concealed_and_keeps_the_time_base(speech, packets):
    """Every 10th packet lost: the output has exactly the samples of the whole stream, the concealed packets come
    from FEC where the next packet carries it (else PLC), and they resemble the lost speech."""
    lossless = opus.OpusStreamDecoder(SR)
    full = np.concatenate([lossless.decode(p) for p in packets])
    dec = AudioDecoder(pb.SAMPLE_ENCODING_OPUS, SR)
    out, lost_ranges = [], []
    for i, p in enumerate(packets):
        if i % 10 == 5:
            lost_ranges.append(slice(320 * i, 320 * (i + 1)))
            continue
        out.append(dec.decode(pb.AudioChunk(sequence=i, samples=p)))
    out = np.concatenate(out)
    assert len(out) == len(full)
    assert dec.opus.concealed_packets == len(lost_ranges) and dec.opus.fec_packets >= len(lost_ranges) // 2
    def rms(x):
        return float(np.sqrt(np.mean(x.astype(float) ** 2)))

    # the concealed packets carry the lost packets' loudness (speech where there was speech): per-packet RMS
    # correlates with the lossless decode's (0.93 measured); silence in their place would not
    concealed = [rms(out[r]) for r in lost_ranges]
    truth = [rms(full[r]) for r in lost_ranges]
    assert np.corrcoef(concealed, truth)[0, 1] > 0.8 and min(concealed) > 0
    # decoding resumes after each loss: the received packets' loudness follows the lossless decode
    kept = [slice(320 * i, 320 * (i + 1)) for i in range(len(packets)) if i % 10 != 5]
    assert np.corrcoef([rms(out[r]) for r in kept], [rms(full[r]) for r in kept])[0, 1] > 0.95


def test_plc_without_fec(speech):
    packets = opus.encode_opus(speech, SR, bitrate=24000, fec=False)
    assert not any(opus.libopus().opus_packet_has_lbrr(p, len(p)) for p in packets)
    dec = opus.OpusStreamDecoder(SR)
    first = dec.decode(packets[0])
    out = dec.decode(packets[4], lost=3)
    assert len(first) == 320 and len(out) == 4 * 320
    assert dec.concealed_packets == 3 and dec.fec_packets == 0


@pytest.mark.parametrize("packet, code, fragment", [
    (b"", ErrorCode.BAD_MESSAGE, "is empty"),
    (b"\xff\xff", ErrorCode.BAD_MESSAGE, "not an Opus packet"),  # code 3, 63 frames
    (b"\x03\x00", ErrorCode.BAD_MESSAGE, "not an Opus packet"),  # code 3, zero frames
    (b"\x4c" + b"\x00" * 40, ErrorCode.BAD_MESSAGE, "stereo"),  # TOC stereo bit
    (b"\x48" * 4000, ErrorCode.MESSAGE_TOO_LARGE, "at most 3825"),
])
def test_bad_packets_are_clear_errors(packet, code, fragment):
    with pytest.raises(WireError) as err:
        opus.OpusStreamDecoder(SR).decode(packet, sequence=7)
    assert err.value.code is code and fragment in err.value.message
    data = codec.audio_chunk(7, packet).SerializeToString()
    with pytest.raises(WireError) as err:
        codec.decode_client_message(data, encoding=pb.SAMPLE_ENCODING_OPUS, sample_rate=SR)
    assert err.value.code is code and "AudioChunk 7" in err.value.message


def test_odd_length_opus_chunks_are_valid_but_not_pcm(speech):
    odd = next(p for p in opus.encode_opus(speech, SR, vbr=True) if len(p) % 2)  # VBR: lengths vary
    data = codec.audio_chunk(0, odd).SerializeToString()
    msg = codec.decode_client_message(data, encoding=pb.SAMPLE_ENCODING_OPUS, sample_rate=SR)
    assert msg.audio.samples == odd
    with pytest.raises(WireError, match="even byte count"):
        codec.decode_client_message(data)


def test_chunk_longer_than_the_limit_in_decoded_samples(speech):
    (packet, *_) = opus.encode_opus(speech[:1920], SR, frame_ms=60)
    assert opus.packet_samples(packet, SR) == 960
    with pytest.raises(WireError) as err:
        codec.validate_audio_chunk(pb.AudioChunk(sequence=3, samples=packet), max_samples=640,
                                   encoding=pb.SAMPLE_ENCODING_OPUS, sample_rate=SR)
    assert err.value.code is ErrorCode.MESSAGE_TOO_LARGE and "960 samples" in err.value.message


def test_sequence_rules(packets):
    dec = AudioDecoder(pb.SAMPLE_ENCODING_OPUS, SR)
    dec.decode(pb.AudioChunk(sequence=0, samples=packets[0]))
    dec.decode(pb.AudioChunk(sequence=1, samples=packets[1]))
    with pytest.raises(WireError) as err:  # a repeat: OUT_OF_ORDER, nothing to conceal
        dec.decode(pb.AudioChunk(sequence=1, samples=packets[2]))
    assert err.value.code is ErrorCode.OUT_OF_ORDER and "expected 2 or later" in err.value.message
    with pytest.raises(WireError) as err:  # more than a second missing is not packet loss
        dec.decode(pb.AudioChunk(sequence=2 + 51, samples=packets[2]))
    assert err.value.code is ErrorCode.OUT_OF_ORDER and "51 Opus packets" in err.value.message
    # a skipped (muted) chunk advances the sequence without concealment
    dec = AudioDecoder(pb.SAMPLE_ENCODING_OPUS, SR)
    dec.decode(pb.AudioChunk(sequence=0, samples=packets[0]))
    dec.skip(pb.AudioChunk(sequence=1, samples=packets[1]))
    assert len(dec.decode(pb.AudioChunk(sequence=2, samples=packets[2]))) == 320
    assert dec.opus.concealed_packets == 0
    pcm = AudioDecoder(pb.SAMPLE_ENCODING_PCM16LE, SR)
    pcm.decode(codec.audio_chunk(0, np.zeros(160, np.int16)).audio)
    with pytest.raises(WireError, match="sequence 2 received, expected 1"):
        pcm.decode(codec.audio_chunk(2, np.zeros(160, np.int16)).audio)


def test_hello_accepts_opus_and_names_unknown_encodings():
    codec.validate_hello(codec.hello(encoding=pb.SAMPLE_ENCODING_OPUS).hello)
    with pytest.raises(WireError) as err:
        codec.validate_hello(codec.hello(encoding=7).hello)
    assert err.value.code is ErrorCode.UNSUPPORTED_ENCODING and "7 is unknown" in err.value.message


def test_digital_silence_stays_digital_silence(speech):
    """Silence, speech, silence: CELT decodes the silent packets to +-1-3 LSB; the server passes them on as exact
    zeros (the face then rests exactly as with PCM16), and leaves the speech alone."""
    x = np.concatenate([np.zeros(SR, np.int16), speech, np.zeros(2 * SR, np.int16)])
    packets = opus.encode_opus(x, SR, application="lowdelay")
    raw, gated = opus.OpusStreamDecoder(SR, silence_peak=0), opus.OpusStreamDecoder(SR)
    a = [raw.decode(p) for p in packets]
    b = [gated.decode(p) for p in packets]
    quiet = [i for i, p in enumerate(a) if 0 < np.abs(p).max() <= opus.DIGITAL_SILENCE_PEAK]
    assert quiet, "CELT reproduced digital silence exactly: nothing to gate"
    assert all(not b[i].any() for i in quiet)
    loud = [i for i, p in enumerate(a) if np.abs(p).max() > opus.DIGITAL_SILENCE_PEAK]
    assert len(loud) > len(speech) // 320 // 2
    assert all(np.array_equal(a[i], b[i]) for i in loud)
