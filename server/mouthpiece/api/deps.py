"""FastAPI dependencies as ``Annotated`` aliases: settings, registry, the bearer-token check."""

from __future__ import annotations

import hmac
from typing import Annotated

from fastapi import Depends, Request

from mouthpiece.api.errors import ApiError
from mouthpiece.api.registry import Registry
from mouthpiece.api.settings import Settings


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_registry(request: Request) -> Registry:
    return request.app.state.registry


SettingsDep = Annotated[Settings, Depends(get_settings)]
RegistryDep = Annotated[Registry, Depends(get_registry)]

_BEARER = {"WWW-Authenticate": "Bearer"}


def require_token(request: Request, settings: SettingsDep) -> None:
    """Bearer token check for write routes (open only in dev mode without a token)."""
    if not settings.token_required:
        return
    header = request.headers.get("authorization")
    if not header:
        raise ApiError(401, "unauthorized", "missing 'Authorization: Bearer <token>' header", headers=_BEARER)
    scheme, _, token = header.partition(" ")
    if scheme.lower() != "bearer" or not token.strip():
        raise ApiError(401, "unauthorized",
                       f"Authorization header must be 'Bearer <token>', got scheme {scheme[:20]!r}", headers=_BEARER)
    expected = settings.api_token.get_secret_value().encode()
    if not hmac.compare_digest(token.strip().encode(), expected):
        raise ApiError(401, "invalid_token", "the bearer token is not valid for this server", headers=_BEARER)


TokenDep = Annotated[None, Depends(require_token)]
