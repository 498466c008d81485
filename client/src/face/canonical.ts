// The canonical face mesh generated at build time by scripts/extract-face-mesh.mjs.
import source from './generated/canonical_face_mesh.json';
import { FapDeformer, defaultInfluences } from './deform';
import { fapuFromNeutral } from './fapu';
import { landmarkOf } from './landmarks';
import { buildFaceMesh, type FaceMesh } from './mesh';

/**
 * A fresh copy of the canonical face mesh (mouth and eye openings cut), with the lips closed: MediaPipe's
 * canonical face has them ~5 mm apart, which reads as a gaping neutral.  They are brought together (to
 * `closure` of the gap) with the inner-lip FAP fields 4 and 5, so the closing is as smooth as any FAP and
 * leaves the FAPU points (mouth corners, nostrils) where they were.
 */
export function loadCanonicalFace(closure = 0.9): FaceMesh {
  const mesh = buildFaceMesh(source);
  if (closure <= 0) return mesh;
  const fapu = fapuFromNeutral(mesh.positions);
  const specs = defaultInfluences(mesh, fapu).filter((s) => s.fapId === 4 || s.fapId === 5);
  const closer = new FapDeformer(mesh, specs, fapu);
  const p = mesh.positions;
  const gap = p[3 * landmarkOf('2.2') + 1] - p[3 * landmarkOf('2.3') + 1];
  const half = (closure * gap) / 2 / fapu.mns;
  const out = new Float32Array(p.length);
  closer.apply(closer.bind([4, 5]), [half, half], out);
  return { ...mesh, positions: out };
}
