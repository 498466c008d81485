"""MediaPipe's canonical face model: the one fixed 3-D frame every tracked face is aligned to.

The model (468 vertices in face-mesh landmark order, metric: centimetres, +y up, +z towards the
viewer) is ``geometry_pipeline_metadata_landmarks.binarypb`` of MediaPipe's face-geometry module
(Apache-2.0).  The Python wheel ``mediapipe==0.10.21`` does not ship that data file (its
``modules/face_geometry/data/`` holds only ``__init__.py``), the npm package
``@mediapipe/face_mesh`` does, packed into ``face_mesh_solution_packed_assets.data`` with a file
table in ``face_mesh_solution_packed_assets_loader.js``.  It is read from there at run time,
never copied into the repository.  Looked up in order:

1. ``$MOUTHPIECE_FACE_MESH_DIR`` (a folder holding the npm package's files);
2. ``<repo>/client/node_modules/@mediapipe/face_mesh`` (installed by the client build);
3. ``<repo>/.venv-capture/face_mesh/package`` (``make -f mk/capture.mk capture-env`` unpacks
   the npm package there with ``npm pack``).

``canonical_face()`` returns it in image-like axes -- x towards image right, y *down*, z away
from the camera -- the axes of the tracker's pixel landmarks, so that a proper rotation maps one
onto the other.
"""

from __future__ import annotations

import json
import os
import re
import struct
from functools import lru_cache
from pathlib import Path

import numpy as np

from ..errors import MouthpieceError

MEMBER = "geometry_pipeline_metadata_landmarks.binarypb"
N_VERTICES = 468
_REPO = Path(__file__).resolve().parents[3]


class CanonicalFaceMissing(MouthpieceError, RuntimeError):
    """MediaPipe's canonical face model could not be found or read."""


def face_mesh_dirs() -> list[Path]:
    """Folders searched for the ``@mediapipe/face_mesh`` package files, in order."""
    dirs = []
    env = os.environ.get("MOUTHPIECE_FACE_MESH_DIR")
    if env:
        dirs.append(Path(env))
    dirs += [_REPO / "client" / "node_modules" / "@mediapipe" / "face_mesh",
             _REPO / ".venv-capture" / "face_mesh" / "package"]
    return dirs


def _varint(buf: bytes, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise CanonicalFaceMissing("truncated varint in the canonical face model")
        b = buf[pos]
        pos += 1
        result |= (b & 0x7F) << shift
        if not b & 0x80:
            return result, pos
        shift += 7


def _fields(buf: bytes):
    """(field number, wire type, value) of a protobuf message; value = bytes for length-delimited."""
    pos = 0
    while pos < len(buf):
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos:pos + 8], pos + 8
        elif wire == 2:
            n, pos = _varint(buf, pos)
            value, pos = buf[pos:pos + n], pos + n
        elif wire == 5:
            value, pos = buf[pos:pos + 4], pos + 4
        else:
            raise CanonicalFaceMissing(f"unsupported protobuf wire type {wire}")
        yield number, wire, value


def parse_geometry_metadata(buf: bytes) -> np.ndarray:
    """Vertex positions (468, 3) of ``GeometryPipelineMetadata.canonical_mesh`` (VERTEX_PT: x y z u v)."""
    mesh = next((v for f, w, v in _fields(buf) if f == 1 and w == 2), None)
    if mesh is None:
        raise CanonicalFaceMissing("canonical_mesh (field 1) missing from the geometry metadata")
    floats: list[float] = []
    for f, w, v in _fields(mesh):
        if f == 3 and w == 2:
            floats.extend(struct.unpack(f"<{len(v) // 4}f", v))
        elif f == 3 and w == 5:
            floats.append(struct.unpack("<f", v)[0])
    if len(floats) != 5 * N_VERTICES:
        raise CanonicalFaceMissing(f"canonical mesh has {len(floats)} floats, expected {5 * N_VERTICES}")
    return np.asarray(floats, dtype=float).reshape(N_VERTICES, 5)[:, :3]


def read_packed_member(package_dir: Path, member: str = MEMBER) -> bytes:
    """One file out of the npm package's packed Emscripten data file."""
    loader = (package_dir / "face_mesh_solution_packed_assets_loader.js").read_text(encoding="utf-8")
    match = re.search(r"loadPackage\((\{\"files\":.*?\})\)", loader, re.S)
    if not match:
        raise CanonicalFaceMissing(f"no file table in {package_dir}/face_mesh_solution_packed_assets_loader.js")
    table = json.loads(match.group(1))
    entry = next((f for f in table["files"] if f["filename"].endswith("/" + member)), None)
    if entry is None:
        raise CanonicalFaceMissing(f"{member} is not in the packed assets of {package_dir}")
    data = (package_dir / "face_mesh_solution_packed_assets.data").read_bytes()
    return data[entry["start"]:entry["end"]]


@lru_cache(maxsize=1)
def _canonical_cm() -> np.ndarray:
    tried = []
    for folder in face_mesh_dirs():
        if (folder / "face_mesh_solution_packed_assets.data").is_file():
            return parse_geometry_metadata(read_packed_member(folder))
        tried.append(str(folder))
    raise CanonicalFaceMissing(
        "MediaPipe's canonical face model not found (looked in " + ", ".join(tried)
        + "); run `make -f mk/capture.mk capture-env` or `npm ci` in client/, or set MOUTHPIECE_FACE_MESH_DIR")


def canonical_face() -> np.ndarray:
    """The canonical face (468, 3) in cm, image-like axes (x right, y down, z away from the camera)."""
    return _canonical_cm() * np.array([1.0, -1.0, -1.0])


def canonical_available() -> tuple[bool, str]:
    try:
        canonical_face()
    except CanonicalFaceMissing as exc:
        return False, str(exc)
    return True, ""
