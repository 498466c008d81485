// FAP values -> smooth mesh deformation.
//
// Each FAP owns a displacement field: every vertex i moves by  value · unit · w_i · d,  where d is the FAP's
// positive direction (faps.ts), unit its FAPU length and w_i ∈ [0, 1] a weight that is exactly 1 at the FAP's
// feature point and falls off smoothly to exactly 0 (compact support):
//
//   w_i = wendland(q_i) · region_i
//   q_i = ‖ (max(0, |Δ_k| − c_k) / (r_k − c_k))_k ‖₂   — a "cored" ellipsoidal distance from the feature point,
//         with separate radii up/down, and a core c where the weight stays 1 (so a lip moves as a body);
//   wendland(q) = (1 − q)⁴ (4q + 1) for q < 1, else 0  — C² radial basis function with compact support;
//   region_i  — upper-lip / lower-lip membership from geodesic (edge-path) distances on the mesh whose mouth
//         triangles are cut: a vertex is "upper" when it is nearer (along the skin) to the upper inner lip than
//         to the lower one.  Paths between the lips go round the mouth corners, so raising the lower lip does
//         not drag the upper lip even where the two are a few millimetres apart in space.
//
// The fields are precomputed once as sparse lists; apply() is allocation-free (per-frame hot path).
import { edgeDistances, meshEdges, type FaceMesh } from './mesh';
import { fapDef, directionVector } from './faps';
import { fapuFromNeutral, unitLength, type Fapu } from './fapu';
import { landmarkOf, LOWER_INNER_LIP, UPPER_INNER_LIP } from './landmarks';

export type Region = 'upper' | 'lower' | 'both';

/** Shape of one FAP's influence, in mesh units. */
export interface InfluenceSpec {
  readonly fapId: number;
  readonly region: Region;
  /** Radii of the support ellipsoid: x (both sides), y up, y down, z. */
  readonly radius: { x: number; up: number; down: number; z: number };
  /** Core half-sizes within which the weight stays 1. Must be < the matching radius. */
  readonly core: { x: number; up: number; down: number; z: number };
  /** Extra direction components (e.g. the jaw also moves back), per unit of the FAP, added to the positive direction. */
  readonly extra?: readonly [number, number, number];
}

export function wendland(q: number): number {
  if (q >= 1) return 0;
  const a = 1 - q;
  const a2 = a * a;
  return a2 * a2 * (4 * q + 1);
}

function smoothstep(e0: number, e1: number, x: number): number {
  const t = Math.min(1, Math.max(0, (x - e0) / (e1 - e0)));
  return t * t * (3 - 2 * t);
}

/**
 * Upper-lip membership per vertex in [0, 1] (lower = 1 − upper).  Near the lips it comes from geodesic distances
 * to the upper and lower inner lip (paths between the lips go round the corners); far from the lips, where both
 * distances are long and the ratio says little, from the height relative to the mouth-corner line.
 */
export function upperRegion(mesh: FaceMesh, fapu: Fapu = fapuFromNeutral(mesh.positions)): Float32Array {
  const edges = meshEdges(mesh.indices);
  const dU = edgeDistances(mesh.positions, edges, mesh.vertexCount, UPPER_INNER_LIP);
  const dL = edgeDistances(mesh.positions, edges, mesh.vertexCount, LOWER_INNER_LIP);
  const p = mesh.positions;
  const cornerY = (p[3 * landmarkOf('8.3') + 1] + p[3 * landmarkOf('8.4') + 1]) / 2;
  const halfW = fapu.mw0 / 2;
  const out = new Float32Array(mesh.vertexCount);
  for (let i = 0; i < mesh.vertexCount; i++) {
    const total = dU[i] + dL[i];
    const geodesic = total > 0 && Number.isFinite(total) ? smoothstep(0.38, 0.62, dL[i] / total) : 0.5;
    const height = smoothstep(-0.3 * fapu.mns0, 0.3 * fapu.mns0, p[3 * i + 1] - cornerY);
    const far = smoothstep(0.5 * halfW, 1.0 * halfW, Math.min(dU[i], dL[i]));
    out[i] = (1 - far) * geodesic + far * height;
  }
  return out;
}

/** Default influence shapes, scaled from the neutral face's FAPU and lip geometry. */
export function defaultInfluences(mesh: FaceMesh, fapu: Fapu): InfluenceSpec[] {
  const p = mesh.positions;
  const Y = (fp: string) => p[3 * landmarkOf(fp) + 1];
  const halfW = fapu.mw0 / 2;
  const upperLipHeight = Y('8.1') - Y('2.2'); // outer to inner upper lip
  const lowerLipHeight = Y('2.3') - Y('8.2');
  const lipToNose = Y('9.15') - Y('8.1');
  const chinToCorners = (Y('8.3') + Y('8.4')) / 2 - Y('2.1');
  const mid = (fapId: number, region: Region, up: number, down: number, coreUp: number, coreDown: number, coreX = 0.3): InfluenceSpec => ({
    fapId, region,
    radius: { x: 0.95 * halfW, up, down, z: 3 * fapu.mns0 },
    core: { x: coreX * halfW, up: coreUp, down: coreDown, z: 2 * fapu.mns0 },
  });
  const side = (fapId: number, region: Region, up: number, down: number): InfluenceSpec => ({
    fapId, region,
    radius: { x: 0.5 * halfW, up, down, z: 3 * fapu.mns0 },
    core: { x: 0.05 * halfW, up: 0.1 * up, down: 0.1 * down, z: 2 * fapu.mns0 },
  });
  const corner = (fapId: number): InfluenceSpec => ({
    fapId, region: 'both',
    radius: { x: 0.9 * halfW, up: 0.6 * fapu.mns0, down: 0.6 * fapu.mns0, z: 3 * fapu.mns0 },
    core: { x: 0.06 * halfW, up: 0.04 * fapu.mns0, down: 0.04 * fapu.mns0, z: 2 * fapu.mns0 },
  });
  return [
    // outer lip midpoints: the whole lip body moves, the skin towards the nose / chin follows less
    mid(51, 'upper', 0.9 * lipToNose, 2 * upperLipHeight, 0, 1.3 * upperLipHeight),
    mid(52, 'lower', 2 * lowerLipHeight, 1.2 * fapu.mns0, 1.3 * lowerLipHeight, 0),
    // inner lip midpoints: only the lip's inner part
    mid(4, 'upper', 1.2 * upperLipHeight, 0.5 * upperLipHeight, 0.05 * upperLipHeight, 0.2 * upperLipHeight),
    mid(5, 'lower', 0.5 * lowerLipHeight, 1.2 * lowerLipHeight, 0.2 * lowerLipHeight, 0.05 * lowerLipHeight),
    corner(59),
    corner(60),
    { ...corner(53), radius: { x: 1.0 * halfW, up: 0.7 * fapu.mns0, down: 0.7 * fapu.mns0, z: 3 * fapu.mns0 } },
    { ...corner(54), radius: { x: 1.0 * halfW, up: 0.7 * fapu.mns0, down: 0.7 * fapu.mns0, z: 3 * fapu.mns0 } },
    side(55, 'upper', 0.8 * lipToNose, 2 * upperLipHeight),
    side(56, 'upper', 0.8 * lipToNose, 2 * upperLipHeight),
    side(57, 'lower', 2 * lowerLipHeight, 1.0 * fapu.mns0),
    side(58, 'lower', 2 * lowerLipHeight, 1.0 * fapu.mns0),
    // jaw: everything below the mouth line within the chin moves fully, falling off towards the ears
    {
      fapId: 3, region: 'lower',
      radius: { x: 2.6 * halfW, up: chinToCorners + 0.9 * fapu.mns0, down: fapu.mns0, z: 6 * fapu.mns0 },
      core: { x: 1.0 * halfW, up: chinToCorners, down: 0.5 * fapu.mns0, z: 4 * fapu.mns0 },
      extra: [0, 0, -0.25],
    },
  ];
}

interface Field {
  readonly fapId: number;
  /** Vertex indices with non-zero weight. */
  readonly vertices: Uint32Array;
  /** Displacement per FAP unit value, xyz per listed vertex (already scaled by the FAPU length). */
  readonly delta: Float32Array;
  /** Weight per listed vertex (for inspection and tests). */
  readonly weights: Float32Array;
}

/** Deforms the face mesh from FAP values; holds the precomputed sparse fields. */
export class FapDeformer {
  readonly fapu: Fapu;
  readonly neutral: Float32Array;
  readonly vertexCount: number;
  private readonly fields = new Map<number, Field>();
  private readonly fieldList: Field[] = [];

  constructor(mesh: FaceMesh, specs?: readonly InfluenceSpec[], fapu?: Fapu) {
    this.neutral = mesh.positions;
    this.vertexCount = mesh.vertexCount;
    this.fapu = fapu ?? fapuFromNeutral(mesh.positions);
    const upper = upperRegion(mesh, this.fapu);
    for (const spec of specs ?? defaultInfluences(mesh, this.fapu)) {
      if (this.fields.has(spec.fapId)) throw new Error(`duplicate influence for FAP ${spec.fapId}`);
      const field = buildField(mesh, spec, upper, this.fapu);
      this.fields.set(spec.fapId, field);
      this.fieldList.push(field);
    }
  }

  /** FAP ids this deformer can apply. */
  get fapIds(): number[] {
    return this.fieldList.map((f) => f.fapId);
  }

  /** Dense weight per vertex of one FAP's field (a fresh array: set-up and tests only). */
  weights(fapId: number): Float32Array {
    const field = this.fields.get(fapId);
    if (!field) throw new Error(`no deformation field for FAP ${fapId}`);
    const w = new Float32Array(this.vertexCount);
    for (let k = 0; k < field.vertices.length; k++) w[field.vertices[k]] = field.weights[k];
    return w;
  }

  /**
   * Resolve FAP ids to slots once (per stream), so that apply() needs no lookups: slot k of the values array
   * drives FAP ids[k]; ids without a field are ignored (slot -1).
   */
  bind(ids: readonly number[]): BoundFaps {
    return new BoundFaps(ids.map((id) => this.fields.get(id) ?? null));
  }

  /**
   * out = neutral + Σ_k values[k] · field(ids[k]).  `out` has 3·vertexCount floats.  Allocation-free.
   */
  apply(bound: BoundFaps, values: ArrayLike<number>, out: Float32Array): void {
    if (out.length !== this.neutral.length) throw new Error(`output has ${out.length} floats, expected ${this.neutral.length}`);
    out.set(this.neutral);
    const fields = bound.fields;
    const n = Math.min(fields.length, values.length);
    for (let k = 0; k < n; k++) {
      const field = fields[k];
      const v = values[k];
      if (field === null || v === 0 || !Number.isFinite(v)) continue;
      const verts = field.vertices, delta = field.delta;
      for (let j = 0; j < verts.length; j++) {
        const o = 3 * verts[j];
        out[o] += v * delta[3 * j];
        out[o + 1] += v * delta[3 * j + 1];
        out[o + 2] += v * delta[3 * j + 2];
      }
    }
  }
}

/** FAP ids resolved to deformation fields, in the order of a stream's values. */
export class BoundFaps {
  constructor(readonly fields: readonly (Field | null)[]) {}
}

function buildField(mesh: FaceMesh, spec: InfluenceSpec, upper: Float32Array, fapu: Fapu): Field {
  const def = fapDef(spec.fapId);
  const seed = landmarkOf(def.featurePoint);
  const { radius: r, core: c } = spec;
  for (const k of ['x', 'up', 'down', 'z'] as const) {
    if (!(r[k] > c[k] && c[k] >= 0)) throw new Error(`FAP ${spec.fapId}: radius.${k}=${r[k]} must exceed core.${k}=${c[k]} >= 0`);
  }
  const dir = directionVector(def.positive);
  const extra = spec.extra ?? [0, 0, 0];
  const unit = unitLength(fapu, def.unit);
  const p = mesh.positions;
  const sx = p[3 * seed], sy = p[3 * seed + 1], sz = p[3 * seed + 2];
  const verts: number[] = [];
  const ws: number[] = [];
  for (let i = 0; i < mesh.vertexCount; i++) {
    const dx = Math.abs(p[3 * i] - sx);
    const dyRaw = p[3 * i + 1] - sy;
    const dz = Math.abs(p[3 * i + 2] - sz);
    const ry = dyRaw >= 0 ? r.up : r.down;
    const cy = dyRaw >= 0 ? c.up : c.down;
    const qx = Math.max(0, dx - c.x) / (r.x - c.x);
    const qy = Math.max(0, Math.abs(dyRaw) - cy) / (ry - cy);
    const qz = Math.max(0, dz - c.z) / (r.z - c.z);
    let w = wendland(Math.sqrt(qx * qx + qy * qy + qz * qz));
    if (spec.region === 'upper') w *= upper[i];
    else if (spec.region === 'lower') w *= 1 - upper[i];
    if (w > 1e-6) { verts.push(i); ws.push(w); }
  }
  const delta = new Float32Array(3 * verts.length);
  for (let j = 0; j < verts.length; j++) {
    delta[3 * j] = ws[j] * unit * (dir[0] + extra[0]);
    delta[3 * j + 1] = ws[j] * unit * (dir[1] + extra[1]);
    delta[3 * j + 2] = ws[j] * unit * (dir[2] + extra[2]);
  }
  return { fapId: spec.fapId, vertices: Uint32Array.from(verts), delta, weights: Float32Array.from(ws) };
}

