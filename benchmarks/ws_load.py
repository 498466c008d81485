"""WebSocket load: K concurrent clients stream real speech at real time into ONE server process.

    .venv/bin/python benchmarks/ws_load.py [--ks 25,50,100,200,300] [--seconds 10] [--bundle B.mpb]
                                           [--engine batch|session|both] [--tick-ms 20]

``--engine`` picks the server's /ws/synthesize engine (``MOUTHPIECE_ENGINE``): ``batch`` = one StreamBatch per
model ticked every ``--tick-ms`` (``MOUTHPIECE_TICK_MS``), ``session`` = one StreamSession per connection;
``both`` runs a fresh server per engine in the same run and prints their rows side by side.

The server runs in a subprocess (``mouthpiece.api.server``) pinned with ``taskset`` to one core (the last one);
the clients run in ``--workers`` processes pinned to the other cores, each an asyncio loop of K/workers
connections. Every client sends ``--chunk-ms`` PCM16 chunks paced at real time (chunk i leaves at
t0 + (i+1)·chunk: the moment that audio would exist at a microphone) and reads its FapFrames.

Added latency of FAP frame n (depicting sample s = n·period): arrival time minus the send time of the chunk that
completes sample s + algorithmic_latency_samples (Ready), i.e. the time the server took beyond what the
algorithm needs. Frames produced only by the final flush are excluded. CPU per stream = server CPU seconds
(/proc) over the measuring window / (K · window). "Keeps real time" = every client received all frames it should
have by the end of its stream, p99 added latency < 100 ms, and the server used < 95 % of its core.
Target (issue 5): >= 200 streams on one core with p99 added latency <= 20 ms.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import multiprocessing as mp
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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
                 tick_ms: float = 20.0) -> subprocess.Popen:
    env = {**os.environ, "MOUTHPIECE_ENGINE": engine, "MOUTHPIECE_TICK_MS": str(tick_ms), "MOUTHPIECE_DEV_MODE": "1", "MOUTHPIECE_MAX_SESSIONS": "5000",
           "MOUTHPIECE_IDLE_TIMEOUT_S": "60", "MOUTHPIECE_LOG_LEVEL": "warning", "MOUTHPIECE_ACCESS_LOG": "0",
           "MOUTHPIECE_CLIENT_DIST_DIR": str(data_dir / "no-client"), "MOUTHPIECE_END_GRACE_S": "0"}
    cmd = [sys.executable, "-m", "mouthpiece.api.server", "--port", str(port), "--data-dir", str(data_dir),
           "--default-model", str(bundle), "--log-level", "warning"]
    if core is not None and shutil.which("taskset"):
        cmd = ["taskset", "-c", str(core), *cmd]
    proc = subprocess.Popen(cmd, env=env, stdout=open(log, "wb"), stderr=subprocess.STDOUT)
    return wait_for_server(proc, f"http://127.0.0.1:{port}/healthz", log)


# ───────────────────────────── clients ─────────────────────────────


async def one_client(url: str, pcm: np.ndarray, offset: int, n_chunks: int, chunk: int, start_at: float,
                     fap_rate: float) -> dict:
    from websockets.asyncio.client import connect

    from mouthpiece.wire import codec

    chunk_s = chunk / 16000
    sent_at = np.zeros(n_chunks)
    lat: list[float] = []
    late: list[float] = []
    state = {"frames": 0, "expected": 0, "ready": None}
    async with connect(url, max_size=None, compression=None, open_timeout=60) as ws:
        await ws.send(codec.encode_message(codec.hello(fap_rate=fap_rate)))
        ready = codec.decode_server_message(await ws.recv()).ready
        period = ready.faps.frame_period_samples
        need = ready.algorithmic_latency_samples
        total = n_chunks * chunk
        # frames that must be final before the End (their sample + latency within the audio sent)
        state["expected"] = max(0, (total - need) // period + 1) if total >= need else 0

        async def reader():
            async for data in ws:
                now = time.monotonic()
                msg = codec.decode_server_message(data)
                if msg.WhichOneof("message") != "faps":
                    continue
                f0, n = msg.faps.first_frame, msg.faps.n_frames
                for i in range(n):
                    s = (f0 + i) * period + need  # samples needed for this frame
                    c = math.ceil(s / chunk) - 1  # the chunk that completes them
                    if c < n_chunks and sent_at[c] > 0:
                        lat.append(now - sent_at[c])
                state["frames"] += n

        task = asyncio.create_task(reader())
        loop_t0 = start_at
        for i in range(n_chunks):
            due = loop_t0 + (i + 1) * chunk_s
            delay = due - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
            else:
                late.append(-delay)
            o = (offset + i * chunk) % (len(pcm) - chunk)
            await ws.send(codec.encode_message(codec.audio_chunk(i, pcm[o:o + chunk])))
            sent_at[i] = time.monotonic()
        await asyncio.sleep(0.2)  # frames whose audio is all sent arrive within this
        on_time = state["frames"]
        await ws.send(codec.encode_message(codec.end()))
        await asyncio.wait_for(task, 60)
    return {"lat": lat, "late": late, "on_time": on_time, "expected": state["expected"]}


def worker(url, pcm, k, seed, n_chunks, chunk, start_at, fap_rate, out_q):
    try:
        import uvloop

        uvloop.install()
    except ImportError:
        pass
    rng = np.random.default_rng(seed)
    chunk_s = chunk / 16000

    async def main():
        # stagger the clients over one chunk so their sends do not all fall on the same instant
        tasks = [one_client(url, pcm, int(rng.integers(0, len(pcm) - chunk)), n_chunks, chunk,
                            start_at + chunk_s * j / max(k, 1), fap_rate) for j in range(k)]
        return await asyncio.gather(*tasks, return_exceptions=True)

    results = asyncio.run(main())
    out_q.put(results)


def run_level(url, pcm, k, workers, seconds, chunk_ms, fap_rate, server_pid, client_cores):
    chunk = int(16000 * chunk_ms / 1000)
    n_chunks = int(seconds * 1000 / chunk_ms)
    start_at = time.monotonic() + 2.0 + k / 200  # time to connect everybody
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
    results = []
    for _ in procs:
        results.extend(q.get(timeout=seconds + 180))
    for p in procs:
        p.join(timeout=30)
    errors = [r for r in results if isinstance(r, BaseException)]
    good = [r for r in results if not isinstance(r, BaseException)]
    lat = np.concatenate([np.asarray(r["lat"]) for r in good]) * 1000 if good else np.zeros(0)
    late = np.concatenate([np.asarray(r["late"]) for r in good]) * 1000 if good else np.zeros(0)
    missing = sum(max(0, r["expected"] - r["on_time"]) for r in good)
    cpu = (c1 - c0) / (t1 - t0)
    return {
        "k": k, "errors": len(errors), "first_error": repr(errors[0])[:200] if errors else "",
        "p50": float(np.percentile(lat, 50)) if lat.size else float("nan"),
        "p99": float(np.percentile(lat, 99)) if lat.size else float("nan"),
        "max": float(lat.max()) if lat.size else float("nan"), "frames": int(lat.size),
        "cpu": cpu, "cpu_per_stream_ms": 1000 * cpu / k, "missing": missing,
        "client_late_p99": float(np.percentile(late, 99)) if late.size else 0.0,
    }


def run_engine(args, engine, bundle, pcm, tmp, server_core, client_cores):
    port = free_port()
    log = tmp / f"server-{engine}.log"
    proc = start_server(bundle, tmp / f"data-{engine}", port, server_core, log, engine=engine, tick_ms=args.tick_ms)
    url = f"ws://127.0.0.1:{port}/ws/synthesize"
    what = f"engine {engine}" + (f" (tick {args.tick_ms:g} ms)" if engine == "batch" else "")
    print(f"\n{what}: server pid {proc.pid} pinned to core {server_core}; clients: {args.workers} processes on "
          f"cores {sorted(client_cores) or 'any'}; model {bundle}; {args.chunk_ms:g} ms chunks, {args.fap_rate:g} fps, "
          f"{args.seconds:g} s of real speech per client per level", flush=True)
    print(f"{'engine':>8} {'K':>5} {'p50 ms':>8} {'p99 ms':>8} {'max ms':>8} {'server CPU':>10} {'CPU/stream':>11} "
          f"{'frames':>8} {'missing':>8} {'errors':>6} {'client late p99':>15}  real time?")
    best_rt, best_target = 0, 0
    try:
        # warm-up (not reported): model load, numba/ONNX first calls, allocator; otherwise they land in level 1
        run_level(url, pcm, 8, 1, 3.0, args.chunk_ms, args.fap_rate, proc.pid, client_cores)
        for k in [int(x) for x in args.ks.split(",")]:
            r = run_level(url, pcm, k, min(args.workers, k), args.seconds, args.chunk_ms, args.fap_rate, proc.pid,
                          client_cores)
            rt = r["errors"] == 0 and r["missing"] == 0 and r["p99"] < 100 and r["cpu"] < 0.95
            print(f"{engine:>8} {k:>5} {r['p50']:>8.2f} {r['p99']:>8.2f} {r['max']:>8.1f} {100 * r['cpu']:>9.1f}% "
                  f"{r['cpu_per_stream_ms']:>8.2f} ms {r['frames']:>8} {r['missing']:>8} {r['errors']:>6} "
                  f"{r['client_late_p99']:>12.1f} ms  {'yes' if rt else 'NO'} {r['first_error']}"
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
    ap.add_argument("--workers", type=int, default=3, help="client processes")
    ap.add_argument("--bundle", type=Path, help="model bundle (default: models/default, else one is built)")
    ap.add_argument("--states", type=int, default=16, help="states of the built model")
    ap.add_argument("--engine", choices=("batch", "session", "both"), default="both",
                    help="server engine for /ws/synthesize (both: one server per engine, same run)")
    ap.add_argument("--tick-ms", type=float, default=20.0, help="batch engine tick period")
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
