"""Bytes per second on the wire, per stream and direction, for the Mouthpiece protocol (proto/).

    .venv/bin/python benchmarks/bandwidth.py [--seconds 60]

Server → client: FapFrames for 4 FAPs (51, 52, 59, 60) at 25 and 100 fps, batched 40 / 80 / 200 ms per
message, each message = WebSocket frame header (2 bytes below 126 payload bytes; server frames are not
masked) + ServerMessage envelope + FapFrames, coded by mouthpiece.wire.codec exactly as the server sends it.
Trajectories: (a) real lip tracks — Haskins EMA lip coils (../shared/data/ema/haskins: UL, LL and the
mouth-corner coil ML, vertical axis, 100 Hz), displacement from the first frame in FAPU with an assumed
MNS0 = 30 mm; (b) synthetic syllable-rate lip openings (3-6 per second, 80-300 FAPU), slow corner motion
and white tracker noise (sigma 3 FAPU), 60 s. Client → server: PCM16 16 kHz AudioChunks of 20 / 40 / 100 ms
(+ 6-byte masked WebSocket client header). Not counted: TCP/IP/TLS headers (~40-60 bytes per packet; with
Nagle/delayed ACKs and 200 ms batching that is ~2-3 kbit/s more on a real network, the same for any
payload coding), the one-off Hello/Ready.

Measured on a live socket (``--live``, and ``tests/test_bandwidth.py`` with the same function): a real server
(``mouthpiece.api.server``, the session engine: a pushed chunk yields its frames at once, so unpaced streaming
gives the messages of real time) with the default model, a client streaming real speech through a TCP proxy
that counts every byte of the WebSocket stream after Ready (FapFrames, End, close frame), with and without
permessage-deflate (which browsers negotiate), with ``Hello.fap_batch_ms`` 0 (one message per frame) and 200.

Rooms (``--live``, the second table; ``--rooms-only`` for just that one): one talker and one listener in a room
of a live server, the talker's voice as PCM16 or Opus 16 / 24 / 32 kbit/s (PyAV's libopus, CELT ``lowdelay``,
20 ms packets), FAPs at 100 / 25 fps, the listener's ``Hello.fap_batch_ms`` 0 / 200: the talker's uplink and
everything the listener receives of that talker (``ParticipantAudio``, ``ParticipantFaps``, presence), per
second of speech, exact WebSocket framing without deflate.

The "varint" column shows what the same deltas cost as `repeated sint32` (zigzag varints) instead of the
Rice-coded `residuals` bit stream — the reason the schema uses the latter.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from mouthpiece.faps import resample_track
from mouthpiece.wire import codec
from mouthpiece.wire import stream_pb2 as pb

SHARED = Path(__file__).resolve().parents[2] / "shared" / "data"
FAPS = (51, 52, 59, 60)
SR = 16000
TARGET_BPS = 1000.0


def ws_header(payload: int, *, masked: bool) -> int:
    n = 2 if payload < 126 else 4 if payload < 65536 else 10
    return n + (4 if masked else 0)


def _varint_len(u: int) -> int:
    n = 1
    while u >= 0x80:
        u >>= 7
        n += 1
    return n


def real_tracks(mns0_mm: float = 30.0) -> np.ndarray | None:
    """Haskins EMA lips as (n_frames, 4) FAPU at 100 Hz, or None without the data."""
    files = sorted((SHARED / "ema" / "haskins").glob("*.mat"))
    if not files:
        return None
    import scipy.io as sio

    fapu = mns0_mm / 1024.0
    parts = []
    for f in files:
        m = sio.loadmat(f, squeeze_me=True, struct_as_record=False)
        data = m[[k for k in m if not k.startswith("__")][0]]
        sensors = {s.NAME: np.asarray(s.SIGNAL, dtype=np.float64) for s in data}
        z = {n: sensors[n][:, 2] for n in ("UL", "LL", "ML")}
        for n in z:  # EMA drops out now and then: hold the last good value
            v = z[n]
            bad = ~np.isfinite(v)
            if bad.any():
                idx = np.where(~bad, np.arange(v.size), 0)
                z[n] = v[np.maximum.accumulate(idx)]
        d = {n: (z[n] - z[n][0]) / fapu for n in z}
        # FAP 51 lower_t_midlip_o: positive down; 52 raise_b_midlip_o: positive up; 59/60 corners up.
        parts.append(np.stack([-d["UL"], d["LL"], d["ML"], d["ML"]], axis=1))
    return np.concatenate(parts)


def synthetic_tracks(seconds: float, rate: float, rng: np.random.Generator) -> np.ndarray:
    """Smooth syllable-like lip openings plus tracker noise, (n_frames, 4) FAPU at ``rate``."""
    n = int(seconds * rate)
    t = np.arange(n) / rate
    opening = np.zeros(n)
    pos = 0.0
    while pos < seconds:
        dur = rng.uniform(0.12, 0.3)
        amp = rng.uniform(80, 300)
        m = (t >= pos) & (t < pos + dur)
        opening[m] += amp * np.sin(np.pi * (t[m] - pos) / dur) ** 2
        pos += dur + (rng.uniform(0.3, 1.0) if rng.random() < 0.15 else rng.uniform(0.0, 0.08))
    spread = 40 * np.sin(2 * np.pi * 0.3 * t + rng.uniform(0, 6)) + 15 * np.sin(2 * np.pi * 1.7 * t)
    out = np.stack([-0.25 * opening, -opening, spread, spread * 0.9], axis=1)
    return out + rng.normal(0, 3.0, out.shape)


def fap_stream_rate(values: np.ndarray, fps: float, batch_s: float, *, step: int, keyframe_s: float
                    ) -> dict[str, float]:
    period = int(round(SR / fps))
    table = {f: (u, lo, hi, step) for f, (u, lo, hi, _) in codec.FAP_TABLE.items()}
    fmt = codec.default_fap_format(FAPS, frame_period_samples=period,
                                   keyframe_interval=int(round(keyframe_s * fps)), table=table)
    enc = codec.FapEncoder(fmt)
    dec = codec.FapDecoder(fmt)
    per = max(1, int(round(batch_s * fps)))
    total = total_varint = n_msgs = 0
    decoded = []
    prev = None
    for i in range(0, values.shape[0] - per + 1, per):
        block = values[i:i + per]
        frames = enc.encode(block)
        payload = len(codec.encode_message(pb.ServerMessage(faps=frames)))
        total += payload + ws_header(payload, masked=False)
        # The same message with the deltas as packed zigzag varints instead of the Rice bit stream.
        q = codec.quantise_faps(block, fmt.quant_steps).astype(np.int64)
        d = np.diff(q, axis=0) if frames.keyframe else np.diff(np.vstack([prev, q]), axis=0)
        body = sum(_varint_len(int(u)) for u in codec.zigzag_encode(d).ravel())
        field = (1 + _varint_len(body) + body) if body else 0
        res = len(frames.residuals)
        res_field = (1 + _varint_len(res) + res) if res else 0
        inner = len(frames.SerializeToString()) - res_field + field
        pv = 1 + _varint_len(inner) + inner
        total_varint += pv + ws_header(pv, masked=False)
        prev = q[-1]
        n_msgs += 1
        decoded.append(dec.push(pb.ServerMessage.FromString(codec.encode_message(
            pb.ServerMessage(faps=frames))).faps)[1])
    seconds = n_msgs * per / fps
    got = np.concatenate(decoded)
    err = np.abs(got - values[:got.shape[0]]).max()
    return {"msgs_per_s": n_msgs / seconds, "bytes_per_msg": total / n_msgs, "Bps": total / seconds,
            "bps": 8 * total / seconds, "bps_varint": 8 * total_varint / seconds, "max_err": float(err)}


class ByteCounter:
    """A TCP proxy on loopback in front of ``port`` that counts the bytes in each direction."""

    def __init__(self, port: int) -> None:
        self.port, self.down, self.up = port, 0, 0

    async def __aenter__(self) -> int:
        import asyncio

        async def pipe(reader, writer, direction: str) -> None:
            try:
                while data := await reader.read(65536):
                    setattr(self, direction, getattr(self, direction) + len(data))
                    writer.write(data)
                    await writer.drain()
            finally:
                writer.close()

        async def handle(client_r, client_w) -> None:
            server_r, server_w = await asyncio.open_connection("127.0.0.1", self.port)
            await asyncio.gather(pipe(client_r, server_w, "up"), pipe(server_r, client_w, "down"),
                                 return_exceptions=True)

        self._server = await asyncio.start_server(handle, "127.0.0.1", 0)
        return self._server.sockets[0].getsockname()[1]

    async def __aexit__(self, *exc) -> None:
        self._server.close()


async def measure_live(port: int, pcm16: np.ndarray, *, fap_rate: float = 25.0, chunk_s: float = 0.04,
                       compression: str | None = None, fap_batch_ms: float | None = None) -> dict[str, float]:
    """Stream ``pcm16`` (int16 at 16 kHz) to the server on ``port``; bytes on the wire after Ready, per second
    of audio, in each direction (WebSocket frames incl. headers; not TCP/IP)."""
    from websockets.asyncio.client import connect

    counter = ByteCounter(port)
    async with counter as proxy_port:
        async with connect(f"ws://127.0.0.1:{proxy_port}/ws/synthesize", compression=compression,
                           max_size=None) as ws:
            await ws.send(codec.encode_message(codec.hello(fap_rate=fap_rate, fap_batch_ms=fap_batch_ms)))
            assert codec.decode_server_message(await ws.recv()).WhichOneof("message") == "ready"
            down0, up0 = counter.down, counter.up
            n = int(round(chunk_s * SR))
            for seq, o in enumerate(range(0, len(pcm16), n)):
                await ws.send(codec.encode_message(codec.audio_chunk(seq, pcm16[o:o + n])))
            await ws.send(codec.encode_message(codec.end()))
            kinds = [codec.decode_server_message(m).WhichOneof("message") async for m in ws]
    seconds = len(pcm16) / SR
    return {"down_bps": 8 * (counter.down - down0) / seconds, "up_bps": 8 * (counter.up - up0) / seconds,
            "fap_msgs_per_s": kinds.count("faps") / seconds, "ended": kinds[-1:] == ["end"],
            "deflate": ws.response.headers.get("Sec-WebSocket-Extensions", "").startswith("permessage-deflate")}


def live_rates(seconds: float) -> None:
    """The live-socket table: a real server per fap_batch_ms, real speech, with and without deflate."""
    import asyncio
    import subprocess
    import sys
    import tempfile

    from _common import REPO, free_port, load_speech, wait_for_server

    y, source = load_speech(seconds)
    pcm = np.clip(np.rint(y * 32768.0), -32768, 32767).astype(np.int16)
    print(f"\nLive socket: {source} ({len(pcm) / SR:.0f} s), default model, 25 fps requested, 40 ms chunks")
    print(f"{'fap_batch_ms':>12} {'deflate':>8} {'FAP msg/s':>9} {'down bit/s':>11} {'up kbit/s':>10}  vs 1 kbit/s")
    port, tmp = free_port(), Path(tempfile.mkdtemp())
    log = tmp / "server.log"
    env = {**__import__("os").environ, "MOUTHPIECE_ENGINE": "session", "MOUTHPIECE_DEV_MODE": "true",
           "MOUTHPIECE_DATA_DIR": str(tmp / "data"), "MOUTHPIECE_DEFAULT_MODEL_DIR": str(REPO / "models" / "default")}
    proc = subprocess.Popen([sys.executable, "-m", "mouthpiece.api.server", "--port", str(port)], env=env,
                            stdout=open(log, "wb"), stderr=subprocess.STDOUT)
    try:
        wait_for_server(proc, f"http://127.0.0.1:{port}/healthz", log)
        for batch_ms in (0.0, 200.0):  # chosen per connection in Hello.fap_batch_ms
            for compression in (None, "deflate"):
                r = asyncio.run(measure_live(port, pcm, compression=compression, fap_batch_ms=batch_ms))
                verdict = "ok" if r["down_bps"] <= TARGET_BPS else "over"
                print(f"{batch_ms:>12g} {('yes' if r['deflate'] else 'no'):>8} {r['fap_msgs_per_s']:>9.1f} "
                      f"{r['down_bps']:>11.0f} {r['up_bps'] / 1000:>10.1f}  {verdict}")
    finally:
        proc.terminate()
        proc.wait(timeout=30)


async def measure_room_live(port: int, pcm16: np.ndarray, *, opus_kbps: int | None = None, fap_rate: float = 25.0,
                            fap_batch_ms: float = 0.0, speed: float = 4.0, room: str = "bw",
                            frame_ms: int = 20) -> dict[str, float]:
    """One speaker and one listener in a room of the server on ``port``: the speaker streams ``pcm16`` (16 kHz) as
    PCM16 in ``frame_ms`` chunks, or as Opus at ``opus_kbps`` (PyAV's libopus, CELT ``lowdelay``, CBR, ``frame_ms``
    packets), paced
    at ``speed`` × real time; the listener asks for ``fap_batch_ms``. Bits per second of audio, on the wire
    (WebSocket frame + envelope; masked client frames; no deflate): the talker's uplink, and what the listener
    receives of that talker (audio, FAPs, all messages)."""
    import asyncio
    import time

    from websockets.asyncio.client import connect

    from mouthpiece.wire import opus

    if opus_kbps:
        payloads = opus.encode_opus(pcm16, SR, bitrate=opus_kbps * 1000, application="lowdelay", frame_ms=frame_ms)
        encoding = pb.SAMPLE_ENCODING_OPUS
    else:
        step = SR * frame_ms // 1000
        payloads = [codec.pack_pcm16(pcm16[o:o + step]) for o in range(0, len(pcm16), step)]
        encoding = pb.SAMPLE_ENCODING_PCM16LE
    seconds = len(payloads) * frame_ms / 1000
    url = f"ws://127.0.0.1:{port}/ws/classroom/{room}"
    join = pb.ClientMessage(join=pb.Join(room=room, display_name="x", role=pb.ROLE_STUDENT))
    down = {"participant_audio": 0, "participant_faps": 0, "other": 0}
    async with connect(url, max_size=None, compression=None) as listener, \
            connect(url, max_size=None, compression=None) as speaker:
        await listener.send(codec.encode_message(codec.hello(sample_rate=0, fap_batch_ms=fap_batch_ms)))
        await listener.recv()
        await listener.send(codec.encode_message(join))
        await listener.recv()
        await speaker.send(codec.encode_message(codec.hello(sample_rate=0, encoding=encoding, fap_rate=fap_rate)))
        await speaker.recv()
        await speaker.send(codec.encode_message(join))
        state = codec.decode_server_message(await speaker.recv()).room_state
        speaker_id = state.participant_id

        async def read() -> None:
            async for data in listener:
                msg = codec.decode_server_message(data)
                case = msg.WhichOneof("message")
                down[case if case in down else "other"] += len(data) + ws_header(len(data), masked=False)
                if case == "presence" and msg.presence.event == pb.Presence.EVENT_LEFT \
                        and msg.presence.participant.id == speaker_id:
                    return

        async def drain_own() -> None:
            async for _ in speaker:
                pass

        reader, own = asyncio.create_task(read()), asyncio.create_task(drain_own())
        await asyncio.sleep(0.2)
        down["other"] = 0  # count from the first audio on
        up, start = 0, time.monotonic()
        for seq, payload in enumerate(payloads):
            data = codec.encode_message(codec.audio_chunk(seq, payload))
            up += len(data) + ws_header(len(data), masked=True)
            await speaker.send(data)
            delay = start + (seq + 1) * frame_ms / 1000 / speed - time.monotonic()
            if delay > 0:
                await asyncio.sleep(delay)
        end = codec.encode_message(codec.end())
        up += len(end) + ws_header(len(end), masked=True)
        await speaker.send(end)
        await asyncio.wait_for(reader, 30)
        own.cancel()
    return {"up_bps": 8 * up / seconds, "audio_bps": 8 * down["participant_audio"] / seconds,
            "fap_bps": 8 * down["participant_faps"] / seconds, "other_bps": 8 * down["other"] / seconds,
            "listener_bps": 8 * sum(down.values()) / seconds, "seconds": seconds}


def room_rates(seconds: float) -> None:
    """Per talker in a room: PCM16 vs Opus 16/24/32 kbit/s, FAPs at 100/25 fps in 0/200 ms batches."""
    import asyncio
    import subprocess
    import sys
    import tempfile

    from _common import REPO, free_port, load_speech, wait_for_server

    y, source = load_speech(seconds)
    pcm = np.clip(np.rint(y * 32768.0), -32768, 32767).astype(np.int16)
    print(f"\nLive room: {source} ({len(pcm) / SR:.0f} s), default model; one talker, one listener; kbit/s per talker")
    print("| voice | FAP fps | FAP batch | talker uplink | listener: audio | listener: FAPs | listener: other "
          "| listener total | vs 500 kbit/s video |")
    print("|---|---|---|---|---|---|---|---|---|")
    port, tmp = free_port(), Path(tempfile.mkdtemp())
    log = tmp / "server.log"
    env = {**__import__("os").environ, "MOUTHPIECE_DEV_MODE": "true", "MOUTHPIECE_DATA_DIR": str(tmp / "data"),
           "MOUTHPIECE_DEFAULT_MODEL_DIR": str(REPO / "models" / "default")}
    proc = subprocess.Popen([sys.executable, "-m", "mouthpiece.api.server", "--port", str(port)], env=env,
                            stdout=open(log, "wb"), stderr=subprocess.STDOUT)
    try:
        wait_for_server(proc, f"http://127.0.0.1:{port}/healthz", log)
        n = 0
        cases = [(kbps, fps, batch, 20) for kbps in (None, 16, 24, 32) for fps in (100.0, 25.0)
                 for batch in (0.0, 200.0)]
        cases += [(24, 25.0, 200.0, 40)]  # 40 ms packets: half the messages, 20 ms more latency
        for kbps, fps, batch, frame_ms in cases:
            n += 1
            r = asyncio.run(measure_room_live(port, pcm, opus_kbps=kbps, fap_rate=fps, fap_batch_ms=batch,
                                              room=f"bw{n}", frame_ms=frame_ms))
            voice = (f"Opus {kbps} kbit/s" if kbps else "PCM16") + ("" if frame_ms == 20 else f", {frame_ms} ms")
            print(f"| {voice} | {fps:g} | {batch:g} ms | {r['up_bps'] / 1000:.1f} | "
                  f"{r['audio_bps'] / 1000:.1f} | {r['fap_bps'] / 1000:.2f} | {r['other_bps'] / 1000:.2f} | "
                  f"**{r['listener_bps'] / 1000:.1f}** | {500_000 / r['listener_bps']:.0f}x |", flush=True)
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def audio_rate(chunk_s: float, seconds: float = 10.0) -> dict[str, float]:
    n = int(round(chunk_s * SR))
    chunks = int(seconds / chunk_s)
    rng = np.random.default_rng(1)
    total = 0
    for seq in range(chunks):
        samples = (rng.normal(0, 0.1, n)).clip(-1, 1)
        payload = len(codec.encode_message(codec.audio_chunk(seq, samples)))
        total += payload + ws_header(payload, masked=True)
    secs = chunks * chunk_s
    return {"msgs_per_s": chunks / secs, "bytes_per_msg": total / chunks, "Bps": total / secs, "bps": 8 * total / secs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the synthetic trajectory")
    ap.add_argument("--live", action="store_true", help="also measure on a live server's socket")
    ap.add_argument("--live-seconds", type=float, default=40.0, help="speech streamed per live measurement")
    ap.add_argument("--room-seconds", type=float, default=20.0, help="speech per live room measurement (16 of them)")
    ap.add_argument("--rooms-only", action="store_true", help="with --live: only the room table")
    args = ap.parse_args()
    if args.live and args.rooms_only:
        room_rates(args.room_seconds)
        return
    rng = np.random.default_rng(2006)

    sources: list[tuple[str, dict[float, np.ndarray]]] = []
    real = real_tracks()
    if real is not None:
        sources.append(("EMA lips (real, %.1f s)" % (real.shape[0] / 100.0),
                        {25.0: resample_track(real, 100.0, 25.0), 100.0: real}))
    else:
        print(f"(no real lip tracks: {SHARED / 'ema' / 'haskins'} absent; synthetic only)")
    sources.append((f"synthetic ({args.seconds:g} s)", {fps: synthetic_tracks(args.seconds, fps, rng)
                                                       for fps in (25.0, 100.0)}))

    hdr = (f"{'stream (server → client)':<28} {'fps':>4} {'batch':>6} {'step':>4} {'key':>5} {'msg/s':>6} "
           f"{'B/msg':>6} {'B/s':>7} {'bit/s':>7} {'varint':>7} {'max err':>8}  vs 1 kbit/s")
    print("\nFAP stream: 4 FAPs (51, 52, 59, 60), WebSocket header + envelope + FapFrames per message")
    print(hdr)
    print("-" * len(hdr))
    for name, by_rate in sources:
        for fps in (25.0, 100.0):
            for batch in (0.04, 0.08, 0.2):
                for step, key in ((8, 1.0), (8, 0.0), (4, 1.0)):
                    if fps == 100.0 and (step, key) != (8, 1.0):
                        continue
                    if batch != 0.2 and (step, key) != (8, 1.0):
                        continue
                    r = fap_stream_rate(by_rate[fps], fps, batch, step=step, keyframe_s=key)
                    verdict = ("ok" if r["bps"] <= TARGET_BPS else "over") if fps == 25.0 else ""
                    keys = "1 s" if key else "each"
                    print(f"{name:<28} {fps:>4.0f} {batch * 1000:>4.0f}ms {step:>4} {keys:>5} "
                          f"{r['msgs_per_s']:>6.1f} {r['bytes_per_msg']:>6.1f} {r['Bps']:>7.1f} "
                          f"{r['bps']:>7.0f} {r['bps_varint']:>7.0f} {r['max_err']:>6.2f} F  {verdict}")
    print("(key: keyframe every 1 s, or every message; max err: largest |decoded - input| in FAPU; "
          "range ±1024 FAPU → 1 % = 20.5 FAPU)")

    print("\nAudio (client → server): PCM16LE mono 16 kHz, masked WebSocket header + envelope + AudioChunk")
    print(f"{'chunk':>8} {'msg/s':>6} {'B/msg':>8} {'B/s':>9} {'kbit/s':>8}")
    for chunk in (0.02, 0.04, 0.1):
        r = audio_rate(chunk)
        print(f"{chunk * 1000:>6.0f}ms {r['msgs_per_s']:>6.1f} {r['bytes_per_msg']:>8.1f} {r['Bps']:>9.0f} "
              f"{r['bps'] / 1000:>8.1f}")

    if args.live:
        live_rates(args.live_seconds)
        room_rates(args.room_seconds)

    print("\nReferences (per stream)")
    for label, bps in (("PCM16 16 kHz, raw samples", 16000 * 16), ("paper: audio", 30_000 * 8),
                       ("paper: video", 3_000_000 * 8), ("MPEG-4 FBA FAP stream (typical)", 2000)):
        print(f"  {label:<34} {bps / 8:>10.0f} B/s {bps / 1000:>9.1f} kbit/s")


if __name__ == "__main__":
    main()
