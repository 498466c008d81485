"""WebSocket load: K concurrent clients stream real speech at real time into ONE server process.

    .venv/bin/python benchmarks/ws_load.py [--ks 25,50,100,200,300] [--seconds 10] [--bundle B.mpb]
                                           [--engine batch|session|both] [--tick-ms 5]

``--engine`` picks the server's /ws/synthesize engine (``MOUTHPIECE_ENGINE``): ``batch`` = one StreamBatch per
model ticked every ``--tick-ms`` (``MOUTHPIECE_TICK_MS``), ``session`` = one StreamSession per connection;
``both`` runs a fresh server per engine in the same run and prints their rows side by side.

The server runs in a subprocess (``mouthpiece.api.server``) pinned with ``taskset`` to one core (the last one);
the clients run in ``--workers`` processes pinned to the other cores, each one asyncio loop of K/workers
connections (``LoadClient``: websockets' sans-I/O protocol on a raw transport, so that 200+ clients fit in one
core; their own CPU use is printed, "client CPU"). Every client sends ``--chunk-ms`` PCM16 chunks paced at real
time (chunk i leaves at t0 + (i+1)·chunk: the moment that audio would exist at a microphone) and reads its
FapFrames.

Added latency of FAP frame n (depicting sample s = n·period): arrival time minus the send time of the chunk that
completes sample s + algorithmic_latency_samples (Ready), i.e. the time the server took beyond what the
algorithm needs. Arrival is the kernel's receive timestamp of the client socket (SO_TIMESTAMPNS; the client reads one
WebSocket frame at a time, so it is that frame's own arrival even when the client fell behind); "p99 read" is the same with the
time the client process read it, which adds the load generator's own stalls. "loop lag" is the server's own
event-loop lateness over the level (``/healthz``), "floor p99" an idle sleeper on the server's core before it. Frames produced only by the final flush are excluded. CPU per stream = server CPU seconds
(/proc) over the measuring window / (K · window). "Keeps real time" = every client received all frames it should
have by the end of its stream, p99 added latency < 100 ms, and the server used < 95 % of its core.
Target (issue 5): >= 200 streams on one core with p99 added latency <= 20 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import multiprocessing as mp
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

from _common import cpu_seconds, free_port, wait_for_server

REPO = Path(__file__).resolve().parents[1]
SPEECH = REPO.parent / "shared" / "data" / "speech" / "english"
sys.path.insert(0, str(REPO / "server"))


# ───────────────────────────── inputs ─────────────────────────────


def load_speech(sr: int = 16000) -> np.ndarray:
    from mouthpiece.features import load_audio, resample

    parts = []
    for name in ("arctic_a0007.wav", "arctic_a0009.wav", "two_speakers_30s.wav"):
        path = SPEECH / name
        if path.is_file():
            y, file_sr = load_audio(path)
            parts.append(resample(y, file_sr, sr) if file_sr != sr else y)
    if not parts:
        raise SystemExit(f"no speech in {SPEECH}: this benchmark streams real speech")
    y = np.concatenate(parts)
    return np.clip(np.rint(y * 32768.0), -32768, 32767).astype(np.int16)


def build_bundle(path: Path, pcm: np.ndarray, n_states: int) -> Path:
    """A real JointHMM fitted on the speech with FAP tracks made up from its energy (when no model is given)."""
    from mouthpiece.bundle import write_bundle
    from mouthpiece.features import FeatureConfig, mfcc
    from mouthpiece.hmm import JointHMM

    config = FeatureConfig.paper()
    audio = mfcc(pcm[: 16000 * 20].astype(np.float32) / 32768.0, config.sr, config).astype(np.float64)
    e = (audio[:, 0] - audio[:, 0].mean()) / audio[:, 0].std()
    rng = np.random.default_rng(0)
    faps = np.stack([-40 * e, 60 * e, 10 * e + 5 * audio[:, 1], 10 * e - 5 * audio[:, 2]], 1)
    faps += rng.normal(0, 2, faps.shape)
    hmm = JointHMM(n_states=n_states, n_iter=10, random_state=0).fit(np.hstack([audio, faps]))
    return write_bundle(path, hmm=hmm, feature_config=config, fap_ids=[51, 52, 59, 60], n_audio=4,
                        name="ws-load benchmark model", model_id="ws-load")


# ───────────────────────────── server ─────────────────────────────


def start_server(bundle: Path, data_dir: Path, port: int, core: int | None, log: Path, engine: str = "batch",
                 tick_ms: float = 5.0, steady_s: float = 8.5) -> subprocess.Popen:
    env = {**os.environ, "MOUTHPIECE_LOOP_LAG_WINDOW_S": str(steady_s), "MOUTHPIECE_ENGINE": engine, "MOUTHPIECE_TICK_MS": str(tick_ms), "MOUTHPIECE_DEV_MODE": "1", "MOUTHPIECE_MAX_SESSIONS": "5000",
           "MOUTHPIECE_IDLE_TIMEOUT_S": "60", "MOUTHPIECE_LOG_LEVEL": "warning", "MOUTHPIECE_ACCESS_LOG": "0",
           "MOUTHPIECE_CLIENT_DIST_DIR": str(data_dir / "no-client"), "MOUTHPIECE_END_GRACE_S": "0"}
    cmd = [sys.executable, "-m", "mouthpiece.api.server", "--port", str(port), "--data-dir", str(data_dir),
           "--default-model", str(bundle), "--log-level", "warning"]
    if core is not None and shutil.which("taskset"):
        cmd = ["taskset", "-c", str(core), *cmd]
    proc = subprocess.Popen(cmd, env=env, stdout=open(log, "wb"), stderr=subprocess.STDOUT)
    return wait_for_server(proc, f"http://127.0.0.1:{port}/healthz", log)


# ───────────────────────────── clients ─────────────────────────────


SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; SCM_TIMESTAMPNS has the same value
TIMESPEC = struct.Struct("@qq")


def kernel_timestamp(ancdata, realtime_to_monotonic: float) -> float | None:
    """The receive timestamp (SO_TIMESTAMPNS: when the kernel queued the newest segment read) as monotonic s."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= TIMESPEC.size:
            sec, nsec = TIMESPEC.unpack_from(data)
            return sec + nsec * 1e-9 + realtime_to_monotonic
    return None


class LoadClient:
    """One real-time client on websockets' sans-I/O protocol, on its own non-blocking socket.

    A client must cost far less than the server it measures (this machine has two cores: the clients share one):
    the chunks are encoded before the start, each send is one timer callback and one ``send``. Every read asks the
    kernel for its receive timestamp (SO_TIMESTAMPNS), so a FapFrames message is timed when it reached this
    machine's socket, not when this (possibly stalled) process got round to reading it; the read time is kept
    too, and the difference is the clients' own delay. Latencies are computed after the run.
    """

    def __init__(self, uri, messages: list[bytes], first_due: float, chunk_s: float, fap_rate: float) -> None:
        from websockets.client import ClientProtocol

        loop = asyncio.get_running_loop()
        self.loop, self.messages, self.chunk_s, self.fap_rate = loop, messages, chunk_s, fap_rate
        self.uri = uri
        self.first_due = first_due  # loop.time() at which chunk 0 is due
        self.ws = ClientProtocol(uri, max_size=None)
        self.sock: socket.socket | None = None
        self._out = bytearray()
        self.done = loop.create_future()
        self.sent_at = np.zeros(len(messages))
        self.late: list[float] = []
        self.arrivals: list[tuple[float, float, int, int]] = []  # (kernel time, read time, first frame, frames)
        self.ready = None
        self.on_time = 0
        self.ended = False
        self._to_monotonic = time.monotonic() - time.time()
        self._frame_left = 0  # bytes of the WebSocket frame being read that are still to come

    # socket side
    def connect(self) -> None:
        sock = socket.create_connection((self.uri.host, self.uri.port))
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        sock.setblocking(False)
        self.sock = sock
        self.loop.add_reader(sock.fileno(), self._readable)
        self.ws.send_request(self.ws.connect())
        self._flush()

    def _close(self, exc: BaseException | None) -> None:
        if self.sock is None:
            return
        self.loop.remove_reader(self.sock.fileno())
        self.loop.remove_writer(self.sock.fileno())
        self.sock.close()
        self.sock = None
        if not self.done.done():
            if self.ended and exc is None:
                self.done.set_result(None)
            else:
                self.done.set_exception(exc or ConnectionError("server closed the connection early"))

    def _flush(self) -> None:
        for data in self.ws.data_to_send():
            if data:
                self._out += data
        self._write()

    def _write(self) -> None:
        if self.sock is None or not self._out:
            return
        try:
            n = self.sock.send(self._out)
        except BlockingIOError:
            n = 0
        except OSError as exc:
            self._close(exc)
            return
        del self._out[:n]
        if self._out:
            self.loop.add_writer(self.sock.fileno(), self._writable)

    def _writable(self) -> None:
        self.loop.remove_writer(self.sock.fileno())
        self._write()

    def _readable(self) -> None:
        while self.sock is not None:
            try:
                size = self._next_read_size()
                if size == 0:
                    return  # a partial frame header: wait for the rest
                data, ancdata, _, _ = self.sock.recvmsg(size, socket.CMSG_SPACE(TIMESPEC.size))
            except BlockingIOError:
                return
            except OSError as exc:
                self._close(exc)
                return
            if not data:
                self._close(None)
                return
            if self._frame_left:
                self._frame_left -= len(data)
            read_at = time.monotonic()
            self.data_received(data, kernel_timestamp(ancdata, self._to_monotonic) or read_at, read_at)

    def _next_read_size(self) -> int:
        """How much to read so that a read ends at the end of a WebSocket frame (once the handshake is done).

        The kernel's timestamp is that of the newest segment a read touches; reading one frame at a time makes it
        the frame's own arrival even when this process fell behind and several frames are waiting."""
        from websockets.protocol import State

        if self._frame_left:
            return self._frame_left
        if self.ws.state is State.CONNECTING:
            return 1 << 18
        header = self.sock.recv(10, socket.MSG_PEEK)
        if not header:
            return 1 << 18  # end of stream: the read returns b"" and closes
        if len(header) < 2:
            return 0
        length = header[1] & 0x7F  # server frames are not masked
        extra = 2 if length == 126 else 8 if length == 127 else 0
        if len(header) < 2 + extra:
            return 0
        if extra:
            length = int.from_bytes(header[2:2 + extra], "big")
        self._frame_left = 2 + extra + length
        return self._frame_left

    def data_received(self, data: bytes, arrived_at: float, read_at: float) -> None:
        from websockets.frames import Opcode
        from websockets.http11 import Response
        from websockets.protocol import State

        from mouthpiece.wire import codec

        self.ws.receive_data(data)
        for event in self.ws.events_received():
            if isinstance(event, Response):
                if event.status_code != 101:
                    self.done.set_exception(ConnectionError(f"handshake failed: HTTP {event.status_code}"))
                    return
                self._send(codec.encode_message(codec.hello(fap_rate=self.fap_rate)))
                continue
            if event.opcode != Opcode.BINARY:
                continue
            msg = codec.decode_server_message(event.data)
            case = msg.WhichOneof("message")
            if case == "faps":
                self.arrivals.append((arrived_at, read_at, msg.faps.first_frame, msg.faps.n_frames))
            elif case == "ready":
                self.ready = msg.ready
                self.loop.call_at(self.first_due, self._send_chunk, 0)
            elif case == "end":
                self.ended = True
                if self.ws.state is State.OPEN:  # else the server's close frame came in the same read
                    self.ws.send_close()
            elif case == "error":
                self.done.set_exception(RuntimeError(f"server error {msg.error.code}: {msg.error.message}"))
        self._flush()
        if self.ws.state is State.CLOSED:
            self._close(None)

    # the paced sender
    def _send(self, data: bytes) -> None:
        from websockets.protocol import State

        if self.ws.state is not State.OPEN:  # the server ended the connection (an error): nothing more to send
            return
        self.ws.send_binary(data)
        self._flush()

    def _send_chunk(self, i: int) -> None:
        late = self.loop.time() - (self.first_due + i * self.chunk_s)
        if late > 0.001:  # the loop's clock has millisecond resolution
            self.late.append(late)
        self._send(self.messages[i])
        self.sent_at[i] = time.monotonic()
        if i + 1 < len(self.messages):
            self.loop.call_at(self.first_due + (i + 1) * self.chunk_s, self._send_chunk, i + 1)
        else:
            self.loop.call_later(0.2, self._send_end)  # frames whose audio is all sent arrive within this

    def _send_end(self) -> None:
        from mouthpiece.wire import codec

        self.on_time = sum(n for *_, n in self.arrivals)
        self._send(codec.encode_message(codec.end()))

    def result(self, chunk: int) -> dict:
        """Added latency of every frame whose audio was all sent (see the module docstring)."""
        period = self.ready.faps.frame_period_samples
        need = self.ready.algorithmic_latency_samples
        total = len(self.messages) * chunk
        expected = max(0, (total - need) // period + 1) if total >= need else 0
        lat, read = [], []
        for t, t_read, f0, n in self.arrivals:
            frames = np.arange(f0, f0 + n)
            c = -(-(frames * period + need) // chunk) - 1  # the chunk that completes each frame's samples
            ok = c < len(self.messages)
            sent = self.sent_at[c[ok]]
            lat.append(t - sent[sent > 0])
            read.append(t_read - sent[sent > 0])
        lat = np.concatenate(lat) if lat else np.zeros(0)
        read = np.concatenate(read) if read else np.zeros(0)
        return {"lat": lat, "read_lat": read, "late": self.late, "on_time": self.on_time, "expected": expected}


def worker(url, pcm, k, seed, n_chunks, chunk, start_at, fap_rate, out_q):
    try:
        import uvloop

        uvloop.install()
    except ImportError:
        pass
    from websockets.uri import parse_uri

    from mouthpiece.wire import codec

    rng = np.random.default_rng(seed)
    chunk_s = chunk / 16000
    uri = parse_uri(url)

    async def main():
        loop = asyncio.get_running_loop()
        to_loop = loop.time() - time.monotonic()
        clients = []
        for j in range(k):
            offset = int(rng.integers(0, len(pcm) - chunk))
            messages = []
            for i in range(n_chunks):
                o = (offset + i * chunk) % (len(pcm) - chunk)
                messages.append(codec.encode_message(codec.audio_chunk(i, pcm[o:o + chunk])))
            # stagger the clients over one chunk so their sends do not all fall on the same instant
            first_due = start_at + to_loop + chunk_s * (1 + j / max(k, 1))
            clients.append(LoadClient(uri, messages, first_due, chunk_s, fap_rate))
        # No garbage collection while streaming: a full collection of this process (its arrival lists grow with
        # the level) stalled all of its clients at once, and the burst of audio they then sent together cost the
        # server tens of ms to absorb, which no set of independent real clients would do.
        gc.collect()
        gc.freeze()
        gc.disable()
        cpu0 = time.process_time()
        for client in clients:
            client.connect()
            await asyncio.sleep(0)
        outcomes = await asyncio.gather(*(asyncio.wait_for(c.done, n_chunks * chunk_s + 120) for c in clients),
                                        return_exceptions=True)
        cpu = time.process_time() - cpu0
        gc.enable()
        return [o if isinstance(o, BaseException) else c.result(chunk) for c, o in zip(clients, outcomes)], cpu

    results, cpu = asyncio.run(main())
    out_q.put((results, cpu))


def machine_floor(core: int | None, seconds: float = 3.0, period_s: float = 0.005) -> float:
    """The machine's own floor, measured just before a level while the server idles: p99 lateness (ms) of a
    process that does nothing but wake every ``period_s`` on the server's core.

    That is what any process on that core suffers from the machine itself (other tenants' vCPUs, the kernel);
    printed next to the server's added latency so the two can be told apart. (Not during the level: on this
    kernel a second runnable process on the server's core waits for the server's time slice, which would
    measure the probe's competition with the server, and slow the server.)
    """
    q: mp.Queue = mp.Queue()
    probe = mp.Process(target=_sleeper, args=(core, seconds, period_s, q))
    probe.start()
    late = np.asarray(q.get(timeout=seconds + 30))
    probe.join(timeout=10)
    return 1000 * float(np.percentile(late, 99))


def _sleeper(core, seconds, period_s, out_q):
    if core is not None:
        os.sched_setaffinity(0, {core})
    late, t = [], time.monotonic()
    end = t + seconds
    while t < end:
        t += period_s
        delay = t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        late.append(time.monotonic() - t)
    out_q.put(late)


def run_level(url, pcm, k, workers, seconds, chunk_ms, fap_rate, server_pid, client_cores, server_core):
    floor_p99 = machine_floor(server_core)
    chunk = int(16000 * chunk_ms / 1000)
    n_chunks = int(seconds * 1000 / chunk_ms)
    start_at = time.monotonic() + 3.0 + k / 100  # time to encode the chunks and connect everybody
    q: mp.Queue = mp.Queue()
    procs = []
    per = [k // workers + (1 if i < k % workers else 0) for i in range(workers)]
    for i, kk in enumerate(per):
        if kk == 0:
            continue
        p = mp.Process(target=worker, args=(url, pcm, kk, i, n_chunks, chunk, start_at, fap_rate, q))
        p.start()
        if client_cores:
            os.sched_setaffinity(p.pid, client_cores)
        procs.append(p)
    # CPU of the server over the steady part of the stream (after everybody started)
    time.sleep(max(0.0, start_at - time.monotonic() + 0.5))
    c0, t0 = cpu_seconds(server_pid), time.monotonic()
    time.sleep(max(0.5, seconds - 1.5))
    c1, t1 = cpu_seconds(server_pid), time.monotonic()
    # the server's own event-loop lateness over the same steady part (its window is set to that length)
    health = url.replace("ws://", "http://").replace("/ws/synthesize", "/healthz")
    loop_lag = httpx.get(health, timeout=30).json()["loop_lag_ms"]
    results, client_cpu = [], 0.0
    for _ in procs:
        part, cpu = q.get(timeout=seconds + 180)
        results.extend(part)
        client_cpu += cpu
    for p in procs:
        p.join(timeout=30)
    errors = [r for r in results if isinstance(r, BaseException)]
    good = [r for r in results if not isinstance(r, BaseException)]
    lat = np.concatenate([np.asarray(r["lat"]) for r in good]) * 1000 if good else np.zeros(0)
    read = np.concatenate([np.asarray(r["read_lat"]) for r in good]) * 1000 if good else np.zeros(0)
    late = np.concatenate([np.asarray(r["late"]) for r in good]) * 1000 if good else np.zeros(0)
    missing = sum(max(0, r["expected"] - r["on_time"]) for r in good)
    cpu = (c1 - c0) / (t1 - t0)
    return {
        "k": k, "errors": len(errors), "first_error": repr(errors[0])[:200] if errors else "",
        "p50": float(np.percentile(lat, 50)) if lat.size else float("nan"),
        "p99": float(np.percentile(lat, 99)) if lat.size else float("nan"),
        "max": float(lat.max()) if lat.size else float("nan"), "frames": int(lat.size),
        "p99_read": float(np.percentile(read, 99)) if read.size else float("nan"),
        "cpu": cpu, "cpu_per_stream_ms": 1000 * cpu / k, "missing": missing,
        "client_late_p99": float(np.percentile(late, 99)) if late.size else 0.0,
        "client_cpu": client_cpu / (seconds + 1.0),
        "floor_p99": floor_p99, "loop_lag_p99": loop_lag["p99"], "loop_lag_max": loop_lag["max"],
    }


def run_engine(args, engine, bundle, pcm, tmp, server_core, client_cores):
    port = free_port()
    log = tmp / f"server-{engine}.log"
    proc = start_server(bundle, tmp / f"data-{engine}", port, server_core, log, engine=engine, tick_ms=args.tick_ms,
                        steady_s=max(0.5, args.seconds - 1.5))
    url = f"ws://127.0.0.1:{port}/ws/synthesize"
    what = f"engine {engine}" + (f" (tick {args.tick_ms:g} ms)" if engine == "batch" else "")
    print(f"\n{what}: server pid {proc.pid} pinned to core {server_core}; clients: {args.workers} processes on "
          f"cores {sorted(client_cores) or 'any'}; model {bundle}; {args.chunk_ms:g} ms chunks, {args.fap_rate:g} fps, "
          f"{args.seconds:g} s of real speech per client per level", flush=True)
    print(f"{'engine':>8} {'K':>5} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'p99 read':>8} {'server CPU':>10} {'CPU/stream':>11} "
          f"{'frames':>8} {'missing':>8} {'errors':>6} {'client late p99':>15} {'client CPU':>10} {'floor p99':>9} {'loop lag p99/max':>16}  real time?")
    best_rt, best_target = 0, 0
    try:
        # warm-up (not reported): model load, numba/ONNX first calls, allocator; otherwise they land in level 1
        run_level(url, pcm, 8, 1, 3.0, args.chunk_ms, args.fap_rate, proc.pid, client_cores, server_core)
        for k in [int(x) for x in args.ks.split(",")]:
            r = run_level(url, pcm, k, min(args.workers, k), args.seconds, args.chunk_ms, args.fap_rate, proc.pid,
                          client_cores, server_core)
            rt = r["errors"] == 0 and r["missing"] == 0 and r["p99"] < 100 and r["cpu"] < 0.95
            print(f"{engine:>8} {k:>5} {r['p50']:>8.2f} {r['p99']:>8.2f} {r['max']:>8.1f} {r['p99_read']:>8.1f} {100 * r['cpu']:>9.1f}% "
                  f"{r['cpu_per_stream_ms']:>8.2f} ms {r['frames']:>8} {r['missing']:>8} {r['errors']:>6} "
                  f"{r['client_late_p99']:>12.1f} ms {100 * r['client_cpu']:>9.1f}% {r['floor_p99']:>6.1f} ms {r['loop_lag_p99']:>6.1f} / {r['loop_lag_max']:>5.0f} ms  {'yes' if rt else 'NO'} "
                  f"{r['first_error']}"
                  f"  [load {os.getloadavg()[0]:.2f}]", flush=True)
            if rt:
                best_rt = k
                if r["p99"] <= 20:
                    best_target = k
            elif r["errors"] or r["cpu"] >= 0.95:
                break  # saturated: higher K only gets worse
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
    return engine, best_rt, best_target


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--ks", default="25,50,100,200,300,400", help="client counts to try, rising")
    ap.add_argument("--seconds", type=float, default=10.0, help="audio per client per level")
    ap.add_argument("--chunk-ms", type=float, default=40.0)
    ap.add_argument("--fap-rate", type=float, default=25.0)
    ap.add_argument("--workers", type=int, default=1, help="client processes (on the cores the server is not on)")
    ap.add_argument("--bundle", type=Path, help="model bundle (default: models/default, else one is built)")
    ap.add_argument("--states", type=int, default=16, help="states of the built model")
    ap.add_argument("--engine", choices=("batch", "session", "both"), default="both",
                    help="server engine for /ws/synthesize (both: one server per engine, same run)")
    ap.add_argument("--tick-ms", type=float, default=5.0, help="batch engine tick period (the server default)")
    args = ap.parse_args()
    engines = ["session", "batch"] if args.engine == "both" else [args.engine]

    pcm = load_speech()
    tmp = Path(tempfile.mkdtemp(prefix="ws-load-"))
    bundle = args.bundle
    if bundle is None:
        default = REPO / "models" / "default"
        from mouthpiece.api.app import find_default_bundle

        bundle = find_default_bundle(default) if default.exists() else None
    if bundle is None:
        print(f"building a {args.states}-state model on the speech ...", flush=True)
        bundle = build_bundle(tmp / "ws-load.mpb", pcm, args.states)
    ncpu = os.cpu_count() or 1
    server_core = ncpu - 1 if ncpu > 1 else None
    client_cores = set(range(ncpu - 1)) if ncpu > 1 else set()
    if client_cores:  # this process wakes during a level (CPU reading, /healthz): never on the server's core
        os.sched_setaffinity(0, client_cores)
    try:
        load = os.getloadavg()
        print(f"machine: {ncpu} cores, load average before the run {load[0]:.2f} / {load[1]:.2f} / {load[2]:.2f} "
              f"(shared machine: other work on the server's core inflates CPU and latency)", flush=True)
    except OSError:
        pass
    summary = []
    for engine in engines:
        summary.append(run_engine(args, engine, bundle, pcm, tmp, server_core, client_cores))
    print()
    for engine, best_rt, best_target in summary:
        extra = f" (tick {args.tick_ms:g} ms)" if engine == "batch" else ""
        print(f"{engine:>8}{extra}: largest K that keeps real time: {best_rt}; largest K with p99 added latency "
              f"<= 20 ms: {best_target} (target: >= 200 on one core)")
    print("(CPU/stream: server CPU ms per second of streamed audio, i.e. ‰ of a core)")
    shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
