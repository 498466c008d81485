// The pixel A/V lag estimator of the real-browser tests (e2e/pixelLag.mjs) on synthetic renders whose lag is known.
import { describe, expect, it } from 'vitest';
import { fitR2, pixelLag } from '../e2e/pixelLag.mjs';

/** A deterministic pseudo-random source (so a failure reproduces). */
function rng(seed) {
  let s = seed >>> 0;
  return () => ((s = (s * 1664525 + 1013904223) >>> 0) / 2 ** 32);
}

/** 4 FAP tracks at 25 fps: syllable-rate bursts in speech, zero in the silences around it. */
function fapTrack(rand, seconds = 8) {
  const frames = [];
  const ph = [0, 1, 2, 3].map(() => 2 * Math.PI * rand());
  for (let i = 0; i <= seconds * 25; i++) {
    const t = i / 25, env = t > 1 && t < seconds - 1.5 ? 1 : 0;
    const syl = Math.max(0, Math.sin(2 * Math.PI * 4.3 * t + ph[0])) * (0.6 + 0.4 * Math.sin(2 * Math.PI * 0.7 * t + ph[1]));
    frames.push([t, [-60 * env * syl * rand(), 400 * env * syl, -80 * env * Math.sin(2 * Math.PI * 2.1 * t + ph[2]), -70 * env * syl * (0.5 + rand())]]);
  }
  return frames;
}

const lerp = (frames, t) => {
  const i = Math.min(frames.length - 2, Math.max(0, Math.floor(t * 25)));
  const [ta, va] = frames[i], [, vb] = frames[i + 1], w = Math.min(1, Math.max(0, (t - ta) * 25));
  return va.map((a, k) => a + w * (vb[k] - a));
};

/** What the page would sample: rendered frames at an uneven ~15 fps, each depicting aud - lag. */
function render(frames, lagMs, rand, { noise = 0.3, fps = 15 } = {}) {
  const samples = [];
  for (let aud = 0.3; aud < 7.7; aud += (0.6 + 0.8 * rand()) / fps) {
    const [v51, v52, v59, v60] = lerp(frames, aud - lagMs / 1000);
    const open = Math.max(0, v52 / 400 - v51 / 300); // the cavity shows once the lips part
    const dark = 40 + 30 * open ** 1.5 + 0.02 * (v59 + v60) + noise * (rand() - 0.5);
    samples.push({ aud, dark, state: 'interpolated' });
    if (rand() < 0.3) samples.push({ aud, dark, state: 'interpolated' }); // the sampler saw the frame twice
  }
  return samples;
}

describe('pixelLag', () => {
  for (const lag of [-60, -15, 0, 12, 25, 70]) {
    it(`recovers a ${lag} ms lag from a nonlinear render of all four FAPs`, () => {
      const rand = rng(1000 + lag);
      const frames = fapTrack(rand);
      const est = pixelLag(render(frames, lag, rand), frames);
      expect(est.r).toBeGreaterThan(0.9);
      expect(Math.abs(est.lagMs - lag)).toBeLessThan(4);
    });
  }

  it('uses each rendered frame once and ignores held or blank ones', () => {
    const rand = rng(7);
    const frames = fapTrack(rand);
    const samples = render(frames, 20, rand);
    const distinct = new Set(samples.map((s) => s.aud)).size;
    samples.push({ aud: 3, dark: 255, state: 'held' }, { aud: NaN, dark: 0, state: 'empty' });
    const est = pixelLag(samples, frames);
    expect(est.n).toBeLessThanOrEqual(distinct);
    expect(est.n).toBeGreaterThan(0.8 * distinct);
    expect(Math.abs(est.lagMs - 20)).toBeLessThan(4);
  });

  it('accepts a one-FAP track and says NaN when there is nothing to fit', () => {
    const rand = rng(3);
    const frames = fapTrack(rand).map(([t, v]) => [t, v[1]]);
    const samples = [];
    for (let aud = 0.3; aud < 7.7; aud += 0.05) samples.push({ aud, dark: 10 + 0.05 * lerp(frames.map(([t, v]) => [t, [v]]), aud - 0.03)[0], state: 'interpolated' });
    expect(Math.abs(pixelLag(samples, frames).lagMs - 30)).toBeLessThan(3);
    expect(pixelLag([], frames).lagMs).toBeNaN();
    expect(pixelLag(samples, []).lagMs).toBeNaN();
  });

  it('fitR2 is 1 for an exact linear relation and about 0 for an unrelated one', () => {
    const rand = rng(11);
    const X = Array.from({ length: 200 }, () => [rand(), rand()]);
    expect(fitR2(X, X.map(([a, b]) => 3 * a - 2 * b + 1))).toBeCloseTo(1, 6);
    expect(fitR2(X, X.map(() => rand()))).toBeLessThan(0.05);
  });
});
