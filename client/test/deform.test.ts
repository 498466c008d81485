import { describe, expect, it } from 'vitest';
import { loadCanonicalFace } from '../src/face/canonical';
import { FapDeformer, upperRegion, wendland } from '../src/face/deform';
import { fapuFromNeutral, makeFapu } from '../src/face/fapu';
import { landmarkOf, RIGID_LANDMARKS, UPPER_OUTER_LIP, LOWER_OUTER_LIP } from '../src/face/landmarks';
import { PAPER_FAPS } from '../src/face/faps';

const mesh = loadCanonicalFace();
const deformer = new FapDeformer(mesh);
const N = mesh.vertexCount;

function deformed(ids: number[], values: number[]): Float32Array {
  const out = new Float32Array(3 * N);
  deformer.apply(deformer.bind(ids), values, out);
  return out;
}
const disp = (out: Float32Array, v: number) => [0, 1, 2].map((k) => out[3 * v + k] - mesh.positions[3 * v + k]);

describe('mesh', () => {
  it('has the canonical topology minus the mouth and eye openings', () => {
    expect(N).toBe(468);
    expect(mesh.indices.length / 3).toBe(898 - 18 - 28);
  });
});

describe('FAPU', () => {
  it('measures MW0 and MNS0 on the neutral canonical face', () => {
    const f = fapuFromNeutral(mesh.positions);
    const p = mesh.positions;
    const y = (i: number) => p[3 * i + 1];
    expect(f.mw0).toBeCloseTo(p[3 * 291] - p[3 * 61], 6); // corners at equal height
    expect(f.mw0).toBeCloseTo(4.912412, 4);
    expect(f.mns0).toBeCloseTo((y(98) + y(327)) / 2 - (y(61) + y(291)) / 2, 6);
    expect(f.mns0).toBeCloseTo(2.628425, 4);
    expect(f.mns).toBeCloseTo(f.mns0 / 1024, 12);
    expect(f.mw).toBeCloseTo(f.mw0 / 1024, 12);
  });
  it('follows a scaled and shifted face', () => {
    const q = Float32Array.from(mesh.positions, (v, i) => (i % 3 === 1 ? 2 * v + 7 : 2 * v));
    const f = fapuFromNeutral(q);
    const g = fapuFromNeutral(mesh.positions);
    expect(f.mns0).toBeCloseTo(2 * g.mns0, 4);
    expect(f.mw0).toBeCloseTo(2 * g.mw0, 4);
  });
  it('rejects non-positive units with the value in the message', () => {
    expect(() => makeFapu(0, 1)).toThrow(/mns0 .* got 0/);
    expect(() => makeFapu(1, NaN)).toThrow(/mw0 .* got NaN/);
  });
});

describe('FAP deformation', () => {
  const fapu = deformer.fapu;
  it('zero FAPs give the neutral face', () => {
    expect(Array.from(deformed([51, 52, 59, 60], [0, 0, 0, 0]))).toEqual(Array.from(mesh.positions));
  });

  it('FAP 51 = +k moves 8.1 down by exactly k·MNS, neighbours less, far vertices not at all', () => {
    const k = 200;
    const out = deformed([51], [k]);
    const p81 = landmarkOf('8.1');
    const d = disp(out, p81);
    expect(d[1]).toBeCloseTo(-k * fapu.mns, 5);
    expect(Math.abs(d[0])).toBeLessThan(1e-7);
    // neighbours along the upper lip move down, less than 8.1 and more than 0
    for (const v of [37, 39, 267, 269]) {
      const dy = disp(out, v)[1];
      expect(dy).toBeLessThan(0);
      expect(-dy).toBeLessThanOrEqual(k * fapu.mns + 1e-6);
    }
    expect(-disp(out, 39)[1]).toBeLessThan(-disp(out, 37)[1]); // falls off towards the corner
    // far vertices: eyes, forehead, nose bridge — exactly still
    for (const v of RIGID_LANDMARKS) expect(disp(out, v)).toEqual([0, 0, 0]);
    // the lower lip does not follow the upper lip
    for (const v of LOWER_OUTER_LIP) expect(disp(out, v)[1]).toBe(0);
    expect(disp(out, landmarkOf('8.2'))).toEqual([0, 0, 0]);
    // smooth, not single-vertex: many vertices move
    let moved = 0;
    for (let i = 0; i < N; i++) if (Math.abs(out[3 * i + 1] - mesh.positions[3 * i + 1]) > 1e-6) moved++;
    expect(moved).toBeGreaterThan(15);
  });

  it('FAP 52 = +k raises 8.2 by exactly k·MNS and leaves the upper lip alone', () => {
    const out = deformed([52], [150]);
    expect(disp(out, landmarkOf('8.2'))[1]).toBeCloseTo(150 * fapu.mns, 5);
    for (const v of UPPER_OUTER_LIP.slice(1, -1)) expect(disp(out, v)).toEqual([0, 0, 0]);
    for (const v of [13, 82, 312]) expect(disp(out, v)).toEqual([0, 0, 0]); // upper inner lip
    expect(disp(out, 14)[1]).toBeGreaterThan(0); // lower inner lip follows
  });

  it.each([[59, '8.4'], [60, '8.3']])('FAP %i raises %s by exactly k·MNS', (id, fp) => {
    const out = deformed([id], [-120]);
    expect(disp(out, landmarkOf(fp))[1]).toBeCloseTo(-120 * fapu.mns, 5);
    const other = fp === '8.4' ? '8.3' : '8.4';
    expect(disp(out, landmarkOf(other))).toEqual([0, 0, 0]);
    expect(disp(out, landmarkOf('8.1'))).toEqual([0, 0, 0]);
    expect(disp(out, landmarkOf('8.2'))).toEqual([0, 0, 0]);
  });

  it('each paper FAP moves its own feature point exactly when all act together', () => {
    const values = [80, -60, 40, -30];
    const out = deformed([...PAPER_FAPS], values);
    const fps = ['8.1', '8.2', '8.4', '8.3'];
    const sign = [-1, 1, 1, 1]; // 51 is positive down
    fps.forEach((fp, k) => expect(disp(out, landmarkOf(fp))[1]).toBeCloseTo(sign[k] * values[k] * fapu.mns, 5));
  });

  it('is linear in the FAP values', () => {
    const a = deformed([51, 52, 59, 60], [10, 20, -5, 7]);
    const b = deformed([51, 52, 59, 60], [30, 60, -15, 21]);
    for (let i = 0; i < 3 * N; i++) {
      expect(b[i] - mesh.positions[i]).toBeCloseTo(3 * (a[i] - mesh.positions[i]), 5);
    }
  });

  it('weights are in [0, 1], exactly 1 at the feature point and fall off with distance', () => {
    for (const id of deformer.fapIds) {
      const w = deformer.weights(id);
      for (const x of w) { expect(x).toBeGreaterThanOrEqual(0); expect(x).toBeLessThanOrEqual(1); }
    }
    expect(deformer.weights(51)[0]).toBe(1);
    expect(deformer.weights(3)[152]).toBe(1);
    expect(wendland(0)).toBe(1);
    expect(wendland(1)).toBe(0);
    expect(wendland(0.5)).toBeLessThan(wendland(0.25));
  });

  it('open jaw moves the chin by k·MNS down and the lower lip with it, not the upper lip', () => {
    const out = deformed([3], [400]);
    expect(disp(out, 152)[1]).toBeCloseTo(-400 * fapu.mns, 5);
    expect(disp(out, 17)[1]).toBeCloseTo(-400 * fapu.mns, 5);
    expect(disp(out, 0)).toEqual([0, 0, 0]);
    for (const v of RIGID_LANDMARKS) expect(disp(out, v)).toEqual([0, 0, 0]);
  });

  it('separates upper and lower lip regions along the skin', () => {
    const u = upperRegion(mesh);
    for (const v of [0, 13, 37, 267, 2]) expect(u[v]).toBe(1);
    for (const v of [17, 14, 84, 314, 152]) expect(u[v]).toBe(0);
  });

  it('ignores unknown FAP ids and non-finite values without moving anything', () => {
    const out = deformed([999, 51], [5, NaN]);
    expect(Array.from(out)).toEqual(Array.from(mesh.positions));
  });

  it('does not allocate per frame: the same output buffer is reused', () => {
    const bound = deformer.bind([51, 52, 59, 60]);
    const out = new Float32Array(3 * N);
    const values = new Float32Array([1, 2, 3, 4]);
    for (let t = 0; t < 1000; t++) { values[0] = t % 50; deformer.apply(bound, values, out); }
    expect(disp(out, 0)[1]).toBeCloseTo(-(999 % 50) * fapu.mns, 5);
  });
});
