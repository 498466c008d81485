"""The mirror page end to end in a real Chromium against a real server (client/e2e/mirror.mjs).

Chromium's fake microphone plays real speech with silence around it; the page must load without console
errors, connect to /ws/synthesize, receive FAP frames, move the avatar's mouth (rendered pixels of the mouth
region) while the depicted audio is speech and keep it still while it is silence — from the microphone and from
a WAV file played back in sync — and keep the A/V offset (face shows audio time t vs t audible, from the
AudioContext's output timestamp) within 20 ms. Screenshots of the real page go to docs/screenshots/ when
MOUTHPIECE_SCREENSHOTS=1.
"""

from __future__ import annotations

import os

import pytest

from browser_support import REPO, ensure_dist, print_result, require_browser, run_driver, running_server, speech_wav

pytestmark = [pytest.mark.browser, pytest.mark.timeout(180)]


@pytest.mark.parametrize("query, uplink", [("", "Opus 24 kbit/s lowdelay"), ("audio=pcm", "PCM16")],
                         ids=["opus", "pcm16-fallback"])
def test_mirror_page_speaks_in_sync(tmp_path, query, uplink):
    """The page sends Opus (WebCodecs AudioEncoder, CELT 24 kbit/s) where the browser has it, PCM16 otherwise
    (``?audio=pcm`` forces the fallback); either way the face follows the voice within 20 ms."""
    require_browser()
    ensure_dist()
    wav, seconds = speech_wav(tmp_path / "speech48k.wav")
    args = ["--wav", str(wav), "--wav-seconds", f"{seconds:.3f}", "--query", query]
    if os.environ.get("MOUTHPIECE_SCREENSHOTS") == "1" and not query:
        shots = REPO / "docs" / "screenshots"
        shots.mkdir(parents=True, exist_ok=True)
        args += ["--shots", str(shots)]
    with running_server(tmp_path) as base:
        result = run_driver("mirror.mjs", "--base", base, *args, timeout_s=150, log_path=tmp_path / "server.log")
    print_result("mirror", result)
    assert not result["failures"], "\n".join(result["failures"])
    assert result["mic"]["frames"] > 50
    assert result["uplink"].endswith(uplink), result["uplink"]
    assert abs(result["offsetMs"]["mean"]) <= 20
