"""`mouthpiece serve` through the installed console script: the URL banner, health, docs, structured logs, SIGTERM.

One real server process (the committed default model in models/default, a fresh data dir, dev mode) is started,
exercised once — health, docs, a garbage upload, one WebSocket session — and stopped with SIGTERM; the tests
assert on what that run recorded, so none depends on another's order. A second, bare start checks that
MOUTHPIECE_PORT alone chooses the port.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from mouthpiece.wire import codec
from api_support import REPO, speech_samples

pytestmark = pytest.mark.timeout(300)

CONSOLE_SCRIPT = Path(sys.executable).with_name("mouthpiece")  # [project.scripts] mouthpiece = mouthpiece.cli:main
DEFAULT_MODEL_ID = json.loads((REPO / "models" / "default" / "manifest.json").read_text())["id"]
START_TIMEOUT_S = 90.0  # librosa/numba compile on first use
SHUTDOWN_TIMEOUT_S = 10.0
BANNER = re.compile(r"^Mouthpiece serving on http://(?P<host>[^:/\s]+):(?P<port>\d+)/\s+\(API docs: /docs\)$")
TIMESTAMP = re.compile(r"^\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{3}Z$")


# ───────────────────────────── helpers ─────────────────────────────


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def environment_without_mouthpiece_settings(**settings: str) -> dict[str, str]:
    """This process's environment minus any MOUTHPIECE_* a developer has set, plus ``settings``."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("MOUTHPIECE_")}
    return {**env, **settings}


def default_interrupt_action() -> None:
    """In the child: Ctrl-C as in a terminal, even when pytest runs in the background with SIGINT ignored."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class ServeProcess:
    """``mouthpiece serve ARGS`` as a child process; its stderr lines are collected as they arrive."""

    def __init__(self, args: list[str], env: dict[str, str]) -> None:
        assert CONSOLE_SCRIPT.is_file(), f"no console script {CONSOLE_SCRIPT}: pip install -e server"
        self.proc = subprocess.Popen([str(CONSOLE_SCRIPT), "serve", *args], env=env, cwd=REPO, text=True,
                                     stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                     preexec_fn=default_interrupt_action)
        self.lines: list[str] = []
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line.rstrip("\n"))

    def stderr(self) -> str:
        return "\n".join(self.lines)

    def wait_healthy(self, base_url: str, timeout: float = START_TIMEOUT_S) -> dict:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"serve exited with {self.proc.returncode} during start-up:\n{self.stderr()}")
            try:
                return httpx.get(base_url + "healthz", timeout=5).json()
            except httpx.TransportError:
                time.sleep(0.1)
        raise AssertionError(f"serve did not answer /healthz within {timeout} s:\n{self.stderr()}")

    def stop(self, how: signal.Signals = signal.SIGTERM) -> tuple[int, float]:
        """Send ``how``; (exit code, seconds until the process ended)."""
        start = time.monotonic()
        self.proc.send_signal(how)
        try:
            code = self.proc.wait(timeout=SHUTDOWN_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"serve still running {SHUTDOWN_TIMEOUT_S} s after {how.name}:\n"
                                 f"{self.stderr()}") from None
        self._reader.join(timeout=5)
        return code, time.monotonic() - start

    def __enter__(self) -> ServeProcess:
        return self

    def __exit__(self, *exc) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)


def banner_address(lines: list[str]) -> tuple[str, int]:
    """(host, port) of the one 'Mouthpiece serving on http://HOST:PORT/' line."""
    found = [m for m in map(BANNER.match, lines) if m]
    assert len(found) == 1, lines
    return found[0]["host"], int(found[0]["port"])


def log_records(lines: list[str]) -> list[dict]:
    """Every stderr line but the banner, parsed as one JSON object (fails on a line that is not one)."""
    records = []
    for line in lines:
        if BANNER.match(line):
            continue
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            raise AssertionError(f"stderr line is not a JSON log record: {line!r}") from None
        assert isinstance(record, dict), line
        records.append(record)
    return records


def records_with(records: list[dict], **fields) -> list[dict]:
    return [r for r in records if all(r.get(k) == v for k, v in fields.items())]


def pcm16(seconds: float) -> np.ndarray:
    y = speech_samples()[: int(seconds * 16000)]
    return np.clip(np.rint(y * 32768.0), -32768, 32767).astype(np.int16)


@dataclasses.dataclass
class Conversation:
    messages: list[str]  # the ServerMessage kinds, in order
    close_code: int | None
    audio_bytes: int


def synthesize_once(ws_url: str, pcm: np.ndarray, chunk: int = 320) -> Conversation:
    """Hello, the audio in chunks, End; read until the server closes."""
    kinds = []
    with connect(ws_url + "ws/synthesize", max_size=None, open_timeout=30) as ws:
        ws.send(codec.hello().SerializeToString())
        for seq, offset in enumerate(range(0, len(pcm), chunk)):
            ws.send(codec.audio_chunk(seq, pcm[offset:offset + chunk]).SerializeToString())
        ws.send(codec.end().SerializeToString())
        try:
            while True:
                kinds.append(codec.decode_server_message(ws.recv(timeout=60)).WhichOneof("message"))
        except ConnectionClosed:
            pass
        return Conversation(kinds, ws.close_code, 2 * len(pcm))


# ───────────────────────────── one run of `mouthpiece serve --host --port --data-dir --dev` ─────────────────────


@dataclasses.dataclass
class ServeRun:
    port: int
    health: dict
    docs: httpx.Response
    openapi: dict
    garbage_upload: httpx.Response
    conversation: Conversation
    exit_code: int
    shutdown_s: float
    lines: list[str]

    @property
    def records(self) -> list[dict]:
        return log_records(self.lines)


@pytest.fixture(scope="module")
def run(tmp_path_factory) -> ServeRun:
    port = free_port()
    # The flag beats the environment: MOUTHPIECE_PORT names another port, which must stay unused.
    env = environment_without_mouthpiece_settings(MOUTHPIECE_PORT=str(free_port()))
    data_dir = tmp_path_factory.mktemp("serve-data")
    args = ["--host", "127.0.0.1", "--port", str(port), "--data-dir", str(data_dir), "--dev"]
    with ServeProcess(args, env) as server:
        base = f"http://127.0.0.1:{port}/"
        health = server.wait_healthy(base)
        with httpx.Client(base_url=base, timeout=30) as http:
            docs = http.get("/docs")
            openapi = http.get("/openapi.json").json()
            garbage = http.post("/api/models", content=os.urandom(5000),
                                headers={"Content-Type": "application/octet-stream"})
        conversation = synthesize_once(f"ws://127.0.0.1:{port}/", pcm16(1.0))
        exit_code, shutdown_s = server.stop(signal.SIGTERM)
        return ServeRun(port, health, docs, openapi, garbage, conversation, exit_code, shutdown_s, server.lines)


def test_banner_names_the_host_and_port_in_use(run):
    assert banner_address(run.lines) == ("127.0.0.1", run.port)
    (uvicorn_running,) = [r for r in run.records if r["msg"].startswith("Uvicorn running on ")]
    assert f"http://127.0.0.1:{run.port} " in uvicorn_running["msg"]  # where uvicorn really bound


def test_healthz_reports_the_committed_default_model(run):
    assert run.health["status"] == "ok"
    assert run.health["default_model"] == DEFAULT_MODEL_ID and run.health["models"] == 1  # a fresh data dir
    (registered,) = records_with(run.records, msg="default model registered")
    assert registered["model"] == DEFAULT_MODEL_ID and Path(registered["path"]) == REPO / "models" / "default"


def test_docs_and_openapi_are_served(run):
    assert run.docs.status_code == 200 and run.docs.headers["content-type"].startswith("text/html")
    assert "swagger-ui" in run.docs.text and "/openapi.json" in run.docs.text
    assert run.openapi["info"]["title"] == "Mouthpiece"
    assert {"/api/models", "/healthz"} <= set(run.openapi["paths"])


def test_sigterm_shuts_down_gracefully(run):
    assert run.exit_code == 0, "\n".join(run.lines[-20:])
    assert run.shutdown_s < SHUTDOWN_TIMEOUT_S
    messages = [r["msg"] for r in run.records]
    assert "server stopping" in messages and "Application shutdown complete." in messages
    assert messages.index("server stopping") > messages.index("server ready")


def test_every_log_line_is_a_json_record_with_the_base_fields(run):
    records = run.records
    assert len(records) >= 10  # start-up, requests, the session, shutdown
    for record in records:
        assert TIMESTAMP.match(record["ts"]), record
        assert record["level"] in {"debug", "info", "warning", "error", "critical"}, record
        assert isinstance(record["logger"], str) and record["logger"], record
        assert isinstance(record["msg"], str), record
    assert {"uvicorn.error", "mouthpiece.api", "mouthpiece.api.http"} <= {r["logger"] for r in records}


def test_each_request_is_one_structured_http_record(run):
    http_records = records_with(run.records, logger="mouthpiece.api.http", msg="http")
    for record in http_records:
        assert set(record) >= {"method", "path", "status", "ms", "client"}, record
        assert isinstance(record["ms"], (int, float)) and record["ms"] >= 0 and record["client"] == "127.0.0.1"
    requested = {(r["method"], r["path"], r["status"]) for r in http_records}
    assert {("GET", "/docs", 200), ("GET", "/openapi.json", 200), ("POST", "/api/models", 422)} <= requested
    assert ("GET", "/healthz", 200) in requested


def test_a_client_error_is_logged_without_a_traceback(run):
    assert run.garbage_upload.status_code == 422, run.garbage_upload.text
    assert run.garbage_upload.json()["error"]["code"] == "invalid_bundle"
    (record,) = records_with(run.records, logger="mouthpiece.api.http", method="POST", path="/api/models")
    assert record["status"] == 422 and record["level"] == "info" and "exc" not in record
    assert not [r for r in run.records if "exc" in r or r["level"] in ("error", "critical")]
    assert not [line for line in run.lines if "Traceback" in line]


def test_a_websocket_session_is_logged_with_its_outcome(run):
    kinds = run.conversation.messages
    assert kinds[0] == "ready" and kinds[-1] == "end" and "faps" in kinds, kinds
    assert run.conversation.close_code == int(codec.CloseCode.NORMAL)
    (started,) = records_with(run.records, msg="session started")
    assert started["model"] == DEFAULT_MODEL_ID and started["client"].startswith("127.0.0.1:")
    assert started["fap_rate"] > 0 and started["latency_ms"] >= 0
    (ended,) = records_with(run.records, msg="session ended")
    assert ended["result"] == "ok" and ended["model"] == DEFAULT_MODEL_ID and ended["client"] == started["client"]
    assert ended["frames_out"] > 0 and ended["bytes_in"] >= run.conversation.audio_bytes
    assert ended["bytes_out"] > 0 and ended["seconds"] >= 0


# ───────────────────────────── the port from the environment ─────────────────────────────


def test_port_from_the_environment_without_the_flag_and_ctrl_c_stops_it_cleanly(tmp_path):
    port = free_port()
    env = environment_without_mouthpiece_settings(MOUTHPIECE_PORT=str(port))
    with ServeProcess(["--data-dir", str(tmp_path), "--dev"], env) as server:
        health = server.wait_healthy(f"http://127.0.0.1:{port}/")
        exit_code, shutdown_s = server.stop(signal.SIGINT)
    assert health["status"] == "ok" and health["default_model"] == DEFAULT_MODEL_ID
    assert banner_address(server.lines) == ("127.0.0.1", port)  # and the default host
    assert exit_code == 0 and shutdown_s < SHUTDOWN_TIMEOUT_S, server.stderr()
    assert "Traceback" not in server.stderr() and "KeyboardInterrupt" not in server.stderr()
    assert records_with(log_records(server.lines), msg="server stopping")  # every line a record, shutdown included
