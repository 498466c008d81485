"""Helpers for the classroom server tests (no tests here): a real WebSocket participant and real server
processes (``python -m mouthpiece.api.server``) on free loopback ports."""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Received:
    at: float
    msg: pb.ServerMessage
    size: int


@dataclass
class Participant:
    """One classroom client: Hello → Ready, Join → RoomState, then a reader task collecting everything."""

    url: str
    room: str
    name: str
    role: int = pb.ROLE_STUDENT
    model_id: str = ""
    read: bool = True
    ws: object = None
    ready: pb.Ready | None = None
    state: pb.RoomState | None = None
    received: list[Received] = field(default_factory=list)
    streams: dict[int, codec.FapFormat] = field(default_factory=dict)
    decoders: dict[int, codec.FapDecoder] = field(default_factory=dict)
    frames: dict[int, list[tuple[int, np.ndarray]]] = field(default_factory=dict)
    closed: tuple[int, str] | None = None
    _reader: asyncio.Task | None = None
    _seq: int = 0

    def hello_message(self) -> pb.ClientMessage:
        return codec.hello(model_id=self.model_id, sample_rate=0)

    async def connect(self, **ws_kw) -> Participant:
        import websockets

        self.ws = await websockets.connect(f"{self.url}/ws/classroom/{self.room}", max_size=None, **ws_kw)
        await self.ws.send(codec.encode_message(self.hello_message()))
        self.ready = codec.decode_server_message(await asyncio.wait_for(self.ws.recv(), 30)).ready
        await self.ws.send(codec.encode_message(pb.ClientMessage(join=pb.Join(
            room=self.room, display_name=self.name, role=self.role))))
        msg = codec.decode_server_message(await asyncio.wait_for(self.ws.recv(), 10))
        assert msg.WhichOneof("message") == "room_state", msg
        self.state = msg.room_state
        for p in self.state.participants:
            self._learn(p)
        if self.read:
            self._reader = asyncio.create_task(self._read())
        return self

    @property
    def id(self) -> int:
        return self.state.participant_id

    def _learn(self, p: pb.Participant) -> None:
        if p.HasField("faps") and p.id not in self.streams:
            self.streams[p.id] = codec.FapFormat.from_pb(p.faps)
            self.decoders[p.id] = codec.FapDecoder(self.streams[p.id])
            self.frames[p.id] = []

    async def _read(self) -> None:
        import websockets

        try:
            async for data in self.ws:
                msg = codec.decode_server_message(data)
                self.received.append(Received(time.monotonic(), msg, len(data)))
                case = msg.WhichOneof("message")
                if case == "presence" and msg.presence.event != pb.Presence.EVENT_LEFT:
                    self._learn(msg.presence.participant)
                elif case == "participant_faps":
                    pid = msg.participant_faps.participant
                    decoder = self.decoders.get(pid)
                    if decoder is not None:
                        out = decoder.push(msg.participant_faps.faps)
                        if out is not None:
                            self.frames[pid].append(out)
        except websockets.ConnectionClosed:
            pass
        finally:
            if self.ws.close_code is not None:
                self.closed = (self.ws.close_code, self.ws.close_reason)

    def of(self, case: str) -> list[pb.ServerMessage]:
        return [r.msg for r in self.received if r.msg.WhichOneof("message") == case]

    def presence(self, event: int | None = None) -> list[pb.Presence]:
        return [m.presence for m in self.of("presence") if event is None or m.presence.event == event]

    def audio_from(self, pid: int) -> list[pb.AudioChunk]:
        return [m.participant_audio.audio for m in self.of("participant_audio") if m.participant_audio.participant == pid]

    def fap_values(self, pid: int) -> np.ndarray:
        parts = [v for _, v in self.frames.get(pid, [])]
        return np.vstack(parts) if parts else np.empty((0, 4))

    async def send_audio(self, samples: np.ndarray) -> None:
        await self.ws.send(codec.encode_message(codec.audio_chunk(self._seq, samples)))
        self._seq += 1

    async def stream(self, pcm: np.ndarray, *, chunk: int = 320, speed: float = 1.0) -> int:
        """Send ``pcm`` in chunks paced at ``speed`` × real time; returns the number of chunks."""
        sr = self.ready.sample_rate
        start = time.monotonic()
        n = 0
        for i in range(0, len(pcm), chunk):
            await self.send_audio(pcm[i:i + chunk])
            n += 1
            due = start + (i + chunk) / sr / speed
            delay = due - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
        return n

    async def send(self, msg: pb.ClientMessage) -> None:
        await self.ws.send(codec.encode_message(msg))

    async def leave(self) -> None:
        await self.send(pb.ClientMessage(leave=pb.Leave()))
        await self.wait_closed()

    async def wait_closed(self, timeout: float = 10.0) -> None:
        if self._reader is not None:
            await asyncio.wait_for(asyncio.shield(self._reader), timeout)
        else:
            await asyncio.wait_for(self.ws.wait_closed(), timeout)
            self.closed = (self.ws.close_code, self.ws.close_reason)

    async def close(self) -> None:
        if self.ws is not None:
            await self.ws.close()
        if self._reader is not None:
            self._reader.cancel()
            try:
                await self._reader
            except (asyncio.CancelledError, Exception):
                pass


async def eventually(predicate, timeout: float = 10.0, what: str = "condition", step: float = 0.02) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not reached within {timeout} s")
        await asyncio.sleep(step)


class SilentClient:
    """A classroom participant over a raw TCP socket with a tiny receive buffer that, after Hello and Join,
    never reads again: the server's sends to it block once the kernel buffers are full."""

    def __init__(self, port: int, room: str, name: str) -> None:
        import base64
        import os as _os

        self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 2048)
        self.sock.connect(("127.0.0.1", port))
        key = base64.b64encode(_os.urandom(16)).decode()
        self.sock.sendall((f"GET /ws/classroom/{room} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\nUpgrade: websocket\r\n"
                           f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
                           ).encode())
        head = b""
        while b"\r\n\r\n" not in head:
            head += self.sock.recv(1)
        assert head.startswith(b"HTTP/1.1 101"), head
        self._send(codec.encode_message(codec.hello(sample_rate=0)))
        self._send(codec.encode_message(pb.ClientMessage(join=pb.Join(room=room, display_name=name,
                                                                      role=pb.ROLE_STUDENT))))

    def _send(self, payload: bytes) -> None:
        import os as _os

        assert len(payload) < 126
        mask = _os.urandom(4)
        body = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self.sock.sendall(bytes([0x82, 0x80 | len(payload)]) + mask + body)

    def close(self) -> None:
        self.sock.close()


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """``python -m mouthpiece.api.server --dev`` in a subprocess on a free loopback port."""

    def __init__(self, *, data_dir: Path, default_model: Path, env: dict[str, str] | None = None,
                 log_path: Path | None = None) -> None:
        self.port = free_port()
        self.data_dir = data_dir
        self.default_model = default_model
        self.env = {**os.environ, "MOUTHPIECE_LOG_LEVEL": "warning",
                    **(env or {})}
        self.env.pop("MOUTHPIECE_API_TOKEN", None)
        self.log_path = log_path or data_dir / "server.log"
        self.proc: subprocess.Popen | None = None

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}"

    def start(self) -> ServerProcess:
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self._log = open(self.log_path, "wb")
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "mouthpiece.api.server", "--host", "127.0.0.1", "--port", str(self.port),
             "--dev", "--data-dir", str(self.data_dir), "--default-model", str(self.default_model)],
            env=self.env, stdout=self._log, stderr=subprocess.STDOUT, cwd=REPO)
        return self

    def wait_ready(self, timeout: float = 90.0) -> ServerProcess:
        import httpx

        deadline = time.monotonic() + timeout
        while True:
            if self.proc.poll() is not None:
                raise RuntimeError(f"server on port {self.port} exited with {self.proc.returncode}:\n"
                                   + self.log_path.read_text(errors="replace")[-3000:])
            try:
                if httpx.get(f"{self.http}/api/rooms", timeout=1.0).status_code == 200:
                    return self
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                raise TimeoutError(f"server on port {self.port} not ready within {timeout} s:\n"
                                   + self.log_path.read_text(errors="replace")[-3000:])
            time.sleep(0.1)

    def rooms(self, room: str | None = None) -> dict:
        import httpx

        return httpx.get(f"{self.http}/api/rooms" + (f"/{room}" if room else ""), timeout=5).json()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if getattr(self, "_log", None):
            self._log.close()
