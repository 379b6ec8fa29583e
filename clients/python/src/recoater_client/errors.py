"""Exceptions raised by the client.

Every error answer of the daemon is a JSON object ``{"error": ..., "field"?: ...}``
(docs/api.md). :class:`ApiError` carries that message, the field at fault
and the HTTP status; a subclass per status lets a script catch the cases it
can handle (a busy machine, a bad value) and let the rest through.
"""

from __future__ import annotations

from typing import Any


class RecoaterError(Exception):
    """Base class of everything this package raises on purpose."""


class ApiError(RecoaterError):
    """The daemon refused or failed a request.

    Attributes:
        status: The HTTP status code.
        message: The daemon's own message (``error`` of the body).
        field: The request field at fault, when the daemon named one.
        method: The request's method.
        path: The request's path (without the query string).
        body: The whole decoded error body (or ``None`` if it was not JSON).
    """

    def __init__(
        self,
        status: int,
        message: str,
        *,
        field: str | None = None,
        method: str = "",
        path: str = "",
        body: Any = None,
    ) -> None:
        self.status = status
        self.message = message
        self.field = field
        self.method = method
        self.path = path
        self.body = body
        where = f"{method} {path}: " if method else ""
        what = f" (field {field})" if field else ""
        super().__init__(f"{where}{status}: {message}{what}")


class BadRequest(ApiError):
    """400: the request was malformed (JSON that does not parse, an unknown key)."""


class Unauthorized(ApiError):
    """401: no token, or one the daemon does not know."""


class Forbidden(ApiError):
    """403: the token's role may not do this (a viewer's write), or a foreign ``Origin``."""


class NotFound(ApiError):
    """404: no such run, print, sequence, session or endpoint."""


class Conflict(ApiError):
    """409: the machine is busy, in alarm, or the object is not in a state that allows this."""


class PayloadTooLarge(ApiError):
    """413: the body (or a named sequence file) is over the endpoint's limit."""


class ValidationError(ApiError):
    """422: a value is out of range or of the wrong type; ``field`` names it."""


class Unavailable(ApiError):
    """503: a device is unreachable, or the live stream is full."""


class InsufficientStorage(ApiError):
    """507: the daemon's data disk is full; nothing new is started."""


_BY_STATUS: dict[int, type[ApiError]] = {
    400: BadRequest,
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    422: ValidationError,
    503: Unavailable,
    507: InsufficientStorage,
}


def error_for(status: int, body: Any, *, method: str, path: str, text: str = "") -> ApiError:
    """The exception for an error answer: its class from the status, its
    message and field from the body (the raw text when the body is not the
    daemon's JSON error object)."""
    message = text.strip() or f"HTTP {status}"
    field = None
    if isinstance(body, dict) and isinstance(body.get("error"), str):
        message = body["error"]
        f = body.get("field")
        field = f if isinstance(f, str) else None
    cls = _BY_STATUS.get(status, ApiError)
    return cls(status, message, field=field, method=method, path=path, body=body)


class RunFailed(RecoaterError):
    """A run ended in a state other than ``completed``.

    Attributes:
        record: The run record as the daemon stored it (``state``,
            ``message`` say how and why it ended).
    """

    def __init__(self, record: dict[str, Any]) -> None:
        self.record = record
        state = record.get("state")
        message = record.get("message") or "no message"
        super().__init__(f"run {record.get('id')} ended {state}: {message}")


class WaitTimeout(RecoaterError, TimeoutError):
    """A ``wait()`` ran out of time before the object reached the state waited for."""
