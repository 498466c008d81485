"""REST model registry: /api/models."""

from __future__ import annotations

import hashlib
import os
from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import FileResponse
from pydantic import BaseModel

from mouthpiece.api.deps import RegistryDep, SettingsDep, TokenDep
from mouthpiece.api.errors import ApiError

router = APIRouter(prefix="/api/models", tags=["models"])


class ModelOut(BaseModel):
    id: str
    name: str
    default: bool
    size_bytes: int
    sha256: str
    uploaded_at: str
    sample_rate: int
    feature_rate: float
    fap_ids: list[int]
    manifest: dict[str, Any]


class ModelList(BaseModel):
    models: list[ModelOut]


def _out(info) -> ModelOut:
    return ModelOut(**info.to_json())


@router.get("", response_model=ModelList, summary="List the registered models")
async def list_models(registry: RegistryDep) -> ModelList:
    return ModelList(models=[_out(i) for i in registry.list()])


@router.get("/{model_id}", response_model=ModelOut, summary="One model's metadata")
async def get_model(model_id: str, registry: RegistryDep) -> ModelOut:
    return _out(registry.get(model_id))


@router.get("/{model_id}/bundle", summary="Download a model's bundle file",
            responses={200: {"content": {"application/octet-stream": {}}}})
async def get_bundle(model_id: str, registry: RegistryDep) -> FileResponse:
    info = registry.get(model_id)
    path = registry.bundle_path(model_id)
    if not path.is_file():
        raise ApiError(409, "not_a_file", f"model {info.id!r} is stored as a directory ({path.name}); "
                                          f"export it with `mouthpiece export` to download it")
    return FileResponse(path, media_type="application/octet-stream", filename=f"{info.id}.mouthpiece",
                        headers={"X-Content-SHA256": info.sha256} if info.sha256 else None)


@router.post("", status_code=201, response_model=ModelOut, summary="Upload a model bundle",
             openapi_extra={"requestBody": {"required": True,
                                            "content": {"application/octet-stream": {"schema": {
                                                "type": "string", "format": "binary"}}}}})
async def upload_model(request: Request, registry: RegistryDep, settings: SettingsDep, _auth: TokenDep,
                       replace: bool = False) -> ModelOut:
    """The request body is the bundle file itself (``Content-Type: application/octet-stream``).

    The size limit is enforced while the body streams in: a body above ``max_upload_bytes`` is refused
    (413) as soon as its first byte beyond the limit arrives, or up front from ``Content-Length``.
    """
    limit = settings.max_upload_bytes
    length = request.headers.get("content-length")
    if length is not None:
        if not length.isdigit():
            raise ApiError(400, "bad_request", f"Content-Length {length[:40]!r} is not a number")
        if int(length) > limit:
            raise ApiError(413, "too_large", f"bundle of {int(length)} bytes exceeds the upload limit of "
                                             f"{limit} bytes")
    path = registry.new_upload_path()
    try:
        digest, size = hashlib.sha256(), 0
        with open(path, "wb") as f:
            async for chunk in request.stream():
                size += len(chunk)
                if size > limit:
                    raise ApiError(413, "too_large", f"bundle exceeds the upload limit of {limit} bytes "
                                                     f"(received {size} bytes so far)")
                digest.update(chunk)
                f.write(chunk)
            f.flush()
            os.fsync(f.fileno())
        if size == 0:
            raise ApiError(400, "empty_body", "the request body is empty; send the bundle file as the body")
        info = await registry.add_upload(path, sha256=digest.hexdigest(), size=size, replace=replace)
    finally:
        path.unlink(missing_ok=True)
    return _out(info)


@router.delete("/{model_id}", response_model=ModelOut, summary="Delete a model")
async def delete_model(model_id: str, registry: RegistryDep, _auth: TokenDep) -> ModelOut:
    return _out(await registry.delete(model_id))
