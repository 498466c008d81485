// Build step: extract MediaPipe's canonical face mesh (468 vertices in landmark order, UVs, 898 triangles)
// from the npm package @mediapipe/face_mesh (Apache-2.0) into src/face/generated/canonical_face_mesh.json.
//
// The package ships one packed Emscripten data file; its loader JS holds the file table
// ({filename, start, end}) that says where each member sits.  The member we want is
// geometry_pipeline_metadata_landmarks.binarypb, a mediapipe.face_geometry.GeometryPipelineMetadata:
//   message GeometryPipelineMetadata { Mesh3d canonical_mesh = 1; repeated WeightedLandmarkRef procrustes_landmark_basis = 2; InputSource input_source = 3; }
//   message Mesh3d { VertexType vertex_type = 1; PrimitiveType primitive_type = 2;
//                    repeated float vertex_buffer = 3; repeated uint32 index_buffer = 4; }
// VERTEX_PT = position XYZ + texture UV, 5 floats per vertex.  Decoded here by a tiny hand-written protobuf reader.
import { readFileSync, writeFileSync, mkdirSync, existsSync } from 'node:fs';
import { createRequire } from 'node:module';
import { dirname, join } from 'node:path';
import { fileURLToPath } from 'node:url';

const here = dirname(fileURLToPath(import.meta.url));
const outPath = join(here, '..', 'src', 'face', 'generated', 'canonical_face_mesh.json');
const MEMBER = 'geometry_pipeline_metadata_landmarks.binarypb';

function fail(msg) {
  console.error(`extract-face-mesh: ${msg}`);
  process.exit(1);
}

const require = createRequire(import.meta.url);
let pkgDir;
try {
  pkgDir = dirname(require.resolve('@mediapipe/face_mesh/package.json'));
} catch {
  fail('@mediapipe/face_mesh is not installed; run `npm ci` in client/');
}
const pkgVersion = JSON.parse(readFileSync(join(pkgDir, 'package.json'), 'utf8')).version;

if (existsSync(outPath)) {
  try {
    const prev = JSON.parse(readFileSync(outPath, 'utf8'));
    if (prev.source && prev.source.version === pkgVersion) process.exit(0); // up to date
  } catch { /* regenerate */ }
}

const loader = readFileSync(join(pkgDir, 'face_mesh_solution_packed_assets_loader.js'), 'utf8');
const m = loader.match(/loadPackage\((\{"files":[\s\S]*?\})\)/);
if (!m) fail('file table not found in face_mesh_solution_packed_assets_loader.js');
const table = JSON.parse(m[1]);
const entry = table.files.find((f) => f.filename.endsWith('/' + MEMBER));
if (!entry) fail(`${MEMBER} not in the packed file table (${table.files.map((f) => f.filename).join(', ')})`);
const data = readFileSync(join(pkgDir, 'face_mesh_solution_packed_assets.data'));
if (data.length !== table.remote_package_size) {
  fail(`packed data is ${data.length} bytes, table says ${table.remote_package_size}`);
}
const buf = data.subarray(entry.start, entry.end);

// --- minimal protobuf reader -------------------------------------------------------------------
function reader(bytes) {
  let pos = 0;
  const dv = new DataView(bytes.buffer, bytes.byteOffset, bytes.byteLength);
  const varint = () => {
    let result = 0n, shift = 0n;
    for (;;) {
      if (pos >= bytes.length) fail('truncated varint');
      const b = bytes[pos++];
      result |= BigInt(b & 0x7f) << shift;
      if ((b & 0x80) === 0) return result;
      shift += 7n;
    }
  };
  return {
    get pos() { return pos; },
    done: () => pos >= bytes.length,
    varint: () => Number(varint()),
    float: () => { const v = dv.getFloat32(pos, true); pos += 4; return v; },
    bytes: (n) => { const s = bytes.subarray(pos, pos + n); pos += n; return s; },
    skip: (wt) => {
      if (wt === 0) varint();
      else if (wt === 1) pos += 8;
      else if (wt === 2) { const n = Number(varint()); pos += n; }
      else if (wt === 5) pos += 4;
      else fail(`unsupported wire type ${wt} at ${pos}`);
    },
  };
}

function fields(bytes, onField) {
  const r = reader(bytes);
  while (!r.done()) {
    const key = r.varint();
    onField(key >>> 3, key & 7, r);
  }
}

let meshBytes = null;
fields(buf, (field, wt, r) => {
  if (field === 1 && wt === 2) meshBytes = r.bytes(r.varint());
  else r.skip(wt);
});
if (!meshBytes) fail('canonical_mesh (field 1) missing');

const vertexBuffer = [];
const indexBuffer = [];
let vertexType = 0, primitiveType = 0;
fields(meshBytes, (field, wt, r) => {
  if (field === 1 && wt === 0) vertexType = r.varint();
  else if (field === 2 && wt === 0) primitiveType = r.varint();
  else if (field === 3 && wt === 5) vertexBuffer.push(r.float());
  else if (field === 3 && wt === 2) { const sub = reader(r.bytes(r.varint())); while (!sub.done()) vertexBuffer.push(sub.float()); }
  else if (field === 4 && wt === 0) indexBuffer.push(r.varint());
  else if (field === 4 && wt === 2) { const sub = reader(r.bytes(r.varint())); while (!sub.done()) indexBuffer.push(sub.varint()); }
  else r.skip(wt);
});
if (vertexType !== 0 || primitiveType !== 0) fail(`unexpected vertex/primitive type ${vertexType}/${primitiveType}`);
if (vertexBuffer.length % 5 !== 0) fail(`vertex buffer length ${vertexBuffer.length} is not a multiple of 5`);
const nVertices = vertexBuffer.length / 5;
if (nVertices !== 468) fail(`expected 468 vertices, got ${nVertices}`);
if (indexBuffer.length % 3 !== 0) fail(`index buffer length ${indexBuffer.length} is not a multiple of 3`);
if (indexBuffer.some((i) => i >= nVertices)) fail('index out of range');

const round = (x) => Math.round(x * 1e6) / 1e6;
const positions = [], uvs = [];
for (let i = 0; i < nVertices; i++) {
  positions.push(round(vertexBuffer[5 * i]), round(vertexBuffer[5 * i + 1]), round(vertexBuffer[5 * i + 2]));
  uvs.push(round(vertexBuffer[5 * i + 3]), round(vertexBuffer[5 * i + 4]));
}
mkdirSync(dirname(outPath), { recursive: true });
writeFileSync(outPath, JSON.stringify({
  source: { package: '@mediapipe/face_mesh', version: pkgVersion, member: entry.filename, license: 'Apache-2.0' },
  units: 'cm (MediaPipe canonical metric face; +y up, +z towards the viewer)',
  vertexCount: nVertices,
  triangleCount: indexBuffer.length / 3,
  positions, uvs, indices: indexBuffer,
}) + '\n');
console.log(`extract-face-mesh: ${nVertices} vertices, ${indexBuffer.length / 3} triangles -> ${outPath}`);
