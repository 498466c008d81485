// A closed head behind the face mask: the face's silhouette loop is swept backwards over an ellipsoidal skull and
// under the jaw into a neck, so the avatar is a head, not a floating mask.  Pure geometry (no three.js).

export interface HeadShell {
  /** Positions of the new vertices only (xyz); they are appended after the face's vertices. */
  readonly positions: Float32Array;
  /** Triangles over the combined vertex numbering (face vertices first). */
  readonly indices: Uint32Array;
  /** Per new vertex: > 0 scalp (hair coverage 0..1), <= 0 skin; on the neck −t (0 at the jaw, −1 at the bottom). */
  readonly hair: Float32Array;
  readonly vertexCount: number;
}

/** All boundary loops of a triangle mesh (winding follows the triangles), longest first. */
export function boundaryLoops(indices: ArrayLike<number>): number[][] {
  const count = new Map<number, number>();
  const key = (a: number, b: number) => (a < b ? a * 1048576 + b : b * 1048576 + a);
  for (let t = 0; t < indices.length; t += 3) {
    for (let k = 0; k < 3; k++) {
      const e = key(indices[t + k], indices[t + ((k + 1) % 3)]);
      count.set(e, (count.get(e) ?? 0) + 1);
    }
  }
  const next = new Map<number, number>();
  for (let t = 0; t < indices.length; t += 3) {
    for (let k = 0; k < 3; k++) {
      const a = indices[t + k], b = indices[t + ((k + 1) % 3)];
      if (count.get(key(a, b)) === 1) {
        if (next.has(a)) throw new Error(`boundary vertex ${a} is non-manifold`);
        next.set(a, b);
      }
    }
  }
  const loops: number[][] = [];
  const seen = new Set<number>();
  for (const start of next.keys()) {
    if (seen.has(start)) continue;
    const loop: number[] = [];
    for (let v: number | undefined = start; v !== undefined && !seen.has(v); v = next.get(v)) { seen.add(v); loop.push(v); }
    loops.push(loop);
  }
  return loops.sort((a, b) => b.length - a.length);
}

/** The outer silhouette loop: the longest boundary loop. */
export function boundaryLoop(indices: ArrayLike<number>): number[] {
  const loops = boundaryLoops(indices);
  if (loops.length === 0) throw new Error('mesh has no boundary');
  return loops[0];
}

export interface ShellOptions {
  /** Centre and radii of the skull ellipsoid, mesh units. */
  center: [number, number, number];
  radii: [number, number, number];
  rings: number;
  /** y below which the sweep turns into the neck. */
  neckY: number;
  neckRadius: [number, number];
  neckBottom: number;
}

export function defaultShellOptions(positions: ArrayLike<number>): ShellOptions {
  let minY = Infinity, maxY = -Infinity, maxX = 0;
  for (let i = 0; i < positions.length; i += 3) {
    minY = Math.min(minY, positions[i + 1]);
    maxY = Math.max(maxY, positions[i + 1]);
    maxX = Math.max(maxX, Math.abs(positions[i]));
  }
  const h = maxY - minY;
  return {
    center: [0, minY + 0.58 * h, -0.22 * h],
    radii: [1.08 * maxX, 0.66 * h, 0.62 * h],
    rings: 14,
    neckY: minY + 0.12 * h,
    neckRadius: [0.62 * maxX, 0.6 * maxX],
    neckBottom: minY - 0.75 * h,
  };
}

/**
 * Sweep each silhouette vertex along a path that ends at the back of the head (upper loop) or down the neck
 * (lower loop), with ring k of every path at the same parameter, and stitch consecutive rings into quads.
 */
export function buildHeadShell(positions: ArrayLike<number>, loop: readonly number[], opt: ShellOptions): HeadShell {
  const [cx, cy, cz] = opt.center;
  const [rx, ry, rz] = opt.radii;
  const n = loop.length;
  const R = opt.rings;
  const baseIndex = positions.length / 3;
  const out = new Float32Array(3 * n * R);
  const hair = new Float32Array(n * R);
  for (let j = 0; j < n; j++) {
    const v = loop[j];
    const bx = positions[3 * v], by = positions[3 * v + 1], bz = positions[3 * v + 2];
    // direction of the boundary point in the ellipsoid's normalised frame
    const ex = (bx - cx) / rx, ey = (by - cy) / ry;
    const theta = Math.atan2(ey, ex); // around the viewing axis
    const lower = by < opt.neckY + 0.15 * ry;
    for (let k = 1; k <= R; k++) {
      const t = k / R;
      let px: number, py: number, pz: number;
      if (!lower) {
        // over the skull: polar angle from the front (+z) running from the boundary's to ~170°
        const phi0 = Math.acos(Math.max(-1, Math.min(1, (bz - cz) / rz)));
        const phi = phi0 + (Math.PI * 0.97 - phi0) * t;
        const s = Math.sin(phi);
        px = cx + rx * s * Math.cos(theta);
        py = cy + ry * s * Math.sin(theta);
        pz = cz + rz * Math.cos(phi);
        // blend from the exact boundary point into the ellipsoid over the first rings
        const blend = (1 - t) ** 3;
        const s0 = Math.sin(phi0);
        px += blend * (bx - (cx + rx * s0 * Math.cos(theta)));
        py += blend * (by - (cy + ry * s0 * Math.sin(theta)));
        pz += blend * (bz - (cz + rz * Math.cos(phi0)));
      } else {
        // under the jaw into a neck: go back under the jaw, then down a tube
        const [nrx, nrz] = opt.neckRadius;
        const ang = Math.atan2(bx, bz - (cz + 0.1 * rz)) ; // around the neck axis (y)
        const nx = nrx * Math.sin(ang), nz = cz + 0.1 * rz + nrz * Math.cos(ang);
        const a = Math.min(1, t * 1.6); // under-jaw part
        const yTarget = opt.neckY - 0.1 * ry;
        px = bx + (nx - bx) * smooth(a);
        pz = bz + (nz - bz) * smooth(a);
        py = by + (yTarget - by) * smooth(a) + (t > 0.625 ? (opt.neckBottom - yTarget) * ((t - 0.625) / 0.375) : 0);
      }
      const o = 3 * (j * R + (k - 1));
      out[o] = px; out[o + 1] = py; out[o + 2] = pz;
      hair[j * R + (k - 1)] = lower ? -t : hairMask(px - cx, py - cy, pz - cz, rx, ry, rz);
    }
  }
  const idx: number[] = [];
  const vid = (j: number, k: number) => (k === 0 ? loop[j] : baseIndex + j * R + (k - 1));
  for (let j = 0; j < n; j++) {
    const j2 = (j + 1) % n;
    for (let k = 0; k < R; k++) {
      const a = vid(j, k), b = vid(j2, k), c = vid(j2, k + 1), d = vid(j, k + 1);
      // the loop runs with the face's winding; the shell continues outward on the other side of the edge
      idx.push(a, d, b, b, d, c);
    }
  }
  return { positions: out, indices: Uint32Array.from(idx), hair, vertexCount: n * R };
}

function smooth(t: number): number {
  return t * t * (3 - 2 * t);
}

/** Scalp coverage: the crown and the back of the head down to about ear level, soft at the edges. */
function hairMask(x: number, y: number, z: number, rx: number, ry: number, rz: number): number {
  const up = y / ry, back = -z / rz, side = Math.abs(x) / rx;
  const v = Math.max(up + 0.15 + 0.3 * back, back * 0.8 + 0.25 * up + 0.1 * side);
  return Math.min(1, Math.max(0, (v - 0.35) / 0.2));
}
