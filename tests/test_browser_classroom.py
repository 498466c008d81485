"""The classroom page in two real Chromium processes against one real server (client/e2e/classroom.mjs).

A (Ada, teacher) has a fake microphone playing real speech; B (Bea, student) a silent one; both join one room
at /classroom/{room}. Presence shows both names on both pages; B receives Ada's relayed audio and FAP frames,
and Ada's avatar mouth moves in B's page (rendered pixels) while the audio B hears of her is speech and stays
still in her silences; the speaking indicator follows; mute/unmute and leave reach B. Screenshots go to
docs/screenshots/ when MOUTHPIECE_SCREENSHOTS=1.
"""

from __future__ import annotations

import os

import numpy as np
import pytest

from browser_support import REPO, ensure_dist, print_result, require_browser, run_driver, running_server, speech_wav

pytestmark = [pytest.mark.browser, pytest.mark.timeout(180)]


@pytest.mark.parametrize("query, encoding", [("", "opus"), ("audio=pcm&batch=200", "pcm16")],
                         ids=["opus", "pcm16-batched"])
def test_classroom_two_browsers(tmp_path, query, encoding):
    """Ada speaks in Opus (WebCodecs), relayed untouched, decoded by Bea's AudioDecoder into the same playout path
    (the mouth checks need speech in the levels of what Bea plays); or PCM16 with 200 ms FAP batches."""
    require_browser()
    ensure_dist()
    import soundfile as sf

    speech, _ = speech_wav(tmp_path / "speech48k.wav")
    silence = tmp_path / "silence48k.wav"
    sf.write(silence, np.zeros(2 * 48000, np.float32), 48000, subtype="PCM_16")
    args = ["--speech", str(speech), "--silence", str(silence), "--room", "e2e-classroom", "--query", query]
    if os.environ.get("MOUTHPIECE_SCREENSHOTS") == "1" and not query:
        shots = REPO / "docs" / "screenshots"
        shots.mkdir(parents=True, exist_ok=True)
        args += ["--shots", str(shots)]
    with running_server(tmp_path) as base:
        result = run_driver("classroom.mjs", "--base", base, *args, timeout_s=160, log_path=tmp_path / "server.log")
    print_result("classroom", result)
    assert not result["failures"], "\n".join(result["failures"])
    assert "Ada (teacher)" in result["presence"]["B"] and "Bea (student)" in result["presence"]["A"]
    assert result["ada"]["chunks"] > 20 and result["ada"]["frames"] > 10
    assert result["ada"]["encoding"] == encoding and result["uplinkA"]["encoding"] == encoding
    assert result["ada"]["badPackets"] == 0
    if encoding == "opus":  # decoded in a Worker: on time although the page renders in software on a busy box
        assert result["ada"]["decodeLag"] < 1.5, result["ada"]["decodeLag"]
    assert result["leaveSeen"] and result["presenceAfterLeave"] == []
