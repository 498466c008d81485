"""FAP bandwidth on a live server's socket (benchmarks/bandwidth.py's `measure_live`): every WebSocket byte after
Ready, counted by a TCP proxy, for real speech through the default model at 25 fps.

The protocol's target is <= 1 kbit/s for 4 FAPs at 25 fps including framing; it needs 200 ms batches
(`Hello.fap_batch_ms`, proto/README.md). One message per frame (the default, for latency) costs about 3 kbit/s, of
which most is framing; permessage-deflate, which browsers negotiate, takes a further third to a half off.
"""

from __future__ import annotations

import asyncio
import sys

import numpy as np
import pytest

from api_support import REPO, LiveServer, make_settings, speech_samples

sys.path.insert(0, str(REPO / "benchmarks"))
from bandwidth import TARGET_BPS, measure_live  # noqa: E402

pytestmark = pytest.mark.timeout(240)
SECONDS = 30.0


@pytest.fixture(scope="module")
def pcm() -> np.ndarray:
    y = speech_samples("arctic_a0007.wav")
    y = np.tile(y, int(np.ceil(SECONDS * 16000 / len(y))))[: int(SECONDS * 16000)]
    return np.clip(np.rint(y * 32768.0), -32768, 32767).astype(np.int16)


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    settings = make_settings(tmp_path_factory.mktemp("data"), default_model_dir=REPO / "models" / "default",
                             engine="session")
    with LiveServer(settings) as srv:
        yield srv


def live(server, pcm, batch_ms: float, compression: str | None) -> dict:
    return asyncio.run(measure_live(server.port, pcm, compression=compression, fap_batch_ms=batch_ms))


@pytest.mark.parametrize("compression", [None, "deflate"])
def test_200_ms_batches_stay_under_1_kbit_per_second(server, pcm, compression):
    r = live(server, pcm, 200, compression)
    assert r["ended"] and r["deflate"] == (compression == "deflate")
    assert r["fap_msgs_per_s"] == pytest.approx(5.0, abs=0.2)  # 25 fps in 5-frame messages
    assert r["down_bps"] <= TARGET_BPS, r


def test_one_message_per_frame_costs_framing_and_deflate_recovers_some(server, pcm):
    plain, deflated = live(server, pcm, 0, None), live(server, pcm, 0, "deflate")
    assert plain["fap_msgs_per_s"] == pytest.approx(25.0, abs=0.5)
    # >= 2 bytes of WebSocket header + 2 of envelope + ~4 of FapFrames fields per message, whatever the values
    assert 25 * 8 * 8 < plain["down_bps"] < 4 * TARGET_BPS, plain
    assert deflated["down_bps"] < 0.85 * plain["down_bps"], (plain, deflated)
    # audio up: PCM16 at 16 kHz is 256 kbit/s of samples; framing adds ~1 %, deflate saves a little on speech
    assert 256_000 < plain["up_bps"] < 270_000 and deflated["up_bps"] < plain["up_bps"]


def test_a_room_talker_in_opus_costs_a_listener_about_32_kbit_per_second(server, pcm):
    """One talker in Opus 24 kbit/s (CBR, CELT), FAPs at 25 fps, the listener at 200 ms batches: the voice costs
    ~24 kbit/s of packets + 50 messages/s of framing, the face ~1.1 kbit/s (ParticipantFaps wraps FapFrames:
    4 bytes more per message than on /ws/synthesize), far below PCM16 (~265 kbit/s)."""
    from bandwidth import measure_room_live

    opus = asyncio.run(measure_room_live(server.port, pcm[:10 * 16000], opus_kbps=24, fap_rate=25.0,
                                         fap_batch_ms=200.0, room="bw-opus"))
    assert 24_000 < opus["audio_bps"] < 31_000 and opus["up_bps"] < 31_000, opus
    assert opus["fap_bps"] < 1.2 * TARGET_BPS, opus
    assert opus["listener_bps"] <= 32_000, opus
    pcm16 = asyncio.run(measure_room_live(server.port, pcm[:4 * 16000], fap_rate=25.0, fap_batch_ms=0.0,
                                          room="bw-pcm"))
    assert pcm16["audio_bps"] > 256_000 and pcm16["fap_bps"] > 2.5 * opus["fap_bps"], pcm16
