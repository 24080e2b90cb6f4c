"""Prometheus metrics of one worker, in the text exposition format (version 0.0.4), hand-written to
keep the base install small. Counters, gauges and histograms with labels; thread-safe.

Every label value comes from a bounded set (methods, route templates, the service's own codes), so no
request can add a series. With several workers each process has its own registry: scrape every replica
(one worker each), or sum over workers in the query. Names follow Prometheus conventions (``_total``, ``_seconds``).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Sequence

# Frame latencies on a CPU: 1 ms to 10 s.
LATENCY_BUCKETS_S = (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0)
HTTP_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS"})


def method_label(method: str) -> str:
    """An HTTP method as a label value from a fixed set: a standard method as it is, anything else
    ``"other"`` (a client's invented method must not add a series)."""
    return method if method in HTTP_METHODS else "other"


def _labels(names: Sequence[str], values: tuple[str, ...], extra: str = "") -> str:
    parts = [f'{n}="{_escape(v)}"' for n, v in zip(names, values)]
    if extra:
        parts.append(extra)
    return "{" + ",".join(parts) + "}" if parts else ""


def _escape(value: str) -> str:
    return str(value).replace("\\", "\\\\").replace("\n", "\\n").replace('"', '\\"')


def _num(x: float) -> str:
    if math.isinf(x):
        return "+Inf" if x > 0 else "-Inf"
    x = float(x)
    return str(int(x)) if x.is_integer() and abs(x) < 1e15 else repr(x)


class _Metric:
    kind = ""

    def __init__(self, name: str, help_text: str, labelnames: Sequence[str] = ()) -> None:
        self.name, self.help, self.labelnames = name, help_text, tuple(labelnames)
        self._lock = threading.Lock()

    def _key(self, labels: dict[str, str]) -> tuple[str, ...]:
        if set(labels) != set(self.labelnames):
            raise ValueError(f"metric {self.name} takes labels {self.labelnames}, got {sorted(labels)}")
        return tuple(str(labels[n]) for n in self.labelnames)

    def header(self) -> list[str]:
        return [f"# HELP {self.name} {self.help}", f"# TYPE {self.name} {self.kind}"]


class Counter(_Metric):
    kind = "counter"

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._values: dict[tuple[str, ...], float] = {}

    def inc(self, amount: float = 1.0, **labels: str) -> None:
        key = self._key(labels)
        with self._lock:
            self._values[key] = self._values.get(key, 0.0) + amount

    def value(self, **labels: str) -> float:
        return self._values.get(self._key(labels), 0.0)

    def render(self) -> list[str]:
        with self._lock:
            items = sorted(self._values.items())
        if not items and not self.labelnames:
            items = [((), 0.0)]
        return self.header() + [f"{self.name}{_labels(self.labelnames, k)} {_num(v)}" for k, v in items]


class Gauge(Counter):
    kind = "gauge"

    def set(self, value: float, **labels: str) -> None:
        key = self._key(labels)
        with self._lock:
            self._values[key] = float(value)

    def dec(self, amount: float = 1.0, **labels: str) -> None:
        self.inc(-amount, **labels)


class Histogram(_Metric):
    kind = "histogram"

    def __init__(self, name: str, help_text: str, labelnames: Sequence[str] = (),
                 buckets: Sequence[float] = LATENCY_BUCKETS_S) -> None:
        super().__init__(name, help_text, labelnames)
        self.buckets = tuple(sorted(buckets))
        self._data: dict[tuple[str, ...], tuple[list[int], list[float]]] = {}  # key -> (bucket counts, [sum, n])

    def observe(self, value: float, **labels: str) -> None:
        key = self._key(labels)
        with self._lock:
            counts, total = self._data.setdefault(key, ([0] * len(self.buckets), [0.0, 0.0]))
            for i, upper in enumerate(self.buckets):
                if value <= upper:
                    counts[i] += 1
            total[0] += value
            total[1] += 1

    def count(self, **labels: str) -> int:
        data = self._data.get(self._key(labels))
        return int(data[1][1]) if data else 0

    def render(self) -> list[str]:
        lines = self.header()
        with self._lock:
            items = sorted((k, (list(c), list(t))) for k, (c, t) in self._data.items())
        for key, (counts, (total, n)) in items:
            for upper, c in zip(self.buckets, counts):
                le = 'le="' + _num(upper) + '"'
                lines.append(f"{self.name}_bucket{_labels(self.labelnames, key, le)} {c}")
            le_inf = 'le="+Inf"'
            lines.append(f"{self.name}_bucket{_labels(self.labelnames, key, le_inf)} {int(n)}")
            lines.append(f"{self.name}_sum{_labels(self.labelnames, key)} {_num(total)}")
            lines.append(f"{self.name}_count{_labels(self.labelnames, key)} {int(n)}")
        return lines


class ServiceMetrics:
    """The service's metrics (one instance per app, on ``app.state.metrics``)."""

    def __init__(self) -> None:
        self.requests = Counter("echotrack_http_requests_total", "HTTP requests by route and status",
                                ("method", "route", "status"))
        self.frames = Counter("echotrack_frames_total", "frames received on streams and in videos, by outcome",
                              ("outcome",))  # processed / dropped / error
        self.dropped = Counter("echotrack_dropped_frames_total", "frames overwritten by newer ones (backpressure)")
        self.stage_latency = Histogram("echotrack_stage_latency_seconds", "engine time per frame and stage",
                                       ("stage",))
        self.frame_latency = Histogram("echotrack_frame_latency_seconds",
                                       "stream frame arrival to result sent (queueing included)")
        self.active_streams = Gauge("echotrack_active_sessions", "open WebSocket streams and /v1/track jobs")
        self.streams = Counter("echotrack_streams_total", "streams opened, refused for lack of a slot, and "
                               "dropped for not reading (send_timeout)", ("outcome",))
        self.queries = Counter("echotrack_queries_total", "query encodings and cache hits", ("outcome",))
        self.stream_errors = Counter("echotrack_stream_errors_total", "error messages sent on streams", ("code",))

    def all(self) -> list[_Metric]:
        return [self.requests, self.frames, self.dropped, self.stage_latency, self.frame_latency,
                self.active_streams, self.streams, self.queries, self.stream_errors]

    def render(self) -> str:
        return "\n".join(line for m in self.all() for line in m.render()) + "\n"
