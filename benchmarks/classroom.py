"""Classroom load: R rooms × (1 speaker + L listeners) against one server instance, then against two instances
joined through Redis. Speakers stream real speech paced at real time; every listener receives the speaker's
audio and FAP frames.

    .venv/bin/python benchmarks/classroom.py [--rooms 20 --listeners 30] [--seconds 20] [--small]
                                             [--redis-url redis://127.0.0.1:6379/0] [--bundle B]
                                             [--opus 24] [--fap-batch-ms 200]

``--opus KBPS``: speakers send Opus packets (PyAV's libopus, CELT lowdelay, CBR, 20 ms: what the browser sends)
instead of PCM16; the server decodes every speaker before synthesis and relays the packets untouched.
``--fap-batch-ms``: every listener's Hello.fap_batch_ms (the FAP batching it receives).

Printed per scenario: server CPU (cores, all instances; plus Redis when used), p50/p99 added latency of
relayed audio (chunk arrives at a listener − the speaker sent it) and of FAP frames (frame for sample t arrives
− audio up to t + the algorithmic latency was sent), for listeners on the speaker's instance and on the other
one, bytes/s per listener (down) and per speaker (up), drops. Two listeners per room ("probes": one on the
speaker's instance, one on the other) parse every message and measure latency; the others read their sockets
raw and only count bytes, so the client side stays cheap while the server still frames and sends every
message to every listener. The clients run in worker processes on the same machine and compete with the
servers for its cores: read the figures with that in mind.
"""

from __future__ import annotations

import argparse
import asyncio
import multiprocessing as mp
import os
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import numpy as np

from _common import cpu_seconds, free_port, wait_for_server

REPO = Path(__file__).resolve().parents[1]
SPEECH = REPO.parent / "shared" / "data" / "speech" / "english"
SERVER_CORES = ""


def load_speech() -> np.ndarray:
    from mouthpiece.features import load_audio, resample

    parts = []
    for name in ("arctic_a0007.wav", "arctic_a0009.wav"):
        path = SPEECH / name
        if path.is_file():
            y, sr = load_audio(path)
            parts.append(resample(y, sr, 16000) if sr != 16000 else y)
    if not parts:  # a generated voiced signal on a machine without the data
        t = np.arange(16000 * 4) / 16000
        env = np.clip(np.sin(2 * np.pi * 2.3 * t), 0, None) ** 2
        parts = [0.2 * env * sum(np.sin(2 * np.pi * f * t) / k for k, f in enumerate((140, 280, 420, 700), 1))]
    y = np.concatenate(parts)
    return np.clip(np.rint(y * 32767), -32768, 32767).astype(np.int16)


def redis_pid(url: str) -> int | None:
    import redis

    try:
        return int(redis.Redis.from_url(url, socket_timeout=1).info("server")["process_id"])
    except Exception:  # noqa: BLE001
        return None


def start_server(port: int, data_dir: Path, bundle: Path | None, env_extra: dict, log: Path) -> subprocess.Popen:
    env = {**os.environ, "MOUTHPIECE_DEV_MODE": "1", "MOUTHPIECE_MAX_SESSIONS": "10000",
           "MOUTHPIECE_LOG_LEVEL": "warning", "MOUTHPIECE_ACCESS_LOG": "0",
           "MOUTHPIECE_ROOM_MAX_PARTICIPANTS": "1000", **env_extra}
    env.pop("MOUTHPIECE_API_TOKEN", None)
    cmd = [sys.executable, "-m", "mouthpiece.api.server", "--port", str(port), "--data-dir", str(data_dir),
           "--log-level", "warning"]
    if SERVER_CORES:  # "one core": the server process pinned (taskset), the clients on the rest
        cmd = ["taskset", "-c", SERVER_CORES, *cmd]
    if bundle is not None:
        cmd += ["--default-model", str(bundle)]
    proc = subprocess.Popen(cmd, env=env, stdout=open(log, "wb"), stderr=subprocess.STDOUT)
    return wait_for_server(proc, f"http://127.0.0.1:{port}/api/rooms", log)


# ───────────────────────────── clients (worker processes) ─────────────────────────────


async def bulk_listener(url: str, room: str, name: str, t_measure: float, stop: asyncio.Event, out: list,
                        fap_batch_ms: float = 0.0) -> None:
    """A listener that reads its socket as fast as it can and only counts bytes (no WebSocket parsing): the
    server still frames and sends every message to it, the client costs next to nothing."""
    import base64

    from mouthpiece.wire import codec
    from mouthpiece.wire import stream_pb2 as pb

    host, port = url.removeprefix("ws://").split(":")
    reader, writer = await asyncio.open_connection(host, int(port))
    key = base64.b64encode(os.urandom(16)).decode()
    writer.write((f"GET /ws/classroom/{room} HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\n"
                  f"Connection: Upgrade\r\nSec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n").encode())
    await reader.readuntil(b"\r\n\r\n")
    for msg in (codec.hello(sample_rate=0, fap_rate=25.0, fap_batch_ms=fap_batch_ms),
                pb.ClientMessage(join=pb.Join(room=room, display_name=name, role=pb.ROLE_STUDENT))):
        payload = codec.encode_message(msg)
        mask = os.urandom(4)
        writer.write(bytes([0x82, 0x80 | len(payload)]) + mask + bytes(b ^ mask[i % 4] for i, b in enumerate(payload)))
    await writer.drain()
    down = 0
    try:
        while not stop.is_set():
            try:
                data = await asyncio.wait_for(reader.read(1 << 16), 0.5)
            except TimeoutError:
                continue
            if not data:
                break
            if time.monotonic() >= t_measure:
                down += len(data)
    finally:
        out.append(down)
        writer.transport.abort()


async def run_room(room: str, speaker_url: str, listener_urls: list[str], pcm: np.ndarray, offset: int,
                   seconds: float, chunk: int, start_at: float, warmup_s: float, probes: int = 2,
                   packets: list[bytes] | None = None, fap_batch_ms: float = 0.0) -> dict:
    from websockets.asyncio.client import connect

    from mouthpiece.wire import codec
    from mouthpiece.wire import stream_pb2 as pb

    encoding = pb.SAMPLE_ENCODING_OPUS if packets else pb.SAMPLE_ENCODING_PCM16LE
    hello = codec.encode_message(codec.hello(sample_rate=0, fap_rate=25.0, fap_batch_ms=fap_batch_ms))
    speaker_hello = codec.encode_message(codec.hello(sample_rate=0, fap_rate=25.0, encoding=encoding))
    n_chunks = int(seconds * 16000 / chunk)
    sent_at = np.full(n_chunks, np.nan)
    result = {"audio_lat": {"local": [], "remote": []}, "fap_lat": {"local": [], "remote": []},
              "down_bytes": [], "up_bytes": 0, "errors": 0, "audio_got": [], "expected_audio": n_chunks}

    async def join(url: str, name: str, first: bytes = hello):
        ws = await connect(f"{url}/ws/classroom/{room}", max_size=None, compression=None)
        await ws.send(first)
        ready = codec.decode_server_message(await ws.recv()).ready
        await ws.send(codec.encode_message(pb.ClientMessage(join=pb.Join(
            room=room, display_name=name, role=pb.ROLE_STUDENT))))
        state = codec.decode_server_message(await ws.recv()).room_state
        return ws, ready, state

    speaker, ready, sstate = await join(speaker_url, "speaker", speaker_hello)
    latency_samples = ready.algorithmic_latency_samples
    period = ready.faps.frame_period_samples
    probe_urls = listener_urls[:probes]
    listeners = [await join(u, f"probe{i}") for i, u in enumerate(probe_urls)]
    stop = asyncio.Event()
    bulk_down: list[int] = []
    bulk = [asyncio.create_task(bulk_listener(u, room, f"l{i}", start_at + warmup_s, stop, bulk_down, fap_batch_ms))
            for i, u in enumerate(listener_urls[probes:])]

    async def drain_speaker():
        async for _ in speaker:  # own FapFrames and presence
            pass

    async def listen(ws, where: str):
        got, down = 0, 0
        t_measure = start_at + warmup_s
        try:
            async for data in ws:
                now = time.monotonic()
                down += len(data) if now >= t_measure else 0
                msg = pb.ServerMessage.FromString(data)
                case = msg.WhichOneof("message")
                if case == "participant_audio":
                    j = msg.participant_audio.audio.sequence
                    got += 1
                    if now >= t_measure and j < n_chunks and not np.isnan(sent_at[j]):
                        result["audio_lat"][where].append(now - sent_at[j])
                    if j == n_chunks - 1:
                        break
                elif case == "participant_faps" and now >= t_measure:
                    f = msg.participant_faps.faps
                    if f.n_frames:
                        last = f.first_frame + f.n_frames - 1
                        need = last * period + latency_samples
                        j = max(0, -(-need // chunk) - 1)
                        if j < n_chunks and not np.isnan(sent_at[j]):
                            result["fap_lat"][where].append(now - sent_at[j])
        except Exception:  # noqa: BLE001
            result["errors"] += 1
        finally:
            result["audio_got"].append(got)
            result["down_bytes"].append(down)

    tasks = [asyncio.create_task(listen(ws, "local" if url == speaker_url else "remote"))
             for (ws, _, _), url in zip(listeners, probe_urls)]
    drainer = asyncio.create_task(drain_speaker())
    await asyncio.sleep(max(0.0, start_at - time.monotonic()))
    up = 0
    for j in range(n_chunks):
        due = start_at + j * chunk / 16000
        delay = due - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        if packets:
            data = codec.encode_message(codec.audio_chunk(j, packets[(offset // chunk + j) % len(packets)]))
        else:
            i0 = (offset + j * chunk) % (len(pcm) - chunk)
            data = codec.encode_message(codec.audio_chunk(j, pcm[i0:i0 + chunk]))
        sent_at[j] = time.monotonic()
        await speaker.send(data)
        if sent_at[j] >= start_at + warmup_s:
            up += len(data)
    result["up_bytes"] = up
    try:
        await asyncio.wait_for(asyncio.gather(*tasks), timeout=10)
    except TimeoutError:
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    stop.set()
    await asyncio.gather(*bulk, return_exceptions=True)
    result["down_bytes"].extend(bulk_down)
    drainer.cancel()
    for ws, _, _ in listeners:
        await ws.close()
    await speaker.close()
    return result


def worker(rooms: list[tuple], pcm, seconds, chunk, start_at, warmup_s, out_q, packets=None, fap_batch_ms=0.0) -> None:
    try:
        import uvloop

        uvloop.install()
    except ImportError:
        pass

    async def main():
        return await asyncio.gather(*[run_room(*r, pcm, i * 977, seconds, chunk, start_at + 0.004 * i, warmup_s,
                                               packets=packets, fap_batch_ms=fap_batch_ms)
                                      for i, r in enumerate(rooms)], return_exceptions=True)

    out_q.put([r if not isinstance(r, BaseException) else repr(r) for r in asyncio.run(main())])


def scenario(name: str, urls: list[str], pids: list[int], extra_pids: list[int], args, pcm) -> dict:
    chunk = int(16 * args.opus_frame_ms) if args.opus else int(16000 * args.chunk_ms / 1000)
    packets = None
    if args.opus:
        from mouthpiece.wire import opus

        packets = opus.encode_opus(pcm, 16000, bitrate=args.opus * 1000, application="lowdelay",
                                   frame_ms=args.opus_frame_ms)
    rooms = []
    for r in range(args.rooms):
        room = f"bench-{uuid.uuid4().hex[:6]}-{r}"
        speaker_url = urls[r % len(urls)]
        listener_urls = [urls[(r + i) % len(urls)] for i in range(args.listeners)]
        rooms.append((room, speaker_url, listener_urls))
    start_at = time.monotonic() + 3.0 + args.rooms * args.listeners / 150
    q: mp.Queue = mp.Queue()
    procs = []
    for w in range(args.workers):
        part = rooms[w::args.workers]
        if part:
            p = mp.Process(target=worker, args=(part, pcm, args.seconds, chunk, start_at, args.warmup, q, packets,
                                                args.fap_batch_ms))
            p.start()
            procs.append(p)
    time.sleep(max(0.0, start_at + args.warmup - time.monotonic()))
    all_pids = pids + extra_pids
    c0, t0 = [cpu_seconds(p) for p in all_pids], time.monotonic()
    time.sleep(max(1.0, args.seconds - args.warmup - 0.5))
    c1, t1 = [cpu_seconds(p) for p in all_pids], time.monotonic()
    results = []
    for _ in procs:
        results.extend(q.get(timeout=args.seconds + 300))
    for p in procs:
        p.join(timeout=30)
    errors = [r for r in results if isinstance(r, str)]
    good = [r for r in results if not isinstance(r, str)]
    cpu = [(b - a) / (t1 - t0) for a, b in zip(c0, c1)]
    measured = args.seconds - args.warmup

    def pct(values, q):
        return float(np.percentile(values, q) * 1000) if len(values) else float("nan")

    out = {"name": name, "rooms": args.rooms, "listeners": args.listeners, "errors": len(errors),
           "first_error": errors[0][:200] if errors else "", "server_cpu": sum(cpu[:len(pids)]),
           "extra_cpu": sum(cpu[len(pids):]), "client_errors": sum(r["errors"] for r in good)}
    for kind in ("audio_lat", "fap_lat"):
        for where in ("local", "remote"):
            vals = np.concatenate([np.asarray(r[kind][where]) for r in good]) if good else np.zeros(0)
            out[f"{kind}_{where}"] = (pct(vals, 50), pct(vals, 99), int(vals.size))
    down = np.concatenate([np.asarray(r["down_bytes"]) for r in good]) if good else np.zeros(0)
    got = np.concatenate([np.asarray(r["audio_got"]) for r in good]) if good else np.zeros(0)
    out["down_Bps"] = float(down.mean() / measured) if down.size else float("nan")
    out["up_Bps"] = float(np.mean([r["up_bytes"] for r in good]) / measured) if good else float("nan")
    expected = good[0]["expected_audio"] if good else 0
    out["audio_received"] = float(got.mean() / expected) if expected and got.size else float("nan")
    return out


def room_drops(urls: list[str]) -> int:
    import httpx

    total = 0
    for url in urls:
        data = httpx.get(url.replace("ws://", "http://") + "/api/rooms", timeout=5).json()
        for room in data["rooms"].values():
            total += sum(p.get("dropped", 0) for p in room["participants"])
    return total


def report(r: dict) -> None:
    def fmt(t):
        return f"{t[0]:6.1f} / {t[1]:6.1f} ms (n={t[2]})" if t[2] else "      —"
    print(f"\n== {r['name']}: {r['rooms']} rooms × (1 speaker + {r['listeners']} listeners) ==")
    print(f"  server CPU            {r['server_cpu']:.2f} cores" + (f"   (+ Redis {r['extra_cpu']:.2f})"
                                                                   if r["extra_cpu"] else ""))
    print(f"  audio p50/p99 added   same instance {fmt(r['audio_lat_local'])}   other {fmt(r['audio_lat_remote'])}")
    print(f"  FAP   p50/p99 added   same instance {fmt(r['fap_lat_local'])}   other {fmt(r['fap_lat_remote'])}")
    print(f"  per listener down     {r['down_Bps'] / 1000:.1f} kB/s ({r['down_Bps'] * 8 / 1000:.0f} kbit/s);"
          f"  per speaker up {r['up_Bps'] / 1000:.1f} kB/s")
    print(f"  audio chunks received {100 * r['audio_received']:.1f} %   dropped at server queues {r.get('drops', 0)}"
          f"   errors {r['errors']}+{r['client_errors']} {r['first_error']}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rooms", type=int, default=20)
    ap.add_argument("--listeners", type=int, default=30)
    ap.add_argument("--small", action="store_true", help="scale down to 5 rooms × 10 listeners")
    ap.add_argument("--seconds", type=float, default=20.0, help="audio per speaker per scenario")
    ap.add_argument("--warmup", type=float, default=3.0, help="seconds not measured at the start")
    ap.add_argument("--chunk-ms", type=float, default=40.0)
    ap.add_argument("--workers", type=int, default=2, help="client processes")
    ap.add_argument("--redis-url", default="redis://127.0.0.1:6379/0")
    ap.add_argument("--bundle", type=Path, help="model (default: models/default)")
    ap.add_argument("--only", choices=["one", "two"], help="run one scenario only")
    ap.add_argument("--server-cores", default="", help="pin each server to these cores (taskset -c), e.g. 0")
    ap.add_argument("--opus", type=int, default=0, help="speakers send Opus at this many kbit/s (0: PCM16)")
    ap.add_argument("--opus-frame-ms", type=int, default=20, choices=[20, 40, 60], help="Opus packet duration")
    ap.add_argument("--fap-batch-ms", type=float, default=0.0, help="every listener's Hello.fap_batch_ms")
    args = ap.parse_args()
    if args.small:
        args.rooms, args.listeners = 5, 10
    global SERVER_CORES
    SERVER_CORES = args.server_cores
    pcm = load_speech()
    tmp = Path(tempfile.mkdtemp(prefix="mouthpiece-classroom-"))
    voice = f"Opus {args.opus} kbit/s in {args.opus_frame_ms} ms packets" if args.opus else f"PCM16 in {args.chunk_ms:g} ms chunks"
    print(f"classroom benchmark: {args.rooms} rooms × (1 + {args.listeners}), {args.seconds:g} s of speech per "
          f"speaker, {voice}, FAPs at 25 fps in {args.fap_batch_ms:g} ms batches; {os.cpu_count()} cores shared "
          f"by servers and {args.workers} client processes")
    results = []
    if args.only in (None, "one"):
        port = free_port()
        proc = start_server(port, tmp / "one", args.bundle, {}, tmp / "one.log")
        try:
            urls = [f"ws://127.0.0.1:{port}"]
            r = scenario("one instance (memory://)", urls, [proc.pid], [], args, pcm)
            r["drops"] = room_drops(urls)
            report(r)
            results.append(r)
        finally:
            proc.terminate()
            proc.wait(timeout=20)
    if args.only in (None, "two"):
        rpid = redis_pid(args.redis_url)
        if rpid is None:
            print(f"\n(no Redis at {args.redis_url}: two-instance scenario skipped)")
        else:
            prefix = f"bench:{uuid.uuid4().hex[:6]}:"
            env = {"MOUTHPIECE_REDIS_URL": args.redis_url, "MOUTHPIECE_ROOM_REDIS_PREFIX": prefix}
            ports = [free_port(), free_port()]
            procs = [start_server(p, tmp / f"two-{i}", args.bundle, env, tmp / f"two-{i}.log")
                     for i, p in enumerate(ports)]
            try:
                urls = [f"ws://127.0.0.1:{p}" for p in ports]
                extra = [rpid] if Path(f"/proc/{rpid}/stat").exists() else []
                r = scenario("two instances + Redis", urls, [p.pid for p in procs], extra, args, pcm)
                r["drops"] = room_drops(urls)
                report(r)
                results.append(r)
            finally:
                for p in procs:
                    p.terminate()
                for p in procs:
                    p.wait(timeout=20)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
