"""Service-level errors; the HTTP layer maps them to status codes (ValueError -> 422)."""

from __future__ import annotations


class ServiceError(Exception):
    """Base class: ``str(exc)`` is a message naming the problem, safe to show to a client."""

    status_code = 400


class NotFound(ServiceError):
    status_code = 404


class Conflict(ServiceError):
    status_code = 409


class PayloadTooLarge(ServiceError):
    status_code = 413


class Unavailable(ServiceError):
    status_code = 503
