"""Shared set-up for the benchmarks: a model and some speech, real where available."""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
sys.path.insert(0, str(REPO / "tests"))


def load_model(states: int = 16):
    """The default model if it exists, otherwise one trained on the synthetic corpus."""
    from mouthpiece.bundle import load_bundle
    from mouthpiece.synth import SynthesisModel

    default = REPO / "models" / "default"
    if (default / "manifest.json").is_file():
        return SynthesisModel.from_bundle(load_bundle(default)), "models/default"
    from corpus_factory import make_synthesis_model

    return make_synthesis_model(Path(tempfile.mkdtemp()), "bench", n_states=states), f"synthetic {states}-state model"


def load_speech(seconds: float = 10.0) -> tuple[np.ndarray, str]:
    """Real English speech at 16 kHz if present (tiled to ``seconds``), else the synthetic generator."""
    from mouthpiece.features import load_audio, resample

    path = SHARED / "speech" / "english" / "arctic_a0007.wav"
    if path.is_file():
        y, sr = load_audio(path)
        y = resample(y, sr, 16000)
        reps = int(np.ceil(seconds * 16000 / len(y)))
        return np.tile(y, reps)[: int(seconds * 16000)], str(path.name)
    from corpus_factory import make_utterance

    y, _ = make_utterance(np.random.default_rng(0), seconds=seconds)
    return y, "synthetic speech"


def wait_for_server(proc, url: str, log, timeout_s: float = 120.0):
    """Poll ``url`` until it answers 200 (the server subprocess ``proc`` is up); exit with its log if it dies."""
    import time

    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise SystemExit(f"server exited with {proc.returncode}; log {log}:\n{log.read_text()[-2000:]}")
        try:
            if httpx.get(url, timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise SystemExit(f"server did not start within {timeout_s:g} s")


def free_port() -> int:
    """A free TCP port on the loopback interface."""
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds a process has used so far (from /proc)."""
    import os

    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
