"""The FastAPI application: ``create_app(settings=None)`` and a module-level ``app``.

Models load once, in the lifespan (:meth:`service.runtime.Runtime.start`), and reach the
routes through :data:`service.api.deps.RuntimeDep`. Every typed error the service raises
is answered here with one status and a ``{"detail": "..."}`` string body; nothing
unhandled reaches a client. ``/docs`` is Swagger UI served from the ``swagger-ui-bundle``
package (no CDN; a plain page linking ``/openapi.json`` when that package is missing).
"""

from __future__ import annotations

import logging
import re
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles
from starlette.exceptions import HTTPException as StarletteHTTPException

import dchm

from .api.routes import detect, health, scenes, streams, view
from .core.config import Settings
from .errors import CapacityFull, ServiceInputError, UnknownScene
from .events import install as install_streams
from .events import uninstall as uninstall_streams
from .metrics import Metrics
from .middleware import RequestLimitsMiddleware
from .runtime import Runtime
from .stream_metrics import STREAM_STATS
from .streams import StreamSettings

__all__ = ["create_app", "app"]

log = logging.getLogger(__name__)


def _validation_message(exc: RequestValidationError) -> str:
    out = []
    for err in exc.errors()[:5]:
        loc = ".".join(str(p) for p in err.get("loc", ()) if p not in ("body",))
        out.append(f"{loc}: {err.get('msg', 'invalid')}")
    return "; ".join(out) or "invalid request"


def _swagger_assets() -> Path | None:
    try:
        from swagger_ui_bundle import swagger_ui_path
    except ImportError:
        return None
    return Path(swagger_ui_path)


def create_app(settings: Settings | None = None, runtime: Runtime | None = None,
               stream_settings: StreamSettings | None = None) -> FastAPI:
    """Build the app. ``runtime`` (tests) replaces the one the lifespan would load;
    ``stream_settings`` the ``DCHM_STREAM_*`` environment."""
    settings = settings or (runtime.settings if runtime else Settings())

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        if runtime is None:
            from dchm.onnxrt import set_default_device

            set_default_device(settings.device)  # before the models load
        app.state.runtime = runtime or Runtime.start(settings)
        install_streams(app, app.state.runtime, stream_settings)
        yield
        uninstall_streams(app)
        app.state.runtime = None

    app = FastAPI(
        title="DCHM multi-camera pedestrian detection",
        version=dchm.__version__,
        description="Label-free multi-view detection (after DCHM, ICCV 2025): register a "
        "calibrated site, post synchronized frame sets, get people on the ground plane. "
        "With a bearer token set (DCHM_AUTH_TOKEN), every route but /health needs "
        "`Authorization: Bearer <token>`.",
        lifespan=lifespan, docs_url=None, redoc_url=None,
    )
    app.state.runtime = None
    app.state.metrics = Metrics(lambda: getattr(app.state, "runtime", None))
    STREAM_STATS.register(app.state.metrics.registry)

    def _answer(request: Request, status: int, detail: str, reason: str) -> JSONResponse:
        app.state.metrics.refuse(reason)
        return JSONResponse(status_code=status, content={"detail": detail})
    app.state.streams = None

    @app.exception_handler(ServiceInputError)
    async def _input_error(request: Request, exc: ServiceInputError) -> JSONResponse:
        return _answer(request, 422, str(exc), "invalid")

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        return _answer(request, 422, _validation_message(exc), "invalid")

    @app.exception_handler(UnknownScene)
    async def _unknown_scene(request: Request, exc: UnknownScene) -> JSONResponse:
        return _answer(request, 404, str(exc.args[0] if exc.args else exc), "unknown_scene")

    @app.exception_handler(CapacityFull)
    async def _full(request: Request, exc: CapacityFull) -> JSONResponse:
        return _answer(request, 409, str(exc), "capacity")

    @app.exception_handler(StarletteHTTPException)
    async def _http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        headers = dict(exc.headers or {})
        if exc.status_code == 405:  # Allow: the documented methods of this path
            methods: set[str] = set()
            for template, ops in app.openapi().get("paths", {}).items():
                if re.fullmatch(re.sub(r"\\\{[^}]+\\\}", "[^/]+", re.escape(template)),
                                request.url.path):
                    methods |= {m.upper() for m in ops}
            headers["Allow"] = ", ".join(sorted(methods))
        detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
        response = _answer(request, exc.status_code, detail, f"http_{exc.status_code}")
        response.headers.update(headers)
        return response

    @app.exception_handler(RecursionError)
    async def _recursion(request: Request, exc: RecursionError) -> JSONResponse:
        return _answer(request, 422, "input nested too deeply", "invalid")

    app.add_middleware(RequestLimitsMiddleware,
                       get_runtime=lambda: getattr(app.state, "runtime", None),
                       metrics=app.state.metrics)
    app.include_router(health.router)
    app.include_router(scenes.router)
    app.include_router(detect.router)

    assets = _swagger_assets()
    if assets is not None:
        app.mount("/docs/static", StaticFiles(directory=assets), name="swagger-static")

    @app.get("/docs", include_in_schema=False)
    def docs() -> HTMLResponse:
        if assets is None:
            return HTMLResponse(
                "<!doctype html><title>DCHM API</title><h1>DCHM API</h1><p>The OpenAPI "
                'document: <a href="/openapi.json">/openapi.json</a> (install '
                "swagger-ui-bundle for Swagger UI).</p>")
        return get_swagger_ui_html(
            openapi_url="/openapi.json", title="DCHM API",
            swagger_js_url="/docs/static/swagger-ui-bundle.js",
            swagger_css_url="/docs/static/swagger-ui.css",
            swagger_favicon_url="/docs/static/favicon-32x32.png",
            swagger_ui_parameters={"validatorUrl": None})  # no request leaves the site

    def openapi() -> dict:
        """FastAPI's schema, with the 422 answers as they really are: ``{"detail": str}``."""
        if app.openapi_schema is None:
            from fastapi.openapi.utils import get_openapi

            spec = get_openapi(title=app.title, version=app.version,
                               description=app.description, routes=app.routes)
            ref = "#/components/schemas/ErrorResponse"
            for ops in spec.get("paths", {}).values():
                for op in ops.values():
                    r422 = op.get("responses", {}).get("422")
                    if r422 is not None:
                        r422["content"] = {"application/json": {"schema": {"$ref": ref}}}
                        r422.setdefault("description", "invalid request; detail names it")
            schemas = spec.get("components", {}).get("schemas", {})
            for name in ("HTTPValidationError", "ValidationError"):
                schemas.pop(name, None)
            app.openapi_schema = spec
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    app.include_router(streams.router)
    app.include_router(view.router)
    return app


app = create_app()
