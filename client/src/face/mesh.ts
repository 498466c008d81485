// The face mesh as typed arrays: MediaPipe's canonical face (468 landmarks, cm, +y up, +z to the viewer),
// with the triangles that close the mouth and the eye openings removed so that lips can part and
// eyeballs show through.
import { INNER_LIP_CORNERS, LEFT_EYE_CONTOUR, LOWER_INNER_LIP, RIGHT_EYE_CONTOUR, UPPER_INNER_LIP } from './landmarks';

export interface FaceMeshSource {
  positions: ArrayLike<number>;
  uvs: ArrayLike<number>;
  indices: ArrayLike<number>;
}

export interface FaceMesh {
  /** Neutral vertex positions, xyz interleaved, shape (n_vertices, 3). */
  readonly positions: Float32Array;
  readonly uvs: Float32Array;
  /** Triangles, with the mouth and eye openings cut out. */
  readonly indices: Uint32Array;
  readonly vertexCount: number;
}

function allIn(set: ReadonlySet<number>, a: number, b: number, c: number): boolean {
  return set.has(a) && set.has(b) && set.has(c);
}

/** Build the face mesh from the extracted canonical mesh; validates sizes and indices. */
export function buildFaceMesh(src: FaceMeshSource): FaceMesh {
  const n = src.positions.length / 3;
  if (!Number.isInteger(n) || n < 468) throw new Error(`face mesh needs >= 468 xyz vertices, got ${src.positions.length} floats`);
  if (src.uvs.length !== 2 * n) throw new Error(`face mesh has ${src.uvs.length} uv floats for ${n} vertices`);
  if (src.indices.length % 3 !== 0) throw new Error(`face mesh index count ${src.indices.length} is not a multiple of 3`);
  const mouth = new Set<number>([...UPPER_INNER_LIP, ...LOWER_INNER_LIP, ...INNER_LIP_CORNERS]);
  const eyeR = new Set<number>(RIGHT_EYE_CONTOUR);
  const eyeL = new Set<number>(LEFT_EYE_CONTOUR);
  const kept: number[] = [];
  for (let t = 0; t < src.indices.length; t += 3) {
    const a = src.indices[t], b = src.indices[t + 1], c = src.indices[t + 2];
    if (a >= n || b >= n || c >= n) throw new Error(`triangle ${t / 3} references vertex >= ${n}`);
    if (allIn(mouth, a, b, c) || allIn(eyeR, a, b, c) || allIn(eyeL, a, b, c)) continue;
    kept.push(a, b, c);
  }
  return {
    positions: Float32Array.from(src.positions),
    uvs: Float32Array.from(src.uvs),
    indices: Uint32Array.from(kept),
    vertexCount: n,
  };
}

/** Undirected edge list (each edge once, a < b) of a triangle mesh. */
export function meshEdges(indices: ArrayLike<number>): Uint32Array {
  const seen = new Set<number>();
  const out: number[] = [];
  const add = (a: number, b: number) => {
    const lo = Math.min(a, b), hi = Math.max(a, b);
    const key = lo * 65536 + hi;
    if (!seen.has(key)) { seen.add(key); out.push(lo, hi); }
  };
  for (let t = 0; t < indices.length; t += 3) {
    add(indices[t], indices[t + 1]);
    add(indices[t + 1], indices[t + 2]);
    add(indices[t + 2], indices[t]);
  }
  return Uint32Array.from(out);
}

/**
 * Geodesic-ish distances (shortest paths along mesh edges, Euclidean edge lengths) from a set of seed vertices.
 * O(V^2) Dijkstra without a heap: fine for a few hundred vertices at set-up time.
 */
export function edgeDistances(positions: Float32Array, edges: Uint32Array, nVertices: number, seeds: ArrayLike<number>): Float64Array {
  const adjStart = new Uint32Array(nVertices + 1);
  for (let e = 0; e < edges.length; e++) adjStart[edges[e] + 1]++;
  for (let i = 0; i < nVertices; i++) adjStart[i + 1] += adjStart[i];
  const adj = new Uint32Array(edges.length);
  const fill = adjStart.slice(0, nVertices);
  for (let e = 0; e < edges.length; e += 2) {
    const a = edges[e], b = edges[e + 1];
    adj[fill[a]++] = b;
    adj[fill[b]++] = a;
  }
  const dist = new Float64Array(nVertices).fill(Infinity);
  const done = new Uint8Array(nVertices);
  for (let s = 0; s < seeds.length; s++) dist[seeds[s]] = 0;
  for (;;) {
    let u = -1, best = Infinity;
    for (let i = 0; i < nVertices; i++) if (!done[i] && dist[i] < best) { best = dist[i]; u = i; }
    if (u < 0) break;
    done[u] = 1;
    for (let k = adjStart[u]; k < adjStart[u + 1]; k++) {
      const v = adj[k];
      const dx = positions[3 * u] - positions[3 * v];
      const dy = positions[3 * u + 1] - positions[3 * v + 1];
      const dz = positions[3 * u + 2] - positions[3 * v + 2];
      const d = best + Math.sqrt(dx * dx + dy * dy + dz * dz);
      if (d < dist[v]) dist[v] = d;
    }
  }
  return dist;
}
