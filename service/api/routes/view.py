"""``GET /scenes/{id}/view``: the live page (plain HTML + inline JS + canvas, no CDN).

The page reads the scene (``GET /scenes/{id}``), subscribes to ``/scenes/{id}/events``
and draws, per answer, each camera's newest frame with every person's projected ground
point and track id, and a bird's-eye map of the site with the tracks and their recent
trails. Everything it needs comes from this service, so it works offline.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter
from fastapi import Path as PathParam
from fastapi.responses import HTMLResponse

from ...state import SCENE_ID_PATTERN

router = APIRouter(prefix="/scenes", tags=["view"])
PAGE = Path(__file__).resolve().parents[2] / "static" / "view.html"


@lru_cache(maxsize=1)
def _page() -> str:
    return PAGE.read_text(encoding="utf-8")


@router.get("/{scene_id}/view", response_class=HTMLResponse,
            summary="Live page: camera tiles and a bird's-eye map with tracks")
def view(scene_id: Annotated[str, PathParam(pattern=SCENE_ID_PATTERN)]) -> HTMLResponse:
    # The id is pattern-checked ([A-Za-z0-9_-]), so it is safe inside the page as is.
    html = _page().replace("__SCENE_ID__", scene_id)
    return HTMLResponse(html, headers={"Cache-Control": "no-store"})
