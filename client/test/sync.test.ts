import { describe, expect, it } from 'vitest';
import { LevelTrack } from '../src/audio/levelTrack';
import { AvProbe } from '../src/face/avProbe';
import { FaceDriver } from '../src/face/driver';
import { DelayEstimator } from '../src/net/delayEstimator';
import { AudioUplink } from '../src/net/audioUplink';
import { JitterBuffer } from '../src/net/jitterBuffer';
import { ContextPlayoutClock, ManualClock, audibleContextTime } from '../src/audio/playoutClock';
import { decodeClientMessage } from '../src/net/codec';

describe('LevelTrack', () => {
  it('gives the RMS level of the bin at stream time t', () => {
    const lt = new LevelTrack(1000, 0.01, 1);
    lt.push(new Float32Array(100)); // 0.1 s silence
    lt.push(new Float32Array(100).fill(0.5)); // 0.1 s at -6 dBFS
    expect(lt.levelAt(0.05)).toBe(-Infinity);
    expect(lt.levelAt(0.15)).toBeCloseTo(20 * Math.log10(0.5), 6);
    expect(lt.levelAt(0.25)).toBe(-Infinity); // not pushed yet
    expect(lt.maxLevel(0, 0.2)).toBeCloseTo(-6.02, 2);
    expect(lt.end).toBeCloseTo(0.2, 9);
  });

  it('forgets bins older than its capacity', () => {
    const lt = new LevelTrack(1000, 0.01, 0.1);
    lt.push(new Float32Array(50).fill(1));
    lt.push(new Float32Array(200));
    expect(lt.levelAt(0.02)).toBe(-Infinity);
    lt.skip(10);
    expect(lt.end).toBeCloseTo(0.26, 9);
  });
});

describe('AvProbe', () => {
  it('reports shown minus audible in ms', () => {
    const p = new AvProbe(4);
    for (const d of [10, -10, 5, 30, 2]) p.record(1000 + d, 1000);
    const s = p.stats();
    expect(s.n).toBe(4); // ring of 4 keeps the newest
    expect(p.values()).toEqual([-10, 5, 30, 2]);
    expect(s.mean).toBeCloseTo(6.75, 9);
    expect(s.maxAbs).toBe(30);
  });
});

describe('FaceDriver', () => {
  const sink = { ids: [] as readonly number[], last: [] as number[], bindFaps(ids: readonly number[]) { this.ids = ids; }, setFaps(v: ArrayLike<number>) { this.last = Array.from(v); } };

  it('shows the frame for the audio audible at the middle of the next display interval', () => {
    const jb = new JitterBuffer({ nFaps: 1 });
    for (let i = 0; i <= 50; i++) jb.push(i * 0.04, [i * 0.04 * 1000]); // value = its time in ms
    const clock = { now: () => 0, nowAt: (ms: number) => ms / 1000 - 1 }; // stream time 0 audible at 1000 ms
    const d = new FaceDriver(sink, [51]);
    for (let k = 0; k < 30; k++) d.step(1000 + k * 20, jb, clock, (t) => (t + 1) * 1000);
    // frame interval converges to 20 ms: the frame prepared at 1580 ms is shown 1600-1620 ms -> audio 0.61 s
    expect(d.frameMs).toBeGreaterThan(18);
    expect(d.state).toBe('interpolated');
    expect(d.depicted).toBeCloseTo(0.58 + 1.5 * d.frameMs / 1000, 6);
    expect(sink.last[0]).toBeCloseTo(d.depicted * 1000, 2);
    expect(d.probe.stats().maxAbs).toBeLessThan(1e-6); // every frame covered: no offset
  });

  it('measures the lag of held frames and stops measuring after the stream end', () => {
    const jb = new JitterBuffer({ nFaps: 1, holdSeconds: 1 });
    jb.push(0, [0]); jb.push(0.1, [1]);
    const clock = { now: () => 0, nowAt: (ms: number) => ms / 1000 }; // audible stream time = perf seconds
    const d = new FaceDriver(sink, [51]);
    const audible: number[] = [];
    for (const ms of [20, 60, 100, 140, 180, 220]) { d.step(ms, jb, clock, (x) => x * 1000, 0.2); audible.push(d.audible); }
    const inside = audible.filter((t) => t <= 0.2);
    const held = inside.filter((t) => t > 0.1);
    expect(d.probe.held).toBe(held.length);
    expect(held.length).toBeGreaterThan(0);
    expect(d.probe.size).toBe(inside.length); // nothing recorded past the end
    const v = d.probe.values();
    inside.forEach((t, i) => expect(v[i]).toBeCloseTo(t > 0.1 ? (t - 0.1) * 1000 : 0, 6));
  });
});

describe('playout clocks', () => {
  it('maps performance time to audible context time with the output timestamp', () => {
    const ctx = { currentTime: 10.05, outputLatency: 0.04, getOutputTimestamp: () => ({ contextTime: 10.0, performanceTime: 5000 }) };
    expect(audibleContextTime(ctx, 5100, 5050)).toBeCloseTo(10.1, 9);
    const c = new ContextPlayoutClock(ctx, 9.5, () => 5050);
    expect(c.nowAt(5100)).toBeCloseTo(0.6, 9);
    expect(c.audibleAtMs(0.6)).toBeCloseTo(5100, 6);
    const noTs = { currentTime: 10.05, outputLatency: 0.04 };
    expect(audibleContextTime(noTs, 5100, 5050)).toBeCloseTo(10.06, 9);
  });
});

describe('DelayEstimator', () => {
  it('starts at floor + margin, rises at once to a late frame, relaxes slowly', () => {
    const d = new DelayEstimator({ floor: 0.1, margin: 0.03, windowSeconds: 2, decayPerSecond: 0.05 });
    expect(d.delay).toBeCloseTo(0.13, 9);
    d.observe(0.09, 0);
    expect(d.delay).toBeCloseTo(0.13, 9);
    d.observe(0.3, 0.5);
    expect(d.delay).toBeCloseTo(0.33, 9);
    d.update(1.5); // still in the window
    expect(d.delay).toBeCloseTo(0.33, 9);
    d.update(3.5); // out of the window: decays at 0.05 s/s
    expect(d.delay).toBeCloseTo(0.33 - 0.1, 6);
    for (let t = 4; t < 20; t += 0.5) d.update(t);
    expect(d.delay).toBeCloseTo(0.13, 9);
  });

  it('never exceeds the ceiling', () => {
    const d = new DelayEstimator({ floor: 0.1, ceiling: 0.5 });
    expect(d.observe(3, 1)).toBe(0.5);
  });
});

describe('AudioUplink', () => {
  it('keeps audio until Ready, then sends numbered PCM16 chunks at the model rate', () => {
    const sent: Uint8Array[] = [];
    const up = new AudioUplink(48000, (b) => { sent.push(b); return true; });
    up.push(new Float32Array(4800).fill(0.25));
    expect(sent.length).toBe(0);
    up.configure(16000, 16384);
    up.push(new Float32Array(4800).fill(0.25));
    const msgs = sent.map((b) => decodeClientMessage(b).message);
    expect(msgs.every((m) => m.case === 'audio')).toBe(true);
    expect(msgs.map((m) => (m.case === 'audio' ? m.value.sequence : -1))).toEqual(msgs.map((_, i) => i));
    const samples = msgs.reduce((n, m) => n + (m.case === 'audio' ? m.value.samples.length / 2 : 0), 0);
    expect(samples).toBe(up.sentSamples);
    expect(Math.abs(samples - 3200)).toBeLessThan(40); // 0.2 s at 16 kHz minus the filter delay
    up.reset();
    up.push(new Float32Array(480));
    expect(sent.length).toBe(msgs.length); // not ready again until configure()
  });
});
