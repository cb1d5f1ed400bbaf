"""The FastAPI application: ``create_app(settings=None)`` and a module-level ``app``.

Models load once, in the lifespan (:meth:`service.runtime.Runtime.start`), and reach the
routes through :data:`service.api.deps.RuntimeDep`.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request
from fastapi.responses import JSONResponse

import dchm

from .api.routes import detect, health, scenes, streams, view
from .core.config import Settings
from .events import install as install_streams
from .events import uninstall as uninstall_streams
from .middleware import RequestLimitsMiddleware
from .runtime import Runtime, ServiceInputError

__all__ = ["create_app", "app"]


def create_app(settings: Settings | None = None, runtime: Runtime | None = None) -> FastAPI:
    """Build the app. ``runtime`` (tests) replaces the one the lifespan would load."""
    settings = settings or (runtime.settings if runtime else Settings())

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        app.state.runtime = runtime or Runtime.start(settings)
        install_streams(app, app.state.runtime)
        yield
        uninstall_streams(app)
        app.state.runtime = None

    app = FastAPI(
        title="DCHM multi-camera pedestrian detection",
        version=dchm.__version__,
        description="Label-free multi-view detection (after DCHM, ICCV 2025): register a "
        "calibrated site, post synchronized frame sets, get people on the ground plane.",
        lifespan=lifespan,
    )
    app.state.runtime = None
    app.state.streams = None

    @app.exception_handler(ServiceInputError)
    async def _input_error(request: Request, exc: ServiceInputError) -> JSONResponse:
        return JSONResponse(status_code=422, content={"detail": str(exc)})

    app.add_middleware(RequestLimitsMiddleware,
                       get_runtime=lambda: getattr(app.state, "runtime", None))
    app.include_router(health.router)
    app.include_router(scenes.router)
    app.include_router(detect.router)
    app.include_router(streams.router)
    app.include_router(view.router)
    return app


app = create_app()
