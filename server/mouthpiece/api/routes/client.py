"""The built browser client (client/dist): ``/`` = mirror page, ``/classroom/{room}`` = classroom page."""

from __future__ import annotations

import re
from pathlib import Path

from fastapi import APIRouter, FastAPI
from fastapi.responses import FileResponse
from fastapi.staticfiles import StaticFiles

from mouthpiece.api.errors import ApiError

_ROOM_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")


def mount_client(app: FastAPI, dist: Path | None) -> bool:
    """Serve ``dist`` if it holds a built client; returns whether it was mounted. Call after the API routes."""
    if dist is None or not (dist / "index.html").is_file():
        return False
    router = APIRouter(include_in_schema=False)

    @router.get("/classroom/{room}")
    async def classroom(room: str) -> FileResponse:
        if not _ROOM_RE.fullmatch(room):
            raise ApiError(404, "not_found", f"room name {room[:80]!r} must be 1-64 characters of A-Z a-z 0-9 _ -")
        page = dist / "classroom.html"
        if not page.is_file():
            raise ApiError(404, "not_found", "this client build has no classroom page (classroom.html)")
        return FileResponse(page, media_type="text/html")

    app.include_router(router)
    app.mount("/", StaticFiles(directory=dist, html=True), name="client")
    return True
