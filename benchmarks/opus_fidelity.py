"""What Opus costs the face: FAP frames synthesised from Opus-decoded audio vs from the PCM original.

    .venv/bin/python benchmarks/opus_fidelity.py [--bitrates 16,24,32] [--loss 5] [--applications lowdelay,voip]

Real speech from ../shared/data (speech/english and speech/mandarin, 57 s in all), the default model, the
server's own path: PyAV's libopus encoder (20 ms frames; ``lowdelay`` = CELT only, no FEC; ``voip`` = SILK
with in-band FEC) → ``wire.hello.AudioDecoder`` (libopus, as the server decodes) → ``StreamSession`` in 20 ms
chunks, at 100 fps (the model rate) and 25 fps (rooms). The reference is the same session fed the original
PCM16. Per FAP: Pearson r and NMSE = MSE / var(reference), pooled over all files; "aligned" drops the
encoder's look-ahead (6.5 ms; 2.5 ms for ``lowdelay``) from the decoded audio first, "as served" does not
(the server's FAP time base is the decoded audio, which listeners also hear). ``--loss P``: P % of the
packets dropped at random (seeded), concealed by the decoder (PLC, + FEC where the packet carries it).
Also: the decoder's CPU per stream-second of audio.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from _common import REPO, SHARED, load_model  # noqa: F401 - sets sys.path for the tests' helpers

from mouthpiece.features import load_audio, resample
from mouthpiece.synth.stream import StreamSession
from mouthpiece.wire import opus
from mouthpiece.wire import stream_pb2 as pb
from mouthpiece.wire.hello import AudioDecoder

SR = 16000
CHUNK = 320


def speech_files() -> list[tuple[str, np.ndarray]]:
    out = []
    for folder in ("english", "mandarin"):
        for path in sorted((SHARED / "speech" / folder).glob("*.wav")):
            y, sr = load_audio(path)
            y = resample(y, sr, SR) if sr != SR else y
            out.append((path.name, np.clip(np.rint(np.asarray(y) * 32768.0), -32768, 32767).astype(np.int16)))
    return out


def synth(model, samples: np.ndarray, output_rate: float) -> np.ndarray:
    session = StreamSession(model, input_rate=SR, output_rate=output_rate)
    blocks = [session.push(samples[o:o + CHUNK]) for o in range(0, len(samples), CHUNK)] + [session.flush()]
    return np.vstack([b.values for b in blocks if len(b)])


def decode(packets: list[bytes], drop: set[int]) -> tuple[np.ndarray, float]:
    dec = AudioDecoder(pb.SAMPLE_ENCODING_OPUS, SR)
    t0 = time.process_time()
    parts = [dec.decode(pb.AudioChunk(sequence=i, samples=p)) for i, p in enumerate(packets) if i not in drop]
    return np.concatenate(parts), time.process_time() - t0


def compare(refs: list[np.ndarray], tests: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    n = [min(len(a), len(b)) for a, b in zip(refs, tests)]
    ref = np.vstack([a[:k] for a, k in zip(refs, n)])
    test = np.vstack([b[:k] for b, k in zip(tests, n)])
    r = np.array([np.corrcoef(ref[:, j], test[:, j])[0, 1] for j in range(ref.shape[1])])
    nmse = np.mean((ref - test) ** 2, axis=0) / np.var(ref, axis=0)
    return r, nmse


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bitrates", default="16,24,32", help="Opus kbit/s, comma-separated")
    ap.add_argument("--loss", type=float, default=5.0, help="percent of packets lost in the loss rows (0: none)")
    ap.add_argument("--loss-bitrate", type=int, default=24)
    ap.add_argument("--applications", default="lowdelay,voip", help="libopus applications, comma-separated")
    args = ap.parse_args()
    model, model_name = load_model()
    files = speech_files()
    if not files:
        raise SystemExit(f"no speech under {SHARED / 'speech'}")
    seconds = sum(len(y) for _, y in files) / SR
    print(f"model: {model_name}; speech: {len(files)} files, {seconds:.1f} s ({', '.join(n for n, _ in files)})")
    print(f"{opus.version()}; FAPs {list(model.fap_ids)}; voip/audio: FEC on (10 % expected loss), lowdelay: "
          f"CELT only, no FEC\n")
    refs = {rate: [synth(model, y, rate) for _, y in files] for rate in (100.0, 25.0)}
    rows = []
    rng = np.random.default_rng(13)
    settings = []
    for app in args.applications.split(","):
        settings += [(app, int(b), 0.0) for b in args.bitrates.split(",")]
        if args.loss > 0:
            settings.append((app, args.loss_bitrate, args.loss))
    for app, kbps, loss in settings:
        decoded, cpu, bits = [], 0.0, 0
        delay = opus.encoder_delay_samples(SR, app)
        for _, y in files:
            packets = opus.encode_opus(y, SR, bitrate=kbps * 1000, application=app)
            bits += 8 * sum(map(len, packets))
            drop = {i for i in range(1, len(packets)) if rng.random() < loss / 100.0}
            x, t = decode(packets, drop)
            decoded.append(x)
            cpu += t
        for rate in (100.0, 25.0):
            for how, shift in (("as served", 0), ("aligned", delay)):
                tests = [synth(model, x[shift:], rate) for x in decoded]
                r, nmse = compare(refs[rate], tests)
                rows.append((app, f"{kbps} ({bits / seconds / 1000:.1f})", f"{loss:g} %", f"{rate:g}", how,
                             float(r.min()), float(r.mean()), float(nmse.mean()), float(nmse.max())))
        print(f"  {app} {kbps} kbit/s, loss {loss:g} %: decode {1000 * cpu / seconds:.2f} ms CPU per stream-second")
    print()
    print("| application | Opus kbit/s (measured) | loss | FAP fps | timing | r min | r mean | NMSE vs PCM mean "
          "| NMSE max |")
    print("|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        print("| {} | {} | {} | {} | {} | {:.4f} | {:.4f} | {:.2%} | {:.2%} |".format(*row))


if __name__ == "__main__":
    main()
