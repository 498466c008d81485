// The canonical face mesh generated at build time by scripts/extract-face-mesh.mjs.
import source from './generated/canonical_face_mesh.json';
import { buildFaceMesh, type FaceMesh } from './mesh';

/** A fresh copy of the canonical face mesh (mouth and eye openings cut). */
export function loadCanonicalFace(): FaceMesh {
  return buildFaceMesh(source);
}
