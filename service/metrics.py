"""Prometheus metrics for one app (its own registry, so several apps can live in a test).

Requests by route and status, request latency by route, detection latency per stage,
queue depth (in flight, running, waiting, bodies being read), refusals by reason, scenes
and the memory their detectors keep. ``GET /metrics`` serves :meth:`Metrics.render`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.exposition import CONTENT_TYPE_LATEST

__all__ = ["Metrics", "route_label", "CONTENT_TYPE_LATEST"]

_ROUTES = ("/health", "/ready", "/metrics", "/detect", "/scenes", "/openapi.json", "/docs")


def route_label(path: str) -> str:
    """A bounded route label: the route template, or ``other`` for unknown paths."""
    if path.startswith("/scenes/"):
        return "/scenes/{scene_id}"
    if path.startswith("/docs"):
        return "/docs"
    return path if path in _ROUTES else "other"


class Metrics:
    """The app's metrics. ``runtime`` (a callable returning the Runtime or ``None``) is read
    at scrape time for the queue, scene and memory gauges."""

    def __init__(self, runtime: Callable[[], Any]) -> None:
        self.registry = CollectorRegistry()
        r = self.registry
        self.requests = Counter("dchm_requests", "HTTP requests by route, method and status",
                                ["route", "method", "status"], registry=r)
        self.latency = Histogram("dchm_request_seconds", "HTTP request latency by route",
                                 ["route"], registry=r,
                                 buckets=(0.005, 0.02, 0.05, 0.1, 0.25, 0.5, 1, 2, 5, 10, 30))
        self.stages = Histogram("dchm_stage_seconds", "POST /detect latency per stage",
                                ["stage"], registry=r,
                                buckets=(0.001, 0.005, 0.02, 0.05, 0.1, 0.25, 0.5, 1, 2, 5))
        self.refusals = Counter("dchm_refusals", "requests refused, by reason", ["reason"],
                                registry=r)
        queue = Gauge("dchm_queue", "detection admission: requests in each state", ["state"],
                      registry=r)
        for state in ("in_flight", "running", "waiting", "reading"):
            queue.labels(state).set_function(self._queue_value(runtime, state))
        Gauge("dchm_queue_capacity", "detection slots (workers + max_queue)", registry=r
              ).set_function(lambda: getattr(getattr(runtime(), "admission", None),
                                             "capacity", 0))
        Gauge("dchm_scenes", "registered scenes", registry=r).set_function(
            lambda: len(runtime().store) if runtime() is not None else 0)
        Gauge("dchm_scene_memory_bytes", "memory the scenes' and ad-hoc detectors keep "
              "(estimate)", registry=r).set_function(
            lambda: runtime().memory_bytes() if runtime() is not None else 0)

    @staticmethod
    def _queue_value(runtime: Callable[[], Any], state: str) -> Callable[[], float]:
        def value() -> float:
            rt = runtime()
            return float(rt.admission.snapshot()[state]) if rt is not None else 0.0
        return value

    def observe_request(self, path: str, method: str, status: int, seconds: float) -> None:
        route = route_label(path)
        self.requests.labels(route, method, str(status)).inc()
        self.latency.labels(route).observe(seconds)

    def observe_stages(self, timings_ms: Mapping[str, float]) -> None:
        for stage, ms in timings_ms.items():
            self.stages.labels(stage).observe(max(0.0, float(ms)) / 1000.0)

    def refuse(self, reason: str) -> None:
        self.refusals.labels(reason).inc()

    def render(self) -> bytes:
        return generate_latest(self.registry)
