"""Bearer-token authentication for mutating endpoints, and log redaction of tokens."""

from __future__ import annotations

import hmac
import logging
import re
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

_TOKEN_IN_TEXT = re.compile(r"(token=)[^&\s\"']+", re.IGNORECASE)
_BEARER_IN_TEXT = re.compile(r"(Bearer\s+)[A-Za-z0-9._~+/=-]+", re.IGNORECASE)
#: ``"token": "..."`` in a logged JSON message, e.g. the WebSocket auth frame that uvicorn/websockets
#: log at debug level ("< TEXT '{"type": "auth", "token": ...}'")
_JSON_TOKEN_IN_TEXT = re.compile(r"""(["']token["']\s*:\s*["'])[^"']*""", re.IGNORECASE)


def tokens_equal(given: str, expected: str) -> bool:
    """Constant-time comparison."""
    return hmac.compare_digest(given.encode("utf-8"), expected.encode("utf-8"))


#: Declares the bearer scheme in the OpenAPI document (so clients and API fuzzers know which operations
#: need the token); ``auto_error=False`` because ``check_bearer`` gives its own, more precise, errors.
BEARER_SCHEME = HTTPBearer(auto_error=False, scheme_name="bearer",
                           description="the service token: `Authorization: Bearer <token>`")


def check_bearer(request: Request,
                 _declared: Annotated[HTTPAuthorizationCredentials | None, Depends(BEARER_SCHEME)] = None) -> None:
    """401 when the Authorization header is missing or not a bearer token, 403 when the token is wrong."""
    expected: str = request.app.state.token
    header = request.headers.get("authorization")
    if not header:
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "missing Authorization: Bearer <token> header",
                            headers={"WWW-Authenticate": "Bearer"})
    scheme, _, value = header.partition(" ")
    if scheme.lower() != "bearer" or not value.strip():
        raise HTTPException(status.HTTP_401_UNAUTHORIZED, "Authorization header must be 'Bearer <token>'",
                            headers={"WWW-Authenticate": "Bearer"})
    if not tokens_equal(value.strip(), expected):
        raise HTTPException(status.HTTP_403_FORBIDDEN, "invalid token")


def redact(text: str) -> str:
    text = _JSON_TOKEN_IN_TEXT.sub(r"\1***", text)
    return _BEARER_IN_TEXT.sub(r"\1***", _TOKEN_IN_TEXT.sub(r"\1***", text))


class RedactTokens(logging.Filter):
    """Replaces ``token=...`` query values and bearer tokens in log records by ``***``."""

    def filter(self, record: logging.LogRecord) -> bool:
        try:
            message = record.getMessage()
        except Exception:
            return True
        if redact(message) == message:
            return True
        # Redact the format and each argument in place: uvicorn's access formatter unpacks the five
        # arguments of an access line (client, method, path, version, status), so emptying them lost
        # the line to a logging error.
        args = record.args
        if isinstance(args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in args)
        elif isinstance(args, dict):
            record.args = {k: redact(v) if isinstance(v, str) else v for k, v in args.items()}
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        try:
            still = redact(record.getMessage()) != record.getMessage()
        except Exception:
            still = True
        if still:  # a token split across arguments, or inside a non-string one: the whole text
            record.msg, record.args = redact(message), ()
        return True


def install_log_redaction() -> None:
    flt = RedactTokens()
    for name in ("uvicorn", "uvicorn.access", "uvicorn.error", "server", ""):
        logger = logging.getLogger(name)
        if not any(isinstance(f, RedactTokens) for f in logger.filters):
            logger.addFilter(flt)
