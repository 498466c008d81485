"""Helpers for the real-browser tests (test_browser_*.py). No tests here.

A real server (``python -m mouthpiece.api.server`` as a subprocess on a free loopback port, dev mode, a fresh
data directory, the default model and the built client), the fake-microphone WAV for Chromium (real speech
from ../shared/data at 48 kHz with silence around it, or a generated speech-like signal), the built client
(``npm run build`` when client/dist is older than its sources) and the Node drivers in client/e2e/.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
CLIENT = REPO / "client"
CHROMIUM = Path(os.environ.get("CHROMIUM_PATH", "/usr/bin/chromium"))
SPEECH = REPO.parent / "shared" / "data" / "speech" / "english" / "arctic_a0007.wav"
PYTHON = REPO / ".venv" / "bin" / "python"


def require_browser() -> None:
    """Skip (with the reason) unless Debian's Chromium, node and the client's node_modules are there."""
    if not CHROMIUM.is_file():
        pytest.skip(f"{CHROMIUM} not found: `apt-get install -y chromium` (the tests never download a browser)")
    if shutil.which("node") is None:
        pytest.skip("node is not on PATH (Node 20 is needed for the client and its browser drivers)")
    if not (CLIENT / "node_modules" / "playwright-core").is_dir():
        pytest.skip("client/node_modules is missing: run `cd client && npm ci` (or `make client`)")


def _newest(paths) -> float:
    newest = 0.0
    for root in paths:
        root = Path(root)
        files = [root] if root.is_file() else [p for p in root.rglob("*") if p.is_file()]
        newest = max([newest, *(p.stat().st_mtime for p in files)])
    return newest


def ensure_dist() -> Path:
    """client/dist, rebuilt with `npm run build` when any source is newer than dist/index.html."""
    index = CLIENT / "dist" / "index.html"
    sources = [CLIENT / "src", CLIENT / "index.html", CLIENT / "classroom.html", CLIENT / "vite.config.ts",
               CLIENT / "package.json", REPO / "proto" / "mouthpiece"]
    if not index.is_file() or index.stat().st_mtime < _newest(sources):
        proc = subprocess.run(["npm", "run", "build"], cwd=CLIENT, capture_output=True, text=True, timeout=300)
        if proc.returncode != 0:
            pytest.fail(f"`npm run build` failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return index.parent


def speech_wav(path: Path, *, before_s: float = 1.0, after_s: float = 2.0, sr: int = 48000) -> tuple[Path, float]:
    """Write the fake microphone's file: 16-bit PCM mono at ``sr`` = silence, speech, silence. Returns
    (path, duration in seconds). Real speech (arctic_a0007) when ../shared/data is present, else a generated
    voiced signal with a syllable-rate envelope."""
    import soundfile as sf
    from scipy.signal import resample_poly

    if SPEECH.is_file():
        y, file_sr = sf.read(SPEECH, dtype="float64", always_2d=False)
        if y.ndim > 1:
            y = y.mean(axis=1)
        g = np.gcd(int(sr), int(file_sr))
        y = resample_poly(y, sr // g, file_sr // g)
        y = 0.7 * y / max(1e-9, float(np.max(np.abs(y))))
    else:
        rng = np.random.default_rng(7)
        t = np.arange(int(2.5 * sr)) / sr
        envelope = np.clip(np.sin(2 * np.pi * 2.3 * t), 0, None) ** 2
        f0 = 130 + 20 * np.sin(2 * np.pi * 0.7 * t)
        phase = 2 * np.pi * np.cumsum(f0) / sr
        voiced = sum(np.sin(k * phase) / k for k in range(1, 12))
        y = 0.25 * envelope * voiced + 0.01 * envelope * rng.standard_normal(t.size)
    y = np.concatenate([np.zeros(int(before_s * sr)), y, np.zeros(int(after_s * sr))])
    sf.write(path, np.clip(y, -1, 1).astype(np.float32), sr, subtype="PCM_16")
    return path, len(y) / sr


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The server exactly as `mouthpiece serve` runs it (main() of mouthpiece.api.server), in dev mode.
_LAUNCH = "import sys; from mouthpiece.api.server import main; sys.exit(main(sys.argv[1:]))"


@contextlib.contextmanager
def running_server(tmp: Path, *, timeout_s: float = 45.0) -> Iterator[str]:
    """A real server on a free loopback port; yields its base URL; stops it (SIGTERM, then SIGKILL)."""
    port = free_port()
    log = open(tmp / "server.log", "w")
    env = {**os.environ, "MOUTHPIECE_DEV_MODE": "1", "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([str(PYTHON), "-c", _LAUNCH, "--host", "127.0.0.1", "--port", str(port), "--dev",
                             "--data-dir", str(tmp / "data"), "--log-level", "warning"],
                            cwd=REPO, env=env, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        import httpx

        deadline = time.monotonic() + timeout_s
        while True:
            if proc.poll() is not None:
                pytest.fail(f"server exited with {proc.returncode}:\n{(tmp / 'server.log').read_text()[-3000:]}")
            try:
                if httpx.get(f"{base}/healthz", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"server not healthy after {timeout_s} s:\n{(tmp / 'server.log').read_text()[-3000:]}")
            time.sleep(0.2)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        log.close()


def run_driver(script: str, *args: str, timeout_s: float = 120.0, log_path: Path | None = None) -> dict:
    """Run ``node client/e2e/<script> args...``; returns its JSON result (the last stdout line)."""
    proc = subprocess.run(["node", str(CLIENT / "e2e" / script), *args], cwd=CLIENT, capture_output=True,
                          text=True, timeout=timeout_s)
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    if not lines:
        server_log = log_path.read_text()[-2000:] if log_path and log_path.is_file() else ""
        pytest.fail(f"{script} printed no result (exit {proc.returncode}):\n{proc.stdout[-2000:]}\n"
                    f"{proc.stderr[-3000:]}\n--- server log ---\n{server_log}")
    result = json.loads(lines[-1])
    result["_exit"] = proc.returncode
    result["_stderr"] = proc.stderr[-2000:]
    return result


def print_result(name: str, result: dict) -> None:
    shown = {k: v for k, v in result.items() if not k.startswith("_")}
    print(f"{name}: {json.dumps(shown, indent=1)}", file=sys.stderr)
