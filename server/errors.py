"""Exception handlers: every client error is a 4xx JSON ``{"detail": "message naming the problem"}``."""

from __future__ import annotations

import errno
import json
import logging
import sqlite3
from typing import Any

from fastapi import FastAPI, HTTPException, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse
from pydantic import BaseModel
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from .services.errors import ServiceError

log = logging.getLogger("server")


def _loc(loc: tuple[Any, ...] | list[Any]) -> str:
    return ".".join(str(p) for p in loc) or "request"


def validation_message(errors: list[dict[str, Any]]) -> str:
    parts = [f"{_loc(e.get('loc', ()))}: {e.get('msg', 'invalid')}" for e in errors[:10]]
    more = f" (and {len(errors) - 10} more)" if len(errors) > 10 else ""
    return "; ".join(parts) + more


class FieldError(BaseModel):
    """One validation problem: where (``loc``), what (``msg``) and its pydantic ``type``."""

    loc: list[str | int]
    msg: str | None = None
    type: str | None = None


class ErrorBody(BaseModel):
    """Every error response: a message naming the field and the problem (and, for 422, the details)."""

    detail: str
    errors: list[FieldError] | None = None


#: Error statuses any ``/api/v1`` operation may answer (documented in the OpenAPI document, so a client
#: or an API fuzzer can check every response against it); 401/403 are added where the token is required.
API_ERRORS = {
    400: "malformed request (broken JSON or multipart body)",
    404: "the resource does not exist",
    409: "conflicts with the current state (e.g. deleting the active model)",
    413: "request, file or archive too large",
    422: "invalid request: the message names the field and the problem",
    503: "a service part is unavailable (see /healthz)",
    507: "the data directory cannot be written (disk full or read-only): nothing was stored",
}
AUTH_ERRORS = {401: "missing or malformed Authorization header", 403: "wrong token"}

#: errno values that mean "the data directory cannot take this write"
_STORAGE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM, errno.EFBIG}
_SQLITE_STORAGE_MESSAGES = ("disk is full", "readonly database", "read-only", "disk i/o error",
                            "unable to open database")


def storage_failure(exc: BaseException) -> str | None:
    """A client-safe message if ``exc`` means the data directory cannot be written, else None."""
    if isinstance(exc, sqlite3.OperationalError):
        text = str(exc).lower()
        if any(m in text for m in _SQLITE_STORAGE_MESSAGES):
            return f"storage unavailable: the database cannot be written ({exc}); nothing was stored"
    if isinstance(exc, OSError) and exc.errno in _STORAGE_ERRNOS:
        return f"storage unavailable: {exc.strerror or exc} (data directory full or read-only); nothing was stored"
    return None


def document_errors(app: FastAPI) -> None:
    """Replace FastAPI's default 422 schema (a list) by ``ErrorBody`` and document every error status."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        schema = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
        components = schema.setdefault("components", {}).setdefault("schemas", {})
        for model in (FieldError, ErrorBody):
            components[model.__name__] = model.model_json_schema(ref_template="#/components/schemas/{model}")
        ref = {"content": {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}}
        for path, operations in schema.get("paths", {}).items():
            if not path.startswith("/api/"):
                continue
            for op in operations.values():
                responses = op.setdefault("responses", {})
                codes = dict(API_ERRORS)
                if op.get("security"):
                    codes.update(AUTH_ERRORS)
                for code, text in sorted(codes.items()):
                    existing = responses.get(str(code), {})
                    responses[str(code)] = {**ref, "description": existing.get("description") or text}
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def _needs_token(route: Any) -> bool:
    """Whether a matched route depends, at any depth, on the token check."""
    from .security import check_bearer

    pending = [getattr(route, "dependant", None)]
    while pending:
        dep = pending.pop()
        if dep is None:
            continue
        if getattr(dep, "call", None) is check_bearer:
            return True
        pending.extend(dep.dependencies)
    return False


def _denied_first(request: Request) -> JSONResponse | None:
    """FastAPI reads the body before it runs the token dependency: for a route that needs the token, a
    missing or wrong one is answered (401/403) before a malformed body, whose error stays unsaid."""
    if not _needs_token(request.scope.get("route")):
        return None
    from .security import check_bearer

    try:
        check_bearer(request)
    except HTTPException as denied:
        return JSONResponse({"detail": denied.detail}, status_code=denied.status_code, headers=denied.headers)
    return None


def install_error_handlers(app: FastAPI) -> None:
    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        errors = [{"loc": list(e.get("loc", ())), "msg": e.get("msg"), "type": e.get("type")} for e in exc.errors()]
        # a body that is not JSON at all is malformed (400, as documented), not JSON of the wrong shape
        code = 400 if any(e["type"] == "json_invalid" for e in errors) else 422
        if code == 400 and (denied := _denied_first(request)) is not None:
            return denied
        return JSONResponse({"detail": validation_message(errors), "errors": errors}, status_code=code)

    @app.exception_handler(StarletteHTTPException)  # the class FastAPI raises its body errors as
    async def _http(request: Request, exc: StarletteHTTPException) -> Any:
        if exc.status_code == 400 and isinstance(exc.__cause__, RecursionError):
            # FastAPI's own parse of a JSON body past Python's parser: its message names nothing
            if (denied := _denied_first(request)) is not None:
                return denied
            return JSONResponse({"detail": "body: JSON nested too deeply to parse"}, status_code=400)
        return await http_exception_handler(request, exc)

    @app.exception_handler(ServiceError)
    async def _service(_: Request, exc: ServiceError) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=exc.status_code)

    @app.exception_handler(ValueError)
    async def _value(_: Request, exc: ValueError) -> JSONResponse:
        return JSONResponse({"detail": str(exc) or type(exc).__name__}, status_code=422)

    @app.exception_handler(json.JSONDecodeError)
    async def _json(_: Request, exc: json.JSONDecodeError) -> JSONResponse:
        return JSONResponse({"detail": f"invalid JSON: {exc.msg}"}, status_code=400)

    @app.exception_handler(sqlite3.Error)
    async def _database(_: Request, exc: sqlite3.Error) -> JSONResponse:
        message = storage_failure(exc)
        if message is None:
            log.exception("database error")
            return JSONResponse({"detail": f"internal error ({type(exc).__name__})"}, status_code=500)
        log.error("%s", message)
        return JSONResponse({"detail": message}, status_code=507)

    @app.exception_handler(OSError)
    async def _os(_: Request, exc: OSError) -> JSONResponse:
        message = storage_failure(exc)
        if message is None:
            log.exception("OS error")
            return JSONResponse({"detail": f"internal error ({type(exc).__name__})"}, status_code=500)
        log.error("%s", message)
        return JSONResponse({"detail": message}, status_code=507)

    @app.exception_handler(MemoryError)
    async def _memory(_: Request, exc: MemoryError) -> JSONResponse:
        # e.g. an array header that declares more elements than fit in memory: the input's fault
        return JSONResponse({"detail": "the request needs more memory than the service allows"}, status_code=413)

    @app.exception_handler(Exception)
    async def _unexpected(_: Request, exc: Exception) -> JSONResponse:
        log.exception("unhandled error")
        return JSONResponse({"detail": f"internal error ({type(exc).__name__})"}, status_code=500)


class BodyLimitMiddleware:
    """Refuses request bodies larger than ``max_bytes`` with 413, by Content-Length or while streaming."""

    def __init__(self, app: ASGIApp, max_bytes: int) -> None:
        self.app = app
        self.max_bytes = max_bytes

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                try:
                    too_big = int(value) > self.max_bytes
                except ValueError:
                    too_big = False
                if too_big:
                    await self._refuse(send)
                    return
        seen = 0
        started = False

        async def limited_receive() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    raise _TooLarge(413, f"request body exceeds {self.max_bytes} bytes")
            return message

        async def tracking_send(message: Message) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
            await send(message)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _TooLarge:
            if not started:
                await self._refuse(send)

    async def _refuse(self, send: Send) -> None:
        body = json.dumps({"detail": f"request body exceeds {self.max_bytes} bytes"}).encode()
        await send({"type": "http.response.start", "status": 413,
                    "headers": [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})


class _TooLarge(HTTPException):
    """Raised from ``receive`` while the body streams in; FastAPI re-raises HTTPExceptions as they are."""
