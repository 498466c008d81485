// Eyeball geometry: a sphere whose +z pole is the pupil, coloured per vertex (sclera, iris with radial
// striation and limbal ring, pupil).  Pure: returns arrays; the renderer wraps them in three.js objects.

export interface EyeballArrays {
  positions: Float32Array;
  normals: Float32Array;
  colors: Float32Array;
  indices: Uint32Array;
}

export interface IrisColour { r: number; g: number; b: number }

export function eyeballArrays(radius: number, segments = 48, iris: IrisColour = { r: 0.30, g: 0.19, b: 0.10 }): EyeballArrays {
  const rings = segments, sectors = segments * 2;
  const nv = (rings + 1) * (sectors + 1);
  const positions = new Float32Array(3 * nv);
  const normals = new Float32Array(3 * nv);
  const colors = new Float32Array(3 * nv);
  const irisAngle = 0.56, pupilAngle = 0.20; // radians from the front pole
  let v = 0;
  for (let i = 0; i <= rings; i++) {
    // denser near the front pole: alpha in [0, π]
    const a = Math.PI * Math.pow(i / rings, 1.35);
    for (let j = 0; j <= sectors; j++) {
      const b = (2 * Math.PI * j) / sectors;
      const nx = Math.sin(a) * Math.cos(b), ny = Math.sin(a) * Math.sin(b), nz = Math.cos(a);
      positions[3 * v] = radius * nx; positions[3 * v + 1] = radius * ny; positions[3 * v + 2] = radius * nz;
      normals[3 * v] = nx; normals[3 * v + 1] = ny; normals[3 * v + 2] = nz;
      let r: number, g: number, bl: number;
      if (a < pupilAngle) { r = 0.02; g = 0.02; bl = 0.025; }
      else if (a < irisAngle) {
        const f = (a - pupilAngle) / (irisAngle - pupilAngle);
        const stria = 0.85 + 0.15 * Math.sin(b * 37) * Math.sin(b * 11 + 1.3);
        const limbal = f > 0.85 ? 1 - 2.5 * (f - 0.85) : 1; // darker ring at the iris edge
        const inner = f < 0.25 ? 1.25 : 1; // a lighter collarette
        r = iris.r * stria * limbal * inner; g = iris.g * stria * limbal * inner; bl = iris.b * stria * limbal * inner;
      } else {
        const t = Math.min(1, (a - irisAngle) / 1.2);
        r = 0.93 - 0.05 * t; g = 0.90 - 0.08 * t; bl = 0.87 - 0.08 * t; // sclera, slightly warmer/darker to the sides
      }
      colors[3 * v] = r; colors[3 * v + 1] = g; colors[3 * v + 2] = bl;
      v++;
    }
  }
  const idx: number[] = [];
  for (let i = 0; i < rings; i++) {
    for (let j = 0; j < sectors; j++) {
      const a = i * (sectors + 1) + j, b = a + sectors + 1;
      idx.push(a, b, a + 1, b, b + 1, a + 1);
    }
  }
  return { positions, normals, colors, indices: Uint32Array.from(idx) };
}

/** Centre and radius of an eyeball behind an eye opening (xyz of the lid contour). */
export function eyeSocket(positions: ArrayLike<number>, contour: readonly number[]): { center: [number, number, number]; radius: number } {
  let x = 0, y = 0, z = 0, minX = Infinity, maxX = -Infinity;
  for (const v of contour) {
    x += positions[3 * v]; y += positions[3 * v + 1]; z += positions[3 * v + 2];
    minX = Math.min(minX, positions[3 * v]); maxX = Math.max(maxX, positions[3 * v]);
  }
  const n = contour.length;
  const width = maxX - minX;
  const radius = 0.52 * width;
  return { center: [x / n, y / n, z / n - 0.62 * radius], radius };
}
