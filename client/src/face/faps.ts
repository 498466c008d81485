// The MPEG-4 FAPs the product uses — mirror of server/mouthpiece/faps.py FAP_TABLE (same ids, feature points,
// units, positive directions).  FAP 59 sits at 8.4 and 60 at 8.3 as in the paper's Table 1 (ISO/IEC 14496-2
// names them the other way round; see faps.py's module note).

export type FapUnit = 'MNS' | 'MW';
export type FapDirection = 'down' | 'up' | 'left' | 'right';

export interface FapDef {
  readonly id: number;
  readonly name: string;
  readonly featurePoint: string;
  readonly unit: FapUnit;
  readonly positive: FapDirection;
}

const table: FapDef[] = [
  { id: 3, name: 'open_jaw', featurePoint: '2.1', unit: 'MNS', positive: 'down' },
  { id: 4, name: 'lower_t_midlip', featurePoint: '2.2', unit: 'MNS', positive: 'down' },
  { id: 5, name: 'raise_b_midlip', featurePoint: '2.3', unit: 'MNS', positive: 'up' },
  { id: 51, name: 'lower_t_midlip_o', featurePoint: '8.1', unit: 'MNS', positive: 'down' },
  { id: 52, name: 'raise_b_midlip_o', featurePoint: '8.2', unit: 'MNS', positive: 'up' },
  { id: 53, name: 'stretch_l_cornerlip_o', featurePoint: '8.3', unit: 'MW', positive: 'left' },
  { id: 54, name: 'stretch_r_cornerlip_o', featurePoint: '8.4', unit: 'MW', positive: 'right' },
  { id: 55, name: 'lower_t_lip_lm_o', featurePoint: '8.5', unit: 'MNS', positive: 'down' },
  { id: 56, name: 'lower_t_lip_rm_o', featurePoint: '8.6', unit: 'MNS', positive: 'down' },
  { id: 57, name: 'raise_b_lip_lm_o', featurePoint: '8.7', unit: 'MNS', positive: 'up' },
  { id: 58, name: 'raise_b_lip_rm_o', featurePoint: '8.8', unit: 'MNS', positive: 'up' },
  { id: 59, name: 'raise_cornerlip_o_8.4', featurePoint: '8.4', unit: 'MNS', positive: 'up' },
  { id: 60, name: 'raise_cornerlip_o_8.3', featurePoint: '8.3', unit: 'MNS', positive: 'up' },
];

export const FAP_TABLE: ReadonlyMap<number, FapDef> = new Map(table.map((f) => [f.id, Object.freeze(f)]));
export const PAPER_FAPS: readonly number[] = Object.freeze([51, 52, 59, 60]);

export function fapDef(id: number): FapDef {
  const def = FAP_TABLE.get(id);
  if (!def) throw new Error(`FAP ${id} is not supported; supported FAPs: ${[...FAP_TABLE.keys()].join(', ')}`);
  return def;
}

/**
 * Unit vector of a FAP's positive direction in mesh coordinates (+x = subject's left, +y up).
 * MPEG-4 "left"/"right" are the subject's.
 */
export function directionVector(dir: FapDirection): readonly [number, number, number] {
  switch (dir) {
    case 'down': return [0, -1, 0];
    case 'up': return [0, 1, 0];
    case 'left': return [1, 0, 0];
    case 'right': return [-1, 0, 0];
  }
}
