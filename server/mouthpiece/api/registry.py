"""The model registry: validated bundles on disk under ``data_dir/models/{id}/``, plus the default model.

Layout::

    models/{id}/bundle        the uploaded bundle file, byte for byte
    models/{id}/meta.json     ModelInfo as JSON (written before the directory becomes visible)
    models/.incoming/         uploads being received and directories being staged
    models/.trash/            a replaced model's old directory, for the moment of the swap
    models/.locks/{id}.lock   fcntl lock file, so that several processes sharing data_dir serialise too

Writes are atomic: an upload is streamed to ``.incoming``, validated, staged as a complete directory
(files fsynced), and made visible with one ``rename``; a replacement moves the old directory to ``.trash``
first. A failed or interrupted upload leaves nothing under ``models/{id}``; ``start()`` cleans
``.incoming`` and puts back a trashed directory whose replacement never arrived. Per model id an asyncio
lock (within the process) and a file lock (across processes) make concurrent uploads and deletes of the
same id safe; different ids proceed in parallel.

Several processes may share ``data_dir`` (the server replicas of docker-compose.yml): every read
(:meth:`Registry.list`, :meth:`Registry.resolve`, an upload's or delete's existence check) first
:meth:`Registry.refresh` es the index from the directory, so a model stored or deleted by one replica is seen by
all; start-up recovery leaves other processes' live uploads and swaps alone.

Loaded bundles are cached and shared read-only by every session that uses them. The registry raises
domain errors only (``UnknownModelError``, ``ModelExistsError``, ``ProtectedModelError``,
``InvalidModelIdError``); the API layer maps them to statuses.
"""

from __future__ import annotations

import asyncio
import contextlib
import datetime as _dt
import fcntl
import hashlib
import json
import logging
import os
import re
import shutil
import time
import uuid
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from mouthpiece.errors import InputError, ModelError, MouthpieceError

log = logging.getLogger("mouthpiece.api.registry")

MODEL_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
BUNDLE_FILE = "bundle"
META_FILE = "meta.json"
STALE_UPLOAD_S = 900.0
"""An entry of ``.incoming`` untouched this long (s) belongs to a dead process; younger ones may be live."""


class UnknownModelError(MouthpieceError, LookupError):
    """No registered model has this id."""


class ModelExistsError(MouthpieceError):
    """A model with this id is already registered (upload without replace)."""


class ProtectedModelError(MouthpieceError):
    """The default model cannot be deleted or replaced through the API."""


class InvalidModelIdError(InputError):
    """A model id that cannot name a directory safely."""


def check_model_id(model_id: str) -> str:
    if not isinstance(model_id, str) or not MODEL_ID_RE.fullmatch(model_id):
        raise InvalidModelIdError(
            f"model id {str(model_id)[:80]!r} is not valid: use 1-64 characters of A-Z a-z 0-9 . _ -, "
            f"starting with a letter or digit")
    return model_id


@dataclass(frozen=True)
class ModelInfo:
    """What the registry tells about a model (the REST metadata)."""

    id: str
    name: str
    default: bool
    size_bytes: int
    sha256: str
    uploaded_at: str
    sample_rate: int
    feature_rate: float
    fap_ids: list[int]
    manifest: dict[str, Any] = field(default_factory=dict)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ModelInfo:
        return cls(id=str(data["id"]), name=str(data["name"]), default=bool(data.get("default", False)),
                   size_bytes=int(data["size_bytes"]), sha256=str(data["sha256"]),
                   uploaded_at=str(data["uploaded_at"]), sample_rate=int(data["sample_rate"]),
                   feature_rate=float(data["feature_rate"]), fap_ids=[int(x) for x in data["fap_ids"]],
                   manifest=dict(data.get("manifest") or {}))


def describe_bundle(bundle: Any, *, size_bytes: int, sha256: str, default: bool = False,
                    uploaded_at: str | None = None) -> ModelInfo:
    """ModelInfo of a loaded bundle (duck-typed on ``mouthpiece.bundle.Bundle``)."""
    cfg = bundle.feature_config
    manifest = bundle.manifest if isinstance(bundle.manifest, dict) else dict(bundle.manifest)
    return ModelInfo(
        id=str(bundle.id), name=str(bundle.name or bundle.id), default=default, size_bytes=int(size_bytes),
        sha256=sha256, uploaded_at=uploaded_at or _now(), sample_rate=int(cfg.sr),
        feature_rate=float(cfg.sr / cfg.hop_length), fap_ids=[int(f) for f in bundle.fap_ids],
        manifest=json.loads(json.dumps(manifest, default=str)))


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_file_atomic(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def sha256_file(path: Path) -> tuple[str, int]:
    h, n = hashlib.sha256(), 0
    with open(path, "rb") as f:
        while chunk := f.read(1 << 20):
            h.update(chunk)
            n += len(chunk)
    return h.hexdigest(), n


def _default_loader() -> Callable[..., Any]:
    from mouthpiece.bundle import load_bundle  # noqa: PLC0415 - the bundle module is heavy (onnxruntime)

    return load_bundle


@dataclass
class _Entry:
    info: ModelInfo
    path: Path                     # the bundle file (or directory, for a default model given as one)
    bundle: Any | None = None      # cached loaded Bundle, shared read-only
    model: Any | None = None       # cached SynthesisModel prepared from it, shared read-only
    inode: int | None = None       # of models/{id}/ when read (None: the default model)


class Registry:
    """Validated model bundles by id. Build one per app (in the lifespan), then ``await start()``."""

    def __init__(self, models_dir: Path, *, max_bytes: int, max_uncompressed: int,
                 loader: Callable[..., Any] | None = None) -> None:
        self.models_dir = Path(models_dir)
        self.max_bytes = max_bytes
        self.max_uncompressed = max_uncompressed
        self._loader = loader
        self._entries: dict[str, _Entry] = {}
        self._locks: dict[str, asyncio.Lock] = {}
        self._shadowed: set[str] = set()  # stored ids hidden by the default model (warned once)
        self.default_id: str | None = None

    # ── set-up ──

    @property
    def incoming_dir(self) -> Path:
        return self.models_dir / ".incoming"

    @property
    def _trash_dir(self) -> Path:
        return self.models_dir / ".trash"

    @property
    def _locks_dir(self) -> Path:
        return self.models_dir / ".locks"

    def load(self, source: Path | bytes) -> Any:
        """Load and fully validate a bundle (blocking; raises ``ModelError``/``BundleError``)."""
        loader = self._loader or _default_loader()
        return loader(source, max_bytes=self.max_bytes, max_uncompressed=self.max_uncompressed)

    async def start(self) -> None:
        """Create the directories, recover from an interrupted swap, and index the stored models."""
        await asyncio.to_thread(self._recover)
        await asyncio.to_thread(self.refresh)
        log.info("registry ready", extra={"fields": {"models": sorted(self._entries), "dir": str(self.models_dir)}})

    def _recover(self) -> None:
        """Undo what a process that died mid-write left behind, without disturbing live writers of other
        processes sharing ``data_dir``: only uploads untouched for ``STALE_UPLOAD_S`` are removed, and a
        trashed directory is restored under its model's file lock (a live swap holds it)."""
        for d in (self.models_dir, self.incoming_dir, self._trash_dir, self._locks_dir):
            d.mkdir(parents=True, exist_ok=True)
        now = time.time()
        for p in self.incoming_dir.iterdir():
            try:
                if now - p.lstat().st_mtime < STALE_UPLOAD_S:
                    continue  # perhaps another process's upload in progress
            except FileNotFoundError:
                continue
            log.info("removing an unfinished upload %s", p.name)
            shutil.rmtree(p, ignore_errors=True) if p.is_dir() and not p.is_symlink() else p.unlink(missing_ok=True)
        for p in self._trash_dir.iterdir():
            model_id = p.name.rsplit(".", 1)[0]
            if p.name.endswith(".deleted") or not MODEL_ID_RE.fullmatch(model_id):
                shutil.rmtree(p, ignore_errors=True)
                continue
            with self._file_lock(model_id):
                if not p.exists():
                    continue  # the swap finished meanwhile
                target = self.models_dir / model_id
                if not target.exists() and (p / META_FILE).is_file():
                    log.warning("restoring model %s: its replacement was interrupted", model_id)
                    os.rename(p, target)
                else:
                    shutil.rmtree(p, ignore_errors=True)

    def refresh(self) -> None:
        """Bring the index up to date with the disk, where other processes sharing ``data_dir`` (the
        replicas of docker-compose.yml) store and delete models too. One ``scandir`` when nothing changed;
        a model directory is (re)read only when it is new or was replaced (a new inode: every store renames
        a freshly staged directory into place). Cached bundles of unchanged models are kept."""
        try:
            listing = {e.name: e.inode() for e in os.scandir(self.models_dir)
                       if not e.name.startswith(".") and e.is_dir(follow_symlinks=False)}
        except FileNotFoundError:
            listing = {}
        entries = {mid: e for mid, e in self._entries.items() if e.info.default}
        for name, inode in sorted(listing.items()):
            if name in entries:
                if name not in self._shadowed:
                    self._shadowed.add(name)
                    log.warning("stored model %s has the default model's id; the default wins", name)
                continue
            known = self._entries.get(name)
            if known is not None and known.inode == inode:
                entries[name] = known
                continue
            entry = self._read_stored(self.models_dir / name, inode)
            if entry is not None:
                entries[name] = entry
        changed = entries.keys() != self._entries.keys() or any(e is not self._entries[k] for k, e in entries.items())
        if changed:  # in place: a caller may be iterating over or holding the dict
            self._entries.clear()
            self._entries.update(entries)

    def _read_stored(self, d: Path, inode: int) -> _Entry | None:
        try:
            info = ModelInfo.from_json(json.loads((d / META_FILE).read_text()))
            bundle_path = d / BUNDLE_FILE
            size = bundle_path.stat().st_size
            if info.id != d.name or size != info.size_bytes:
                raise ValueError(f"meta.json says id {info.id!r}, {info.size_bytes} bytes; the directory is "
                                 f"{d.name!r} with a {size}-byte bundle")
        except FileNotFoundError:
            return None  # deleted (or replaced) by another process while we looked
        except (OSError, ValueError, KeyError, TypeError) as exc:
            log.error("skipping stored model directory %s: %s", d, exc)
            return None
        return _Entry(info, bundle_path, inode=inode)

    async def register_default(self, source: Path) -> ModelInfo:
        """Load the default model from a bundle file or directory (not copied into data_dir; a directory is
        exported once to ``data_dir/default-export/{id}.mpb`` so that it can be downloaded like any bundle)."""
        bundle = await asyncio.to_thread(self.load, source)
        check_model_id(str(bundle.id))
        mtime = source.stat().st_mtime
        if source.is_dir():  # a directory of members: serve its canonical zip (what `mouthpiece export` writes)
            from mouthpiece.bundle import export_bundle  # noqa: PLC0415

            out = self.models_dir.parent / "default-export" / f"{bundle.id}.mpb"
            out.parent.mkdir(parents=True, exist_ok=True)
            source = await asyncio.to_thread(export_bundle, source, out)
        digest, size = await asyncio.to_thread(sha256_file, source)
        info = describe_bundle(bundle, size_bytes=size, sha256=digest, default=True,
                               uploaded_at=_dt.datetime.fromtimestamp(mtime, _dt.UTC)
                               .isoformat(timespec="seconds").replace("+00:00", "Z"))
        if info.id in self._entries and not self._entries[info.id].info.default:
            log.warning("stored model %s is shadowed by the default model of the same id", info.id)
        self._entries[info.id] = _Entry(info, source, bundle)
        self.default_id = info.id
        return info

    # ── reading ──

    def list(self) -> list[ModelInfo]:
        self.refresh()
        return sorted((e.info for e in self._entries.values()), key=lambda i: (not i.default, i.id))

    def __len__(self) -> int:
        self.refresh()
        return len(self._entries)

    def resolve(self, model_id: str) -> str:
        """``""`` → the default model's id; raises UnknownModelError for an id that is not registered."""
        if not model_id:
            if self.default_id is None:
                raise UnknownModelError("no model id given and this server has no default model")
            return self.default_id
        self.refresh()
        if model_id not in self._entries:
            known = ", ".join(sorted(self._entries)[:20]) or "none"
            raise UnknownModelError(f"no model with id {model_id[:80]!r} (registered: {known})")
        return model_id

    def _entry(self, model_id: str) -> _Entry:
        """The entry of ``model_id`` (``""`` = the default), the index refreshed once."""
        return self._entries[self.resolve(model_id)]

    def get(self, model_id: str) -> ModelInfo:
        return self._entry(model_id).info

    def bundle_path(self, model_id: str) -> Path:
        return self._entry(model_id).path

    async def get_bundle(self, model_id: str) -> Any:
        """The loaded bundle (cached after the first use; loaded off the event loop)."""
        return await self._loaded_bundle(self._entry(model_id))

    async def _loaded_bundle(self, entry: _Entry) -> Any:
        if entry.bundle is None:
            async with self._lock(entry.info.id):
                if entry.bundle is None:
                    entry.bundle = await asyncio.to_thread(self.load, entry.path)
        return entry.bundle

    async def get_synthesis_model(self, model_id: str) -> Any:
        """The model prepared for synthesis (``mouthpiece.synth.model.SynthesisModel``), cached per model."""
        from mouthpiece.synth.model import SynthesisModel  # noqa: PLC0415

        entry = self._entry(model_id)
        if entry.model is None:
            bundle = await self._loaded_bundle(entry)
            if entry.model is None:
                entry.model = await asyncio.to_thread(SynthesisModel.from_bundle, bundle)
        return entry.model

    # ── writing ──

    def _lock(self, model_id: str) -> asyncio.Lock:
        lock = self._locks.get(model_id)
        if lock is None:
            lock = self._locks[model_id] = asyncio.Lock()
        return lock

    @contextlib.contextmanager
    def _file_lock(self, model_id: str):
        with open(self._locks_dir / f"{model_id}.lock", "a+b") as f:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f.fileno(), fcntl.LOCK_UN)

    def new_upload_path(self) -> Path:
        """A fresh path in ``.incoming`` for an upload being received (the caller removes it on failure)."""
        self.incoming_dir.mkdir(parents=True, exist_ok=True)
        return self.incoming_dir / f"{uuid.uuid4().hex}.upload"

    async def add_upload(self, upload: Path, *, sha256: str, size: int, replace: bool = False) -> ModelInfo:
        """Validate an uploaded bundle file and store it under its manifest id.

        The upload file is moved into place on success and must be removed by the caller otherwise.
        """
        bundle = await asyncio.to_thread(self.load, upload)
        model_id = check_model_id(str(bundle.id))
        info = describe_bundle(bundle, size_bytes=size, sha256=sha256)
        async with self._lock(model_id):
            self.refresh()
            if model_id == self.default_id:
                raise ProtectedModelError(f"model id {model_id!r} is the server's default model; it cannot be "
                                          f"replaced by an upload (give your bundle another id)")
            if model_id in self._entries and not replace:
                raise ModelExistsError(f"a model with id {model_id!r} already exists "
                                       f"(uploaded {self._entries[model_id].info.uploaded_at}); "
                                       f"use ?replace=true to replace it")
            path = await asyncio.to_thread(self._commit, upload, info, replace)
            self._entries[model_id] = _Entry(info, path, bundle, inode=path.parent.stat().st_ino)
        log.info("model stored", extra={"fields": {"model": model_id, "bytes": size, "replace": replace}})
        return info

    def _commit(self, upload: Path, info: ModelInfo, replace: bool) -> Path:
        staged = self.incoming_dir / f"{info.id}.{uuid.uuid4().hex}"
        target = self.models_dir / info.id
        with self._file_lock(info.id):
            if target.exists() and not replace:  # another process stored it meanwhile
                raise ModelExistsError(f"a model with id {info.id!r} already exists; use ?replace=true to replace it")
            try:
                staged.mkdir()
                os.replace(upload, staged / BUNDLE_FILE)
                _write_file_atomic(staged / META_FILE, json.dumps(info.to_json(), indent=1).encode())
                _fsync_dir(staged)
                trash = None
                if target.exists():
                    trash = self._trash_dir / f"{info.id}.{uuid.uuid4().hex}"
                    os.rename(target, trash)
                os.rename(staged, target)
                _fsync_dir(self.models_dir)
            except BaseException:
                shutil.rmtree(staged, ignore_errors=True)
                raise
            if trash is not None:
                shutil.rmtree(trash, ignore_errors=True)
        return target / BUNDLE_FILE

    async def delete(self, model_id: str) -> ModelInfo:
        model_id = self.resolve(model_id) if model_id else model_id
        if not model_id:
            raise UnknownModelError("no model id given")
        async with self._lock(model_id):
            self.refresh()
            entry = self._entries.get(model_id)
            if entry is None:
                raise UnknownModelError(f"no model with id {model_id!r}")
            if entry.info.default:
                raise ProtectedModelError(f"model {model_id!r} is the server's default model and cannot be deleted")
            await asyncio.to_thread(self._remove, model_id)
            del self._entries[model_id]
        log.info("model deleted", extra={"fields": {"model": model_id}})
        return entry.info

    def _remove(self, model_id: str) -> None:
        with self._file_lock(model_id):
            target = self.models_dir / model_id
            if target.exists():
                trash = self._trash_dir / f"{model_id}.{uuid.uuid4().hex}.deleted"
                os.rename(target, trash)
                _fsync_dir(self.models_dir)
                shutil.rmtree(trash, ignore_errors=True)


__all__ = ["ModelInfo", "Registry", "UnknownModelError", "ModelExistsError", "ProtectedModelError",
           "InvalidModelIdError", "ModelError", "check_model_id", "describe_bundle", "sha256_file"]
