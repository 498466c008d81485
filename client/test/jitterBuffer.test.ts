import { describe, expect, it } from 'vitest';
import { JitterBuffer } from '../src/net/jitterBuffer';
import { ManualClock } from '../src/audio/playoutClock';

const out = new Float32Array(2);
const f = (a: number, b: number) => [a, b];

describe('JitterBuffer', () => {
  it('interpolates between the frames around t, keyed by audio time', () => {
    const jb = new JitterBuffer({ nFaps: 2 });
    jb.push(0.0, f(0, 10));
    jb.push(0.04, f(40, 50));
    expect(jb.sample(0.01, out)).toBe('interpolated');
    expect(Array.from(out)).toEqual([10, 20]);
    expect(jb.sample(0.04, out)).toBe('interpolated');
    expect(Array.from(out)).toEqual([40, 50]);
  });

  it('handles reordered arrivals', () => {
    const jb = new JitterBuffer({ nFaps: 2 });
    for (const t of [0.08, 0.0, 0.04, 0.12]) jb.push(t, f(t * 1000, -t * 1000));
    const clock = new ManualClock(0.06);
    jb.sample(clock.now(), out);
    expect(out[0]).toBeCloseTo(60, 4);
    clock.advance(0.04);
    jb.sample(clock.now(), out);
    expect(out[0]).toBeCloseTo(100, 4);
  });

  it('drops frames that arrive after their time was shown', () => {
    const jb = new JitterBuffer({ nFaps: 2 });
    jb.push(0.0, f(0, 0)); jb.push(0.08, f(8, 8));
    jb.sample(0.05, out);
    expect(jb.push(0.04, f(4, 4))).toBe(false);
    expect(jb.stats.late).toBe(1);
    expect(jb.push(0.12, f(12, 12))).toBe(true);
  });

  it('holds the last frame over a gap, then eases back to neutral', () => {
    const jb = new JitterBuffer({ nFaps: 2, holdSeconds: 0.1, releaseSeconds: 0.1 });
    jb.push(0.0, f(100, -100)); jb.push(0.04, f(200, -200));
    expect(jb.sample(0.06, out)).toBe('held');
    expect(Array.from(out)).toEqual([200, -200]);
    expect(jb.sample(0.14, out)).toBe('held');
    expect(out[0]).toBe(200);
    jb.sample(0.19, out);
    expect(out[0]).toBeGreaterThan(0);
    expect(out[0]).toBeLessThan(200);
    expect(jb.sample(0.5, out)).toBe('neutral');
    expect(Array.from(out)).toEqual([0, 0]);
    expect(jb.stats.underruns).toBeGreaterThan(0);
    // the stream resumes: interpolation again
    jb.push(0.52, f(10, 10)); jb.push(0.56, f(30, 30));
    expect(jb.sample(0.54, out)).toBe('interpolated');
    expect(out[0]).toBeCloseTo(20, 4);
  });

  it('is empty (neutral) before the first frame', () => {
    const jb = new JitterBuffer({ nFaps: 2 });
    expect(jb.sample(1, out)).toBe('empty');
    expect(Array.from(out)).toEqual([0, 0]);
  });

  it('is bounded: a full buffer drops the oldest frame', () => {
    const jb = new JitterBuffer({ nFaps: 2, capacity: 4 });
    for (let i = 0; i < 10; i++) jb.push(i * 0.04, f(i, i));
    expect(jb.size).toBe(4);
    expect(jb.stats.overflow).toBe(6);
    jb.sample(0.3, out);
    expect(out[0]).toBeCloseTo(7.5, 4);
  });

  it('replaces duplicates and reads frames from an offset', () => {
    const jb = new JitterBuffer({ nFaps: 2 });
    const block = new Float32Array([1, 2, 3, 4, 5, 6]);
    jb.push(0, block, 0); jb.push(0.04, block, 2); jb.push(0.04, block, 4);
    expect(jb.stats.duplicates).toBe(1);
    jb.sample(0.04, out);
    expect(Array.from(out)).toEqual([5, 6]);
  });
});
