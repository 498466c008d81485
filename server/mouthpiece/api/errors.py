"""Domain errors → HTTP responses. The only place that maps exceptions to statuses.

Every error body is ``{"error": {"code": "<snake_case>", "message": "<what is wrong, naming the value>"}}``.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from starlette.exceptions import HTTPException as StarletteHTTPException

from mouthpiece.api.registry import InvalidModelIdError, ModelExistsError, ProtectedModelError, UnknownModelError
from mouthpiece.errors import InputError, ModelError, MouthpieceError

log = logging.getLogger("mouthpiece.api")


class ApiError(Exception):
    """An error with an HTTP status, a stable machine-readable code and a human message."""

    def __init__(self, status: int, code: str, message: str, *, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status = status
        self.code = code
        self.message = message
        self.headers = headers


def error_body(code: str, message: str) -> dict:
    return {"error": {"code": code, "message": message}}


def _json(status: int, code: str, message: str, headers: dict[str, str] | None = None) -> JSONResponse:
    return JSONResponse(error_body(code, message), status_code=status, headers=headers)


_HTTP_CODES = {400: "bad_request", 401: "unauthorized", 403: "forbidden", 404: "not_found",
               405: "method_not_allowed", 409: "conflict", 411: "length_required", 413: "too_large",
               415: "unsupported_media_type", 422: "invalid_request", 500: "internal"}


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(ApiError)
    async def _api_error(request: Request, exc: ApiError) -> JSONResponse:
        return _json(exc.status, exc.code, exc.message, exc.headers)

    @app.exception_handler(UnknownModelError)
    async def _unknown(request: Request, exc: UnknownModelError) -> JSONResponse:
        return _json(404, "unknown_model", str(exc))

    @app.exception_handler(ModelExistsError)
    async def _exists(request: Request, exc: ModelExistsError) -> JSONResponse:
        return _json(409, "model_exists", str(exc))

    @app.exception_handler(ProtectedModelError)
    async def _protected(request: Request, exc: ProtectedModelError) -> JSONResponse:
        return _json(403, "protected_model", str(exc))

    @app.exception_handler(InvalidModelIdError)
    async def _bad_id(request: Request, exc: InvalidModelIdError) -> JSONResponse:
        return _json(422, "invalid_model_id", str(exc))

    @app.exception_handler(ModelError)
    async def _model_error(request: Request, exc: ModelError) -> JSONResponse:
        return _json(422, "invalid_bundle", str(exc))

    @app.exception_handler(InputError)
    async def _input_error(request: Request, exc: InputError) -> JSONResponse:
        return _json(422, "invalid_input", str(exc))

    @app.exception_handler(MouthpieceError)
    async def _domain_error(request: Request, exc: MouthpieceError) -> JSONResponse:
        return _json(422, "invalid_input", str(exc))

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        parts = []
        for err in exc.errors():
            where = ".".join(str(x) for x in err.get("loc", ()))
            parts.append(f"{where}: {err.get('msg')} (got {err.get('input')!r})")
        return _json(422, "invalid_request", "; ".join(parts) or "invalid request")

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        message = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        if exc.status_code == 404 and message == "Not Found":
            message = f"no route {request.method} {request.url.path}"
        if exc.status_code == 405:
            message = f"method {request.method} is not allowed on {request.url.path}"
        return _json(exc.status_code, _HTTP_CODES.get(exc.status_code, "http_error"), message,
                     getattr(exc, "headers", None))

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error on %s %s", request.method, request.url.path)
        return _json(500, "internal", f"internal error ({type(exc).__name__}); see the server log")
