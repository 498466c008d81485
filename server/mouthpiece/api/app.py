"""`create_app(settings) -> FastAPI`: the service, with all state built in the lifespan."""

from __future__ import annotations

import contextlib
import logging
import time
from collections.abc import AsyncIterator
from pathlib import Path

from fastapi import FastAPI

from mouthpiece import __version__
from mouthpiece.synth.engine import BatchEngine
from mouthpiece.api.errors import install_error_handlers
from mouthpiece.api.looplag import LoopLagMonitor
from mouthpiece.api.registry import Registry
from mouthpiece.api.routes import health, models
from mouthpiece.api.routes.client import mount_client
from mouthpiece.api.settings import Settings
from mouthpiece.api.warmup import warm_up
from mouthpiece.api.ws import SessionCounter
from mouthpiece.api.ws import router as ws_router
from mouthpiece.rooms.router import build_rooms_router

log = logging.getLogger("mouthpiece.api")


def find_default_bundle(path: Path) -> Path | None:
    """The default model's bundle: ``path`` itself if it is a file, else a bundle file inside the directory
    (``*.mouthpiece``, ``*.bundle``, ``*.zip``, ``bundle``), else the directory if it holds a manifest."""
    if path.is_file():
        return path
    if not path.is_dir():
        return None
    for pattern in ("*.mouthpiece", "*.bundle", "*.mpb", "*.zip", "bundle"):
        found = sorted(p for p in path.glob(pattern) if p.is_file())
        if found:
            return found[0]
    if (path / "manifest.json").is_file():
        return path
    return None


class RequestLog:
    """ASGI middleware: one structured log line per HTTP request (method, path, status, duration)."""

    def __init__(self, app, logger: logging.Logger) -> None:
        self.app = app
        self.log = logger

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = {"code": 500}

        async def _send(message):
            if message["type"] == "http.response.start":
                status["code"] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, _send)
        finally:
            self.log.info("http", extra={"fields": {
                "method": scope["method"], "path": scope["path"], "status": status["code"],
                "ms": round((time.perf_counter() - start) * 1000, 2),
                "client": (scope.get("client") or ("", 0))[0]}})


def create_app(settings: Settings) -> FastAPI:
    """Build the app. Nothing happens until the lifespan runs (registry scan, default model load)."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        registry = Registry(settings.models_dir, max_bytes=settings.max_upload_bytes,
                            max_uncompressed=settings.max_bundle_uncompressed_bytes)
        if settings.default_model_dir is not None:
            source = find_default_bundle(Path(settings.default_model_dir))
            if source is None:
                log.warning("no default model at %s; clients must name a model in Hello", settings.default_model_dir)
            else:
                info = await registry.register_default(source)
                log.info("default model registered", extra={"fields": {"model": info.id, "path": str(source)}})
        await registry.start()
        app.state.registry = registry
        engine = None
        if settings.engine == "batch":  # /ws/synthesize streams of one model share a StreamBatch, ticked here
            engine = BatchEngine(settings.tick_ms, max_pending_samples=max(16384, settings.max_audio_chunk_samples))
            await engine.start()
        app.state.engine = engine
        if settings.warm_up:
            await warm_up(registry, batch=engine is not None)
        app.state.loop_lag = LoopLagMonitor(window=max(1, round(settings.loop_lag_window_s / 0.01)))
        app.state.loop_lag.start()
        if not settings.token_required:
            log.warning("dev mode without MOUTHPIECE_API_TOKEN: model upload and delete are open to anyone")
        log.info("server ready", extra={"fields": {"models": len(registry), "data_dir": str(settings.data_dir),
                                                   "max_sessions": settings.max_sessions,
                                                   "engine": settings.engine, "tick_ms": settings.tick_ms}})
        try:
            yield
        finally:
            log.info("server stopping", extra={"fields": {"sessions": app.state.sessions.active}})
            await app.state.loop_lag.stop()
            if engine is not None:
                await engine.stop()

    app = FastAPI(title="Mouthpiece", version=__version__, lifespan=lifespan,
                  description="Voice-driven MPEG-4 talking head: REST model registry and the "
                              "`/ws/synthesize` WebSocket (audio in, FAP frames out; wire format in proto/).")
    app.state.settings = settings
    app.state.sessions = SessionCounter(settings.max_sessions)
    install_error_handlers(app)
    app.include_router(health.router)
    app.include_router(models.router)
    app.include_router(ws_router)
    app.include_router(build_rooms_router(settings))  # /ws/classroom/{room}; its lifespan runs the room hub
    if settings.client_dist_dir is not None and mount_client(app, Path(settings.client_dist_dir)):
        log.debug("serving the browser client from %s", settings.client_dist_dir)
    if settings.access_log:
        app.add_middleware(RequestLog, logger=logging.getLogger("mouthpiece.api.http"))
    return app
