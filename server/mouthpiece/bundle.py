"""The model bundle: the unit that is uploaded, stored, downloaded and loaded.

A bundle is a zip archive (``.mpb`` or ``.zip``) — or a directory with the same members unzipped —
holding exactly three members:

``manifest.json``
    ``format_version`` (1), ``id`` (slug), ``name``, ``created`` (ISO 8601 UTC), ``feature_config``
    (``FeatureConfig.to_dict()``), ``fap_ids`` and ``fap_units`` (from ``mouthpiece.faps.FAP_TABLE``),
    ``n_audio``, ``frame_rate`` (audio feature frames per second), ``decoder`` (``method``:
    ``"viterbi"|"posterior"``, ``lag_frames``), ``smoothing`` (``sigma_frames``), ``training``,
    ``evaluation``, ``hmm`` (a summary), ``feature_graph`` (input/output names) and ``members``
    (``{name: {"sha256": ..., "size": ...}}`` for the two other members).
``hmm.npz``
    The joint HMM's arrays (``JointHMM.to_arrays()``), read with ``allow_pickle=False``; a model with an
    audio front-end (:mod:`mouthpiece.features.frontend`) also keeps its arrays there as ``frontend.NAME``
    and describes it in the manifest's ``frontend``; its ``n_audio`` is then the front-end's output width.
``features.onnx``
    The feature graph (:func:`mouthpiece.features.onnx_graph.build_feature_graph`).

Nothing in a bundle is executable Python.  :func:`load_bundle` validates everything before a
model is used (see its docstring for the list); every failure is a :class:`BundleError` whose
message names the member, the field and the bad value.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import re
import stat
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from . import decoder_defaults
from .errors import InputError, ModelError
from .faps import FAP_TABLE
from .features.config import FeatureConfig

FORMAT_VERSION = 1
MANIFEST = "manifest.json"
HMM_MEMBER = "hmm.npz"
ONNX_MEMBER = "features.onnx"
MEMBERS = (MANIFEST, HMM_MEMBER, ONNX_MEMBER)

MAX_BYTES = 64 * 1024 * 1024
"""Default limit of a bundle file (compressed)."""
MAX_UNCOMPRESSED = 256 * 1024 * 1024
"""Default limit of the members' total uncompressed size."""
MAX_RATIO = 100.0
"""Largest uncompressed/compressed ratio accepted for a member larger than ``RATIO_MIN_SIZE``."""
RATIO_MIN_SIZE = 1024 * 1024
MAX_ONNX_IR_VERSION = 13
STOCHASTIC_TOL = 1e-6
MAX_FRONTEND_LOOKAHEAD = 100
"""Largest front-end context, in feature frames either side (1 s at 100 frames/s): bounds per-stream memory."""
PARITY_TOL = 1e-3

ID_RE = re.compile(r"[a-z0-9][a-z0-9._-]{0,63}")
_REQUIRED_KEYS: dict[str, type | tuple[type, ...]] = {
    "format_version": int,
    "id": str,
    "name": str,
    "created": str,
    "feature_config": dict,
    "fap_ids": list,
    "fap_units": list,
    "n_audio": int,
    "frame_rate": (int, float),
    "decoder": dict,
    "smoothing": dict,
    "training": dict,
    "evaluation": dict,
    "members": dict,
}
_HMM_ARRAYS = ("startprob", "transmat", "weights", "means", "covars")
FRONTEND_KINDS = ("running-norm+context+projection",)
DECODER_METHODS = decoder_defaults.METHODS


class BundleError(ModelError):
    """A model bundle is malformed, unsafe, inconsistent or computes the wrong features."""


@dataclass(frozen=True)
class Bundle:
    """A loaded, validated bundle.  Treat every field as read-only (models are shared between streams)."""

    manifest: Mapping[str, Any]
    feature_config: FeatureConfig
    fap_ids: tuple[int, ...]
    hmm: Any  # mouthpiece.hmm.JointHMM
    onnx_bytes: bytes = field(repr=False)
    id: str
    name: str
    sha256: str
    """sha256 of the bundle file (for a directory: of the canonical zip it exports to)."""
    frontend: Any = None  # mouthpiece.features.frontend.FrontEnd, or None (the paper: raw features)

    @property
    def n_audio(self) -> int:
        return int(self.manifest["n_audio"])

    @property
    def decoder(self) -> Mapping[str, Any]:
        return self.manifest["decoder"]

    @property
    def smoothing(self) -> Mapping[str, Any]:
        return self.manifest["smoothing"]

    @property
    def frame_rate(self) -> float:
        return float(self.manifest["frame_rate"])


# -- writing ----------------------------------------------------------------------------------------
def slugify(text: str) -> str:
    """A model id from a name: lower case, ``[a-z0-9._-]``, at most 64 characters."""
    slug = re.sub(r"[^a-z0-9._-]+", "-", text.lower()).strip("-._")[:64].strip("-._")
    if not slug:
        raise InputError(f"cannot make a model id from the name {text!r}; pass model_id=")
    return slug


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _hmm_arrays(hmm) -> dict[str, np.ndarray]:
    if isinstance(hmm, Mapping):
        arrays = {k: np.asarray(v) for k, v in hmm.items()}
        means = arrays.get("means")
        if means is not None and means.ndim == 3:  # a bare {startprob, transmat, weights, means, covars}
            arrays.setdefault("n_states", np.array(means.shape[0], dtype=np.int64))
            arrays.setdefault("n_mix", np.array(means.shape[1], dtype=np.int64))
            arrays.setdefault("covariance_type", np.array("full"))
        return arrays
    if hasattr(hmm, "to_arrays"):
        return hmm.to_arrays()
    raise InputError(f"hmm must be a JointHMM or a dict of arrays, got {type(hmm).__name__}")


FRONTEND_PREFIX = "frontend."


def _split_frontend(arrays: Mapping[str, np.ndarray]) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(HMM arrays, front-end arrays without their prefix) of one hmm.npz."""
    hmm = {k: v for k, v in arrays.items() if not k.startswith(FRONTEND_PREFIX)}
    frontend = {k[len(FRONTEND_PREFIX):]: v for k, v in arrays.items() if k.startswith(FRONTEND_PREFIX)}
    return hmm, frontend


def _npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    for key, value in arrays.items():
        if value.dtype == object:
            raise InputError(f"HMM array {key!r} has dtype object, which a bundle cannot store without pickle")
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def _json_safe(value: Any, where: str) -> Any:
    """Plain JSON types only (numpy scalars/arrays converted); non-finite floats refused."""
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v, f"{where}[{i}]") for i, v in enumerate(value)]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist(), where)
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        if not math.isfinite(float(value)):
            raise InputError(f"{where} is {float(value)}, JSON needs a finite number")
        return float(value)
    if value is None or isinstance(value, str):
        return value
    if isinstance(value, Path):
        return str(value)
    raise InputError(f"{where} has type {type(value).__name__}, which is not JSON data")


def build_members(
    *,
    hmm,
    feature_config: FeatureConfig,
    fap_ids,
    n_audio: int,
    name: str,
    model_id: str | None = None,
    decoder: Mapping[str, Any] | None = None,
    smoothing: Mapping[str, Any] | None = None,
    training: Mapping[str, Any] | None = None,
    evaluation: Mapping[str, Any] | None = None,
    onnx_bytes: bytes | None = None,
    created: datetime | None = None,
    frontend=None,
) -> dict[str, bytes]:
    """The three members' bytes (the manifest last, with the others' checksums)."""
    from .features.onnx_graph import FEATURES_OUTPUT, PCM_INPUT, build_feature_graph, graph_metadata

    if not isinstance(feature_config, FeatureConfig):
        raise InputError(f"feature_config must be a FeatureConfig, got {type(feature_config).__name__}")
    fap_ids = [int(f) for f in fap_ids]
    unknown = [f for f in fap_ids if f not in FAP_TABLE]
    if unknown:
        raise InputError(f"FAPs {unknown} are not in the FAP table; supported: {sorted(FAP_TABLE)}")
    model_id = slugify(name) if model_id is None else model_id
    if not ID_RE.fullmatch(model_id):
        raise InputError(f"model id {model_id!r} is not a slug (1-64 of a-z 0-9 . _ -, starting with a letter or digit)")
    decoder = {"method": decoder_defaults.METHOD, "lag_frames": decoder_defaults.LAG_FRAMES, **(decoder or {})}
    smoothing = {"sigma_frames": decoder_defaults.SIGMA_FRAMES, **(smoothing or {})}
    arrays = _hmm_arrays(hmm)
    stored = dict(arrays)
    if frontend is not None:
        if int(n_audio) != frontend.n_outputs:
            raise InputError(f"n_audio {n_audio} must be the front-end's output width {frontend.n_outputs}")
        if frontend.n_inputs != feature_config.n_features:
            raise InputError(f"the front-end takes {frontend.n_inputs} features, feature_config yields {feature_config.n_features}")
        stored.update({FRONTEND_PREFIX + k: v for k, v in frontend.to_arrays().items()})
    hmm_bytes = _npz_bytes(stored)
    if onnx_bytes is None:
        onnx_bytes = build_feature_graph(feature_config).SerializeToString()
    means = np.asarray(arrays["means"])
    created = created or datetime.now(UTC)
    manifest = {
        "format_version": FORMAT_VERSION,
        "id": model_id,
        "name": str(name),
        "created": created.astimezone(UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "feature_config": feature_config.to_dict(),
        "feature_names": feature_config.feature_names(),
        "fap_ids": fap_ids,
        "fap_units": [FAP_TABLE[f].unit for f in fap_ids],
        "n_audio": int(n_audio),
        "frame_rate": feature_config.frame_rate,
        "decoder": dict(decoder),
        "smoothing": dict(smoothing),
        "training": dict(training or {}),
        "evaluation": dict(evaluation or {}),
        "hmm": {
            "n_states": int(means.shape[0]),
            "n_mix": int(means.shape[1]) if means.ndim == 3 else 1,
            "n_dims": int(means.shape[-1]),
            "covariance_type": str(arrays.get("covariance_type", "full")),
        },
        "feature_graph": {
            "input": PCM_INPUT,
            "output": FEATURES_OUTPUT,
            "compute_dtype": graph_metadata(onnx_bytes).get("compute_dtype", "unknown"),
        },
        "members": {
            HMM_MEMBER: {"sha256": _sha256(hmm_bytes), "size": len(hmm_bytes)},
            ONNX_MEMBER: {"sha256": _sha256(onnx_bytes), "size": len(onnx_bytes)},
        },
    }
    if frontend is not None:
        manifest["frontend"] = frontend.describe()
    manifest_bytes = (json.dumps(_json_safe(manifest, "manifest"), indent=2, sort_keys=True) + "\n").encode()
    return {MANIFEST: manifest_bytes, HMM_MEMBER: hmm_bytes, ONNX_MEMBER: onnx_bytes}


def _zip_bytes(members: Mapping[str, bytes]) -> bytes:
    """A deterministic zip of the members (fixed order and timestamps, regular files 0644)."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name in MEMBERS:
            info = zipfile.ZipInfo(name, date_time=(1980, 1, 1, 0, 0, 0))
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = (stat.S_IFREG | 0o644) << 16
            zf.writestr(info, members[name])
    return buf.getvalue()


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_bytes(data)
    tmp.replace(path)


def write_bundle(path: str | Path, *, validate: bool = True, **kwargs) -> Path:
    """Write a bundle file (zip).  Keyword arguments: those of :func:`build_members`
    (``hmm, feature_config, fap_ids, n_audio, name, model_id=None, decoder=, smoothing=, training=,
    evaluation=``).  With ``validate`` (default) the result is loaded back through every check
    first, so that no invalid bundle is ever written."""
    path = Path(path)
    data = _zip_bytes(build_members(**kwargs))
    if validate:
        load_bundle(data, max_bytes=max(MAX_BYTES, len(data)))
    _atomic_write(path, data)
    return path


def export_bundle(model_dir: str | Path, out: str | Path) -> Path:
    """Zip a model directory (the bundle members, unzipped) into one bundle file, after validating it."""
    model_dir, out = Path(model_dir), Path(out)
    if model_dir.is_file():  # already a bundle: validate and copy
        data = model_dir.read_bytes()
        load_bundle(data)
    else:
        members = _read_directory(model_dir, MAX_UNCOMPRESSED)
        data = _zip_bytes(members)
        load_bundle(data)
    _atomic_write(out, data)
    return out


# -- reading: archive safety -------------------------------------------------------------------------
def _check_member_name(name: str) -> None:
    if name.startswith(("/", "\\")) or re.match(r"^[A-Za-z]:", name):
        raise BundleError(f"bundle member {name!r} has an absolute path")
    parts = re.split(r"[\\/]", name)
    if ".." in parts:
        raise BundleError(f"bundle member {name!r} has a '..' path component (path traversal)")
    if name not in MEMBERS:
        raise BundleError(f"unexpected bundle member {name!r}; a bundle holds exactly {list(MEMBERS)}")


def _read_zip(data: bytes, max_uncompressed: int) -> dict[str, bytes]:
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
    except zipfile.BadZipFile as exc:
        raise BundleError(f"the bundle is not a zip archive: {exc}") from None
    with zf:
        infos = zf.infolist()
        seen: set[str] = set()
        total = 0
        for info in infos:
            name = info.filename
            _check_member_name(name)
            if name in seen:
                raise BundleError(f"bundle member {name!r} appears twice")
            seen.add(name)
            mode = info.external_attr >> 16
            if stat.S_ISLNK(mode):
                raise BundleError(f"bundle member {name!r} is a symbolic link")
            if info.is_dir() or stat.S_IFMT(mode) not in (0, stat.S_IFREG):  # 0: no type recorded
                raise BundleError(f"bundle member {name!r} is not a regular file")
            if info.flag_bits & 0x1:
                raise BundleError(f"bundle member {name!r} is encrypted")
            total += info.file_size
            if total > max_uncompressed:
                raise BundleError(f"bundle members' uncompressed size exceeds the limit of {max_uncompressed} bytes")
            ratio = info.file_size / max(info.compress_size, 1)
            if info.file_size > RATIO_MIN_SIZE and ratio > MAX_RATIO:
                raise BundleError(
                    f"bundle member {name!r} expands {ratio:.0f}x ({info.compress_size} -> {info.file_size} bytes), "
                    f"more than the {MAX_RATIO:.0f}x limit (zip bomb?)"
                )
        missing = [m for m in MEMBERS if m not in seen]
        if missing:
            raise BundleError(f"bundle is missing members {missing}")
        members = {}
        for info in infos:
            try:
                with zf.open(info) as fh:
                    # Never trust the declared size: read at most one byte past it.
                    content = fh.read(info.file_size + 1)
            except (zipfile.BadZipFile, OSError, EOFError, NotImplementedError) as exc:
                raise BundleError(f"bundle member {info.filename!r} cannot be read: {exc}") from None
            if len(content) != info.file_size:
                raise BundleError(f"bundle member {info.filename!r} is larger than its declared size {info.file_size}")
            members[info.filename] = content
        return members


def _read_directory(directory: Path, max_uncompressed: int) -> dict[str, bytes]:
    if not directory.is_dir():
        raise BundleError(f"model directory {directory} does not exist")
    names = sorted(p.name for p in directory.iterdir())
    for name in names:
        if name.startswith(".") and name not in MEMBERS:
            continue  # editor/OS droppings such as .DS_Store are ignored in a directory
        _check_member_name(name)
    missing = [m for m in MEMBERS if m not in names]
    if missing:
        raise BundleError(f"model directory {directory} is missing members {missing}")
    members, total = {}, 0
    for name in MEMBERS:
        path = directory / name
        if path.is_symlink():
            raise BundleError(f"bundle member {name!r} is a symbolic link")
        if not path.is_file():
            raise BundleError(f"bundle member {name!r} is not a regular file")
        total += path.stat().st_size
        if total > max_uncompressed:
            raise BundleError(f"bundle members' uncompressed size exceeds the limit of {max_uncompressed} bytes")
        members[name] = path.read_bytes()
    return members


# -- reading: content ----------------------------------------------------------------------------
def _manifest(data: bytes) -> dict[str, Any]:
    try:
        manifest = json.loads(data.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise BundleError(f"manifest.json is not valid UTF-8 JSON: {exc}") from None
    if not isinstance(manifest, dict):
        raise BundleError(f"manifest.json must hold a JSON object, got {type(manifest).__name__}")
    if "format_version" not in manifest:
        raise BundleError("manifest.json has no format_version")
    version = manifest["format_version"]
    if version != FORMAT_VERSION or isinstance(version, bool):
        raise BundleError(f"unsupported bundle format_version {version!r}; this version reads {FORMAT_VERSION}")
    missing = [k for k in _REQUIRED_KEYS if k not in manifest]
    if missing:
        raise BundleError(f"manifest.json is missing keys {missing}")
    for key, types in _REQUIRED_KEYS.items():
        value = manifest[key]
        if not isinstance(value, types) or isinstance(value, bool):
            want = types.__name__ if isinstance(types, type) else "/".join(t.__name__ for t in types)
            raise BundleError(f"manifest.json: {key} must be {want}, got {type(value).__name__} {value!r:.60}")
    if not ID_RE.fullmatch(manifest["id"]):
        raise BundleError(f"manifest.json: id {manifest['id']!r} is not a slug (1-64 of a-z 0-9 . _ -)")
    try:
        datetime.fromisoformat(manifest["created"].replace("Z", "+00:00"))
    except ValueError:
        raise BundleError(f"manifest.json: created {manifest['created']!r} is not an ISO 8601 time") from None
    return manifest


def _check_checksums(manifest: Mapping[str, Any], members: Mapping[str, bytes]) -> None:
    listed = manifest["members"]
    expected = sorted(m for m in MEMBERS if m != MANIFEST)
    if sorted(listed) != expected:
        raise BundleError(f"manifest.json: members must list {expected}, got {sorted(listed)}")
    for name in expected:
        entry = listed[name]
        digest = entry.get("sha256") if isinstance(entry, dict) else None
        if not isinstance(digest, str):
            raise BundleError(f"manifest.json: members.{name}.sha256 is missing")
        actual = _sha256(members[name])
        if actual != digest:
            raise BundleError(f"checksum mismatch for {name}: manifest says {digest[:16]}..., content is {actual[:16]}...")


def _check_semantics(manifest: Mapping[str, Any]) -> tuple[FeatureConfig, tuple[int, ...]]:
    try:
        config = FeatureConfig.from_dict(manifest["feature_config"])
    except (InputError, TypeError) as exc:
        raise BundleError(f"manifest.json: feature_config is invalid: {exc}") from None
    fap_ids = manifest["fap_ids"]
    if not fap_ids or not all(isinstance(f, int) and not isinstance(f, bool) for f in fap_ids):
        raise BundleError(f"manifest.json: fap_ids must be a non-empty list of integers, got {fap_ids!r:.80}")
    unknown = [f for f in fap_ids if f not in FAP_TABLE]
    if unknown:
        raise BundleError(f"manifest.json: FAPs {unknown} are not in the FAP table {sorted(FAP_TABLE)}")
    if len(set(fap_ids)) != len(fap_ids):
        raise BundleError(f"manifest.json: fap_ids has duplicates: {fap_ids}")
    units = [FAP_TABLE[f].unit for f in fap_ids]
    if manifest["fap_units"] != units:
        raise BundleError(f"manifest.json: fap_units {manifest['fap_units']} do not match the FAP table's {units}")
    if "frontend" in manifest:
        if not isinstance(manifest["frontend"], dict) or manifest["frontend"].get("kind") not in FRONTEND_KINDS:
            raise BundleError(f"manifest.json: frontend must be an object with kind in {FRONTEND_KINDS}")
    elif manifest["n_audio"] != config.n_features:
        raise BundleError(
            f"manifest.json: n_audio is {manifest['n_audio']}, but feature_config yields {config.n_features} features"
        )
    if not math.isclose(float(manifest["frame_rate"]), config.frame_rate, rel_tol=1e-9):
        raise BundleError(f"manifest.json: frame_rate {manifest['frame_rate']} != sr/hop_length = {config.frame_rate}")
    decoder = manifest["decoder"]
    if decoder.get("method") not in DECODER_METHODS:
        raise BundleError(f"manifest.json: decoder.method must be one of {list(DECODER_METHODS)}, got {decoder.get('method')!r}")
    lag = decoder.get("lag_frames")
    if not isinstance(lag, int) or isinstance(lag, bool) or lag < 0:
        raise BundleError(f"manifest.json: decoder.lag_frames must be an integer >= 0, got {lag!r}")
    sigma = manifest["smoothing"].get("sigma_frames")
    if not isinstance(sigma, (int, float)) or isinstance(sigma, bool) or not math.isfinite(sigma) or sigma < 0:
        raise BundleError(f"manifest.json: smoothing.sigma_frames must be a finite number >= 0, got {sigma!r}")
    return config, tuple(fap_ids)


def _load_hmm_arrays(data: bytes) -> dict[str, np.ndarray]:
    if not data.startswith(b"PK"):
        raise BundleError("hmm.npz is not a valid npz file (no zip header)")
    try:
        with np.load(io.BytesIO(data), allow_pickle=False) as npz:
            arrays = {key: npz[key] for key in npz.files}
    except ValueError as exc:  # object arrays need pickle
        raise BundleError(f"hmm.npz cannot be read without pickle: {exc}") from None
    except (OSError, zipfile.BadZipFile, EOFError) as exc:
        raise BundleError(f"hmm.npz is not a valid npz file: {exc}") from None
    missing = [k for k in _HMM_ARRAYS if k not in arrays]
    if missing:
        raise BundleError(f"hmm.npz is missing arrays {missing}")
    return arrays


def check_hmm_arrays(arrays: Mapping[str, np.ndarray], n_dims: int) -> None:
    """Shapes, finiteness, stochastic rows (tolerance 1e-6), positive-definite covariances."""
    try:
        pi, A, w, mu, cov = (np.asarray(arrays[k], dtype=np.float64) for k in _HMM_ARRAYS)
    except (TypeError, ValueError) as exc:
        raise BundleError(f"hmm.npz: parameters are not numeric: {exc}") from None
    if mu.ndim != 3:
        raise BundleError(f"hmm.npz: means must have shape (N, M, D), got {mu.shape}")
    N, M, D = mu.shape
    shapes = {"startprob": (pi, (N,)), "transmat": (A, (N, N)), "weights": (w, (N, M)), "covars": (cov, (N, M, D, D))}
    for key, (value, shape) in shapes.items():
        if value.shape != shape:
            raise BundleError(f"hmm.npz: {key} has shape {value.shape}, expected {shape} for means {mu.shape}")
    for key, value in (("startprob", pi), ("transmat", A), ("weights", w), ("means", mu), ("covars", cov)):
        bad = ~np.isfinite(value)
        if bad.any():
            raise BundleError(f"hmm.npz: {key} has {int(bad.sum())} non-finite values (first at {np.argwhere(bad)[0].tolist()})")
    for key, value in (("startprob", pi[None, :]), ("transmat", A), ("weights", w)):
        if (value < 0).any():
            raise BundleError(f"hmm.npz: {key} has negative probabilities (min {value.min():.3g})")
        sums = value.sum(axis=1)
        worst = int(np.argmax(np.abs(sums - 1.0)))
        if abs(sums[worst] - 1.0) > STOCHASTIC_TOL:
            row = "" if key == "startprob" else f" row {worst}"
            raise BundleError(f"hmm.npz: {key}{row} sums to {sums[worst]:.9g}, not 1 (tolerance {STOCHASTIC_TOL:g})")
    if not np.allclose(cov, np.swapaxes(cov, -1, -2), rtol=1e-9, atol=1e-12):
        raise BundleError("hmm.npz: covars are not symmetric")
    for i in range(N):
        for m in range(M):
            try:
                np.linalg.cholesky(cov[i, m])
            except np.linalg.LinAlgError:
                raise BundleError(
                    f"hmm.npz: covariance of state {i} component {m} is not positive-definite (Cholesky failed; "
                    f"smallest eigenvalue {np.linalg.eigvalsh(cov[i, m]).min():.3g})"
                ) from None
    if D != n_dims:
        raise BundleError(f"hmm.npz: the HMM has {D} dimensions, the manifest declares n_audio + len(fap_ids) = {n_dims}")


def test_signal(config: FeatureConfig, seconds: float = 0.25) -> np.ndarray:
    """The fixed check signal: a 100 Hz -> sr/2.5 chirp plus seeded noise, float32 at ``config.sr``."""
    n = int(round(seconds * config.sr))
    t = np.arange(n) / config.sr
    f0, f1 = 100.0, config.sr / 2.5
    phase = 2 * np.pi * (f0 * t + (f1 - f0) * t**2 / (2 * seconds))
    noise = np.random.default_rng(1234).standard_normal(n)
    envelope = np.minimum(1.0, 4 * t / seconds)  # a fade-in, so that the floor and the loud part both occur
    return (0.5 * envelope * np.sin(phase) + 0.02 * noise).astype(np.float32)


def check_feature_graph(onnx_bytes: bytes, config: FeatureConfig) -> None:
    """The graph is valid ONNX, IR <= 13, has the declared I/O, and matches librosa on the test signal."""
    import onnx

    from .features.onnx_graph import FEATURES_OUTPUT, PCM_INPUT, make_session
    from .features.reference import mfcc

    try:
        model = onnx.load_model_from_string(onnx_bytes)
        onnx.checker.check_model(model)
    except Exception as exc:  # onnx raises DecodeError, ValidationError, ...
        raise BundleError(f"features.onnx is not a valid ONNX model: {str(exc)[:300]}") from None
    if model.ir_version > MAX_ONNX_IR_VERSION:
        raise BundleError(
            f"features.onnx has IR version {model.ir_version}; at most {MAX_ONNX_IR_VERSION} (onnxruntime-web) is accepted"
        )
    inputs = [(i.name, i.type.tensor_type.elem_type, len(i.type.tensor_type.shape.dim)) for i in model.graph.input]
    if inputs != [(PCM_INPUT, onnx.TensorProto.FLOAT, 1)]:
        raise BundleError(f"features.onnx must take one 1-D float input {PCM_INPUT!r}, got (name, type, rank) {inputs}")
    outputs = model.graph.output
    if len(outputs) != 1 or outputs[0].name != FEATURES_OUTPUT:
        raise BundleError(f"features.onnx must have one output {FEATURES_OUTPUT!r}, got {[o.name for o in outputs]}")
    dims = [d.dim_value if d.HasField("dim_value") else None for d in outputs[0].type.tensor_type.shape.dim]
    if outputs[0].type.tensor_type.elem_type != onnx.TensorProto.FLOAT or len(dims) != 2 or dims[1] != config.n_features:
        raise BundleError(
            f"features.onnx output {FEATURES_OUTPUT!r} must be float (n_frames, {config.n_features}), got dims {dims}"
        )
    session = make_session(onnx_bytes)
    y = test_signal(config)
    try:
        got = session.run([FEATURES_OUTPUT], {PCM_INPUT: y})[0]
    except Exception as exc:
        raise BundleError(f"features.onnx fails on the test signal: {str(exc)[:300]}") from None
    want = mfcc(y, config.sr, config)
    if got.shape != want.shape:
        raise BundleError(f"features.onnx yields shape {got.shape} on the test signal, the reference {want.shape}")
    err = np.abs(got.astype(np.float64) - want)
    if not np.all(np.isfinite(err)) or err.max() > PARITY_TOL:
        t, d = np.unravel_index(int(np.nanargmax(np.where(np.isfinite(err), err, np.inf))), err.shape)
        raise BundleError(
            f"features.onnx does not compute the declared features: max abs error {float(err[t, d]):.3g} "
            f"(> {PARITY_TOL:g}) vs the librosa reference at frame {t}, feature {d}"
        )


def load_bundle(
    source: str | Path | bytes,
    *,
    max_bytes: int = MAX_BYTES,
    max_uncompressed: int = MAX_UNCOMPRESSED,
    check_graph: bool = True,
) -> Bundle:
    """Read and validate a bundle (zip file path, zip bytes, or a directory of the members).

    Checks, in order: size limits; archive safety (no absolute paths, no ``..``, no links, no
    other members, bounded uncompressed size and expansion ratio); the manifest (format version,
    required keys and their types, id slug); the members' sha256; the feature config, FAP ids and
    units, decoder and smoothing defaults; the HMM arrays (read without pickle: shapes, finite,
    stochastic ``pi``, ``A`` and weights, Cholesky of every covariance, ``D == n_audio + len(fap_ids)``);
    the ONNX graph (valid, IR <= 13, I/O names and shapes, and, unless ``check_graph=False``, its
    output on :func:`test_signal` within 1e-3 of the librosa reference).
    """
    if isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
        if len(data) > max_bytes:
            raise BundleError(f"bundle is {len(data)} bytes, larger than the limit of {max_bytes} bytes")
        members = _read_zip(data, max_uncompressed)
    else:
        path = Path(source)
        if path.is_dir():
            members = _read_directory(path, max_uncompressed)
            data = _zip_bytes(members)
        elif path.is_file():
            size = path.stat().st_size
            if size > max_bytes:
                raise BundleError(f"bundle {path} is {size} bytes, larger than the limit of {max_bytes} bytes")
            data = path.read_bytes()
            members = _read_zip(data, max_uncompressed)
        else:
            raise BundleError(f"bundle {path} does not exist")

    manifest = _manifest(members[MANIFEST])
    _check_checksums(manifest, members)
    config, fap_ids = _check_semantics(manifest)
    arrays, frontend = _load_frontend(_load_hmm_arrays(members[HMM_MEMBER]), manifest, config)
    check_hmm_arrays(arrays, int(manifest["n_audio"]) + len(fap_ids))
    onnx_bytes = members[ONNX_MEMBER]
    if check_graph:
        check_feature_graph(onnx_bytes, config)

    from .hmm import JointHMM

    # Rows passed the 1e-6 check above; renormalise them so the estimator's stricter check holds.
    arrays = dict(arrays)
    for key in ("startprob", "transmat", "weights"):
        value = np.asarray(arrays[key], dtype=np.float64)
        arrays[key] = value / value.sum(axis=-1, keepdims=True)
    try:
        hmm = JointHMM.from_arrays(arrays)
    except (ModelError, InputError, KeyError, TypeError, ValueError) as exc:
        raise BundleError(f"hmm.npz: {exc}") from None
    return Bundle(
        manifest=manifest,
        feature_config=config,
        fap_ids=fap_ids,
        hmm=hmm,
        onnx_bytes=onnx_bytes,
        id=manifest["id"],
        name=manifest["name"],
        sha256=_sha256(data),
        frontend=frontend,
    )


def _load_frontend(arrays: Mapping[str, np.ndarray], manifest: Mapping[str, Any], config: FeatureConfig):
    """(HMM arrays, FrontEnd or None): the front-end's arrays must be there exactly when the manifest
    declares one, take ``config``'s features and yield ``n_audio``."""
    from .features.frontend import FrontEnd

    hmm_arrays, fe_arrays = _split_frontend(arrays)
    declared = "frontend" in manifest
    if not declared:
        if fe_arrays:
            raise BundleError("hmm.npz holds front-end arrays but manifest.json declares no frontend")
        return hmm_arrays, None
    try:
        frontend = FrontEnd.from_arrays(fe_arrays)
    except (ModelError, InputError, TypeError, ValueError) as exc:
        raise BundleError(f"hmm.npz: front-end: {exc}") from None
    if frontend.n_inputs != config.n_features:
        raise BundleError(f"hmm.npz: the front-end takes {frontend.n_inputs} features, feature_config yields {config.n_features}")
    if frontend.n_outputs != manifest["n_audio"]:
        raise BundleError(f"manifest.json: n_audio is {manifest['n_audio']}, the front-end yields {frontend.n_outputs}")
    if frontend.lookahead_frames > MAX_FRONTEND_LOOKAHEAD or frontend.history_frames > MAX_FRONTEND_LOOKAHEAD:
        raise BundleError(f"hmm.npz: the front-end's context {frontend.offsets[0]}..{frontend.offsets[-1]} frames "
                          f"exceeds +-{MAX_FRONTEND_LOOKAHEAD}")
    return hmm_arrays, frontend


def inspect_bundle(source: str | Path | bytes) -> dict[str, Any]:
    """A human summary of a bundle (for ``mouthpiece inspect``); raises BundleError if it is invalid."""
    bundle = load_bundle(source)
    m = bundle.manifest
    config = bundle.feature_config
    return {
        "id": bundle.id,
        "name": bundle.name,
        "created": m["created"],
        "sha256": bundle.sha256,
        "format_version": m["format_version"],
        "features": {
            "n_features": config.n_features,
            "names": config.feature_names(),
            "sr": config.sr,
            "frame_rate": config.frame_rate,
            "lookahead_ms": 1000.0 * config.lookahead_samples / config.sr,
            "config": config.to_dict(),
        },
        "faps": [{"id": f, "name": FAP_TABLE[f].name, "unit": FAP_TABLE[f].unit} for f in bundle.fap_ids],
        "frontend": m.get("frontend"),
        "hmm": m.get("hmm", {}),
        "decoder": dict(m["decoder"]),
        "smoothing": dict(m["smoothing"]),
        "training": m["training"],
        "evaluation": m["evaluation"],
        "members": m["members"],
        "checks": "all passed (checksums, archive safety, HMM parameters, ONNX graph parity with librosa <= 1e-3)",
    }
