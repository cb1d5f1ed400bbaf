"""Stream figures for Prometheus, kept apart from any ``/metrics`` route.

:data:`STREAM_STATS` counts, per scene and camera, what the stream sessions
(:mod:`service.streams`) do: active streams, frames read, frames skipped (dropped from a
full buffer or passed over by the newest-set policy), frame sets answered and the
frame-to-answer latency (a histogram, seconds). It needs nothing but the standard library.

To publish the figures on the service's ``/metrics`` (prometheus-client), register the
collector once where the registry is made::

    from service.stream_metrics import STREAM_STATS
    STREAM_STATS.register(prometheus_client.REGISTRY)   # or the app's own registry

Metric names: ``dchm_streams_active`` (gauge), ``dchm_stream_frames_read_total`` and
``dchm_stream_frames_skipped_total`` (counters, labels ``scene``, ``camera``),
``dchm_stream_frame_sets_total`` and ``dchm_stream_sets_skipped_total`` (counters, label
``scene``), ``dchm_stream_latency_seconds`` (histogram, label ``scene``).
"""

from __future__ import annotations

import threading
from collections import defaultdict
from typing import Any

__all__ = ["LATENCY_BUCKETS", "StreamStats", "STREAM_STATS"]

#: Upper bounds of the latency histogram's buckets, seconds.
LATENCY_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 5.0, 10.0)


class StreamStats:
    """Thread-safe counters of every stream in this process."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.reset()

    def reset(self) -> None:
        with self._lock:
            self.active: dict[str, int] = defaultdict(int)
            self.frames_read: dict[tuple[str, str], int] = defaultdict(int)
            self.frames_skipped: dict[tuple[str, str], int] = defaultdict(int)
            self.frame_sets: dict[str, int] = defaultdict(int)
            self.sets_skipped: dict[str, int] = defaultdict(int)
            self.latency_buckets: dict[str, list[int]] = {}
            self.latency_sum: dict[str, float] = defaultdict(float)

    # -- what the sessions call -----------------------------------------------------------
    def started(self, scene: str) -> None:
        with self._lock:
            self.active[scene] += 1

    def stopped(self, scene: str) -> None:
        with self._lock:
            self.active[scene] = max(0, self.active[scene] - 1)

    def forget(self, scene: str) -> None:
        """Drop a deleted scene's series (its label values do not outlive it)."""
        with self._lock:
            for table in (self.active, self.frame_sets, self.sets_skipped,
                          self.latency_buckets, self.latency_sum):
                table.pop(scene, None)
            for table2 in (self.frames_read, self.frames_skipped):
                for key in [k for k in table2 if k[0] == scene]:
                    del table2[key]

    def read(self, scene: str, camera: str) -> None:
        with self._lock:
            self.frames_read[(scene, camera)] += 1

    def skipped(self, scene: str, camera: str, n: int) -> None:
        with self._lock:
            self.frames_skipped[(scene, camera)] += int(n)

    def answered(self, scene: str, latency_s: float, sets_skipped: int) -> None:
        with self._lock:
            self.frame_sets[scene] += 1
            self.sets_skipped[scene] += int(sets_skipped)
            b = self.latency_buckets.setdefault(scene, [0] * (len(LATENCY_BUCKETS) + 1))
            for i, ub in enumerate(LATENCY_BUCKETS):
                if latency_s <= ub:
                    b[i] += 1
            b[-1] += 1  # +Inf
            self.latency_sum[scene] += float(latency_s)

    # -- what a /metrics route reads --------------------------------------------------------
    def snapshot(self) -> dict[str, Any]:
        """Plain copies of every figure (JSON-friendly keys)."""
        with self._lock:
            return {
                "streams_active": sum(self.active.values()),
                "frames_read": {f"{s}/{c}": n for (s, c), n in self.frames_read.items()},
                "frames_skipped": {f"{s}/{c}": n for (s, c), n in self.frames_skipped.items()},
                "frame_sets": dict(self.frame_sets),
                "sets_skipped": dict(self.sets_skipped),
                "latency_count": {s: b[-1] for s, b in self.latency_buckets.items()},
                "latency_sum_s": dict(self.latency_sum),
            }

    def collect(self) -> list[Any]:
        """prometheus-client metric families (the custom-collector protocol)."""
        from prometheus_client.core import (
            CounterMetricFamily,
            GaugeMetricFamily,
            HistogramMetricFamily,
        )

        with self._lock:
            active = GaugeMetricFamily("dchm_streams_active", "stream sessions running")
            active.add_metric([], float(sum(self.active.values())))
            read = CounterMetricFamily("dchm_stream_frames_read", "frames read per camera",
                                       labels=["scene", "camera"])
            for (s, c), n in self.frames_read.items():
                read.add_metric([s, c], float(n))
            skipped = CounterMetricFamily(
                "dchm_stream_frames_skipped", "frames dropped or passed over per camera",
                labels=["scene", "camera"])
            for (s, c), n in self.frames_skipped.items():
                skipped.add_metric([s, c], float(n))
            sets = CounterMetricFamily("dchm_stream_frame_sets", "frame sets answered",
                                       labels=["scene"])
            for s, n in self.frame_sets.items():
                sets.add_metric([s], float(n))
            sets_sk = CounterMetricFamily("dchm_stream_sets_skipped",
                                          "frame sets passed over (newest-set policy)",
                                          labels=["scene"])
            for s, n in self.sets_skipped.items():
                sets_sk.add_metric([s], float(n))
            lat = HistogramMetricFamily("dchm_stream_latency_seconds",
                                        "frame-to-answer latency", labels=["scene"])
            for s, b in self.latency_buckets.items():
                buckets = [(str(ub), float(b[i])) for i, ub in enumerate(LATENCY_BUCKETS)]
                buckets.append(("+Inf", float(b[-1])))
                lat.add_metric([s], buckets, sum_value=self.latency_sum[s])
        return [active, read, skipped, sets, sets_sk, lat]

    def register(self, registry: Any) -> None:
        """Add these figures to a prometheus-client ``CollectorRegistry``."""
        registry.register(self)


#: The process's stream figures (one per process, like prometheus-client's own registry).
STREAM_STATS = StreamStats()
