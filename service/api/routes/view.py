"""``GET /scenes/{id}/view``: the live page (plain HTML + inline JS + canvas, no CDN).

The page reads the scene (``GET /scenes/{id}``), listens to ``/scenes/{id}/events`` and
draws each frame set once all its pictures are in: every camera's frame of that set
(``/streams/frames/{camera}.jpg?fs=N``) with each person's projected ground point and
track id, and a bird's-eye map with the tracks and their trails, on the axes of the PNG
plots. Every request of the page carries the token as an ``Authorization`` header (the
page takes a ``?token=`` it was opened with out of the address bar at once).

The answer sends :data:`SECURITY_HEADERS` and a Content-Security-Policy whose nonce (new
for every answer) is the only way an inline script or style runs: the page may load
nothing but from this service and may not be framed.
"""

from __future__ import annotations

import secrets
from functools import lru_cache
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter
from fastapi import Path as PathParam
from fastapi.responses import HTMLResponse

from ...state import SCENE_ID_PATTERN

router = APIRouter(prefix="/scenes", tags=["view"])
PAGE = Path(__file__).resolve().parents[2] / "static" / "view.html"

#: Headers of the page besides its Content-Security-Policy.
SECURITY_HEADERS = {
    "Cache-Control": "no-store",
    "X-Content-Type-Options": "nosniff",
    "X-Frame-Options": "DENY",
    "Referrer-Policy": "no-referrer",
}


def content_security_policy(nonce: str) -> str:
    """The page's policy: its own inline script and style (by ``nonce``), requests to this
    service only, pictures decoded from fetched blobs, no frames, forms or base URL."""
    return (f"default-src 'none'; script-src 'nonce-{nonce}'; style-src 'nonce-{nonce}'; "
            "connect-src 'self'; img-src 'self' blob:; base-uri 'none'; form-action 'none'; "
            "frame-ancestors 'none'")


@lru_cache(maxsize=1)
def _page() -> str:
    return PAGE.read_text(encoding="utf-8")


@router.get("/{scene_id}/view", response_class=HTMLResponse,
            summary="Live page: camera tiles and a bird's-eye map with tracks")
def view(scene_id: Annotated[str, PathParam(pattern=SCENE_ID_PATTERN)]) -> HTMLResponse:
    # The id is pattern-checked ([A-Za-z0-9_-]), so it is safe inside the page as is.
    nonce = secrets.token_urlsafe(16)
    html = _page().replace("__SCENE_ID__", scene_id).replace("__NONCE__", nonce)
    return HTMLResponse(html, headers={**SECURITY_HEADERS,
                                       "Content-Security-Policy": content_security_policy(nonce)})
