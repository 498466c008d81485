"""GET /healthz: liveness plus a few counters."""

from __future__ import annotations

from fastapi import APIRouter, Request
from pydantic import BaseModel, Field

from mouthpiece import __version__
from mouthpiece.api.deps import RegistryDep

router = APIRouter(tags=["health"])


class Health(BaseModel):
    status: str
    version: str
    models: int
    default_model: str | None
    sessions: int
    max_sessions: int
    loop_lag_ms: dict[str, float] = Field(description="how late the event loop woke from 10 ms sleeps over the "
                                          "last loop_lag_window_s: p50, p99, max (ms) and n samples; every "
                                          "stream of this process shares this delay")


@router.get("/healthz", response_model=Health, summary="Liveness and counters")
async def healthz(request: Request, registry: RegistryDep) -> Health:
    sessions = request.app.state.sessions
    return Health(status="ok", version=__version__, models=len(registry), default_model=registry.default_id,
                  sessions=sessions.active, max_sessions=sessions.limit,
                  loop_lag_ms=request.app.state.loop_lag.summary())
