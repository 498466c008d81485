import { describe, expect, it } from 'vitest';
import { Resampler } from '../src/audio/resampler';
import { floatToPcm16, pcm16ToFloat, unpackPcm16 } from '../src/audio/pcm';
import { BlockPacker } from '../src/audio/blockPacker';
import { CaptureClock, ContextPlayoutClock } from '../src/audio/playoutClock';

function tone(freq: number, rate: number, n: number, amp = 0.5): Float32Array {
  return Float32Array.from({ length: n }, (_, i) => amp * Math.sin((2 * Math.PI * freq * i) / rate));
}

function run(r: Resampler, x: Float32Array, chunk: number): Float32Array {
  const out = new Float32Array(r.maxOutput(x.length) + 64);
  const tmp = new Float32Array(r.maxOutput(chunk));
  let w = 0;
  for (let i = 0; i < x.length; i += chunk) {
    const n = r.process(x.subarray(i, Math.min(x.length, i + chunk)), tmp);
    out.set(tmp.subarray(0, n), w); w += n;
  }
  return out.subarray(0, w);
}

const rms = (x: Float32Array) => Math.sqrt(x.reduce((s, v) => s + v * v, 0) / x.length);

describe('Resampler', () => {
  it('48k -> 16k keeps a 1 kHz tone (amplitude, frequency, alignment)', () => {
    const r = new Resampler(48000, 16000, { maxChunk: 4096 });
    const y = run(r, tone(1000, 48000, 48000), 480);
    expect(y.length).toBeGreaterThan(15900);
    const mid = y.subarray(2000, 14000);
    expect(rms(mid)).toBeCloseTo(0.5 / Math.SQRT2, 2);
    // output sample m depicts input time m/16000 (delay compensated): compare with the ideal tone
    const ideal = tone(1000, 16000, y.length);
    let err = 0;
    for (let i = 2000; i < 14000; i++) err = Math.max(err, Math.abs(y[i] - ideal[i]));
    expect(err).toBeLessThan(0.01);
  });

  it('removes content above the new Nyquist frequency (anti-aliasing)', () => {
    const r = new Resampler(48000, 16000);
    const y = run(r, tone(12000, 48000, 48000), 1024); // would alias to 4 kHz
    expect(20 * Math.log10(rms(y.subarray(1000, 15000)) / (0.5 / Math.SQRT2))).toBeLessThan(-60);
  });

  it('output does not depend on chunking', () => {
    const x = tone(440, 44100, 20000);
    const a = run(new Resampler(44100, 16000), x, 128);
    const b = run(new Resampler(44100, 16000), x, 1777);
    expect(a.length).toBe(b.length);
    for (let i = 0; i < a.length; i++) expect(a[i]).toBeCloseTo(b[i], 6);
    expect(a.length).toBeGreaterThan(Math.floor(20000 * 16000 / 44100) - 40);
  });

  it('refuses chunks above maxChunk', () => {
    const r = new Resampler(48000, 16000, { maxChunk: 128 });
    expect(() => r.process(new Float32Array(129), new Float32Array(100))).toThrow(/129 samples exceeds maxChunk 128/);
  });
});

describe('PCM16', () => {
  it('converts with rounding and clipping, little-endian', () => {
    const bytes = new Uint8Array(10);
    floatToPcm16([0, 1, -1, 0.5, -2], bytes);
    expect(Array.from(unpackPcm16(bytes))).toEqual([0, 32767, -32768, 16384, -32768]);
    expect(Array.from(bytes.subarray(2, 4))).toEqual([0xff, 0x7f]);
    const f = new Float32Array(5);
    pcm16ToFloat(bytes, f);
    expect(f[3]).toBe(0.5);
    expect(f[2]).toBe(-1);
  });
  it('maps NaN to silence', () => {
    const bytes = new Uint8Array(2);
    floatToPcm16([NaN], bytes);
    expect(Array.from(unpackPcm16(bytes))).toEqual([0]);
  });
});

describe('BlockPacker (capture worklet core)', () => {
  it('packs 128-frame quanta into blocks with stream positions, recycling buffers', () => {
    const p = new BlockPacker(512, 2);
    const got: [number, number][] = [];
    const quantum = new Float32Array(128);
    for (let q = 0; q < 12; q++) {
      quantum.fill(q);
      p.push(quantum, (block, start) => { got.push([start, block[0]]); p.recycle(block); });
    }
    expect(got).toEqual([[0, 0], [512, 4], [1024, 8]]);
    expect(p.dropped).toBe(0);
  });
  it('drops (and counts) audio when the consumer keeps all buffers', () => {
    const p = new BlockPacker(256, 2);
    const held: Float32Array[] = [];
    for (let q = 0; q < 8; q++) p.push(new Float32Array(128), (b) => held.push(b));
    expect(held.length).toBe(2);
    expect(p.dropped).toBe(4 * 128);
  });
});

describe('playout clocks', () => {
  it('subtract output latency and start time', () => {
    const ctx = { currentTime: 10, outputLatency: 0.05 };
    expect(new ContextPlayoutClock(ctx, 9).now()).toBeCloseTo(0.95, 9);
    expect(new CaptureClock(ctx, 9, 0.2).now()).toBeCloseTo(0.8, 9);
  });
});
