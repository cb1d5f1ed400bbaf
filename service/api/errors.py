"""The error answers every route documents (OpenAPI ``responses``), in one place."""

from __future__ import annotations

from typing import Any

from ..schemas import ErrorResponse

__all__ = ["error_responses"]

_DESCRIPTIONS = {
    400: "malformed body (multipart or Content-Length)",
    401: "missing or wrong bearer token (when the service has one)",
    404: "unknown scene",
    408: "the request body did not arrive within the body time-out",
    409: "scene store or scene memory budget full",
    413: "request body too large",
    415: "not a multipart (or JSON) body",
    422: "a field or part the service cannot serve; detail names it",
    429: "this client already has its most request bodies being read; see Retry-After",
    503: "busy: every slot taken; see Retry-After",
}


def error_responses(*codes: int, what: dict[int, str] | None = None
                    ) -> dict[int | str, dict[str, Any]]:
    out: dict[int | str, dict[str, Any]] = {}
    for code in codes:
        entry: dict[str, Any] = {"model": ErrorResponse,
                                 "description": (what or {}).get(code, _DESCRIPTIONS[code])}
        if code in (429, 503):
            entry["headers"] = {"Retry-After": {"schema": {"type": "integer"},
                                                "description": "seconds to wait"}}
        if code == 401:
            entry["headers"] = {"WWW-Authenticate": {"schema": {"type": "string"},
                                                     "description": "Bearer"}}
        out[code] = entry
    return out
