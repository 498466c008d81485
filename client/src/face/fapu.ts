// Facial animation parameter units from the neutral face (paper section 3.2, Fig. 2 b; faps.py Fapu.from_neutral).
import { landmarkOf } from './landmarks';
import type { FapUnit } from './faps';

export interface Fapu {
  /** Vertical distance from the nostrils' line (9.1/9.2) to the mouth-corner line (8.3/8.4), mesh units. */
  readonly mns0: number;
  /** Distance between the mouth corners 8.3 and 8.4 (in the x-y plane, as the 2D tracker measures). */
  readonly mw0: number;
  readonly mns: number;
  readonly mw: number;
}

export function makeFapu(mns0: number, mw0: number): Fapu {
  for (const [name, v] of [['mns0', mns0], ['mw0', mw0]] as const) {
    if (!Number.isFinite(v) || v <= 0) throw new Error(`${name} must be a positive finite length, got ${v}`);
  }
  return Object.freeze({ mns0, mw0, mns: mns0 / 1024, mw: mw0 / 1024 });
}

/** FAPU measured on neutral positions (xyz interleaved, MediaPipe landmark order, +y up). */
export function fapuFromNeutral(positions: ArrayLike<number>): Fapu {
  const y = (fp: string) => positions[3 * landmarkOf(fp) + 1];
  const x = (fp: string) => positions[3 * landmarkOf(fp)];
  const nostrilY = (y('9.1') + y('9.2')) / 2;
  const cornerY = (y('8.3') + y('8.4')) / 2;
  const mw0 = Math.hypot(x('8.3') - x('8.4'), y('8.3') - y('8.4'));
  return makeFapu(Math.abs(nostrilY - cornerY), mw0);
}

export function unitLength(fapu: Fapu, unit: FapUnit): number {
  return unit === 'MNS' ? fapu.mns : fapu.mw;
}
