"""Prometheus metrics of the API: requests, latencies, jobs by status, queue depth, durations.

Request counters live in this process; job counts, queue depth and job durations are read
from Redis at scrape time (the workers record durations in the job store), so every API
replica reports the same job numbers.
"""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

from prometheus_client import CollectorRegistry, Counter, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily, HistogramMetricFamily
from prometheus_client.registry import Collector
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.jobs import STATUSES

if TYPE_CHECKING:
    from service.jobs import JobStore
    from service.queue import TaskQueue

CONTENT_TYPE = "text/plain; version=0.0.4; charset=utf-8"


class _JobCollector(Collector):
    """Reads job numbers from Redis on every scrape."""

    def __init__(self, store: JobStore, queue: TaskQueue) -> None:
        self.store = store
        self.queue = queue

    def collect(self) -> Iterator[Any]:
        jobs = GaugeMetricFamily("regiontx_jobs", "Stored jobs by status", labels=["status"])
        depth = GaugeMetricFamily("regiontx_queue_depth", "Task messages waiting in the queue")
        durations = HistogramMetricFamily(
            "regiontx_job_duration_seconds",
            "Run time of finished jobs (started to finished)",
            labels=["status"],
        )
        try:
            counts = self.store.count_by_status()
            waiting = self.queue.depth()
            histograms = {s: self.store.duration_histogram(s) for s in STATUSES}
        except Exception:
            return  # Redis down: /readyz says so; the request metrics still render
        for status, count in counts.items():
            jobs.add_metric([status], count)
        depth.add_metric([], waiting)
        for status, (buckets, total, count) in histograms.items():
            if status in ("succeeded", "failed", "canceled"):
                rows = [(repr(bound), n) for bound, n in buckets] + [("+Inf", count)]
                durations.add_metric([status], rows, total)
        yield jobs
        yield depth
        yield durations


class ApiMetrics:
    """A private registry (one per app) with request metrics and the job collector."""

    def __init__(self, store: JobStore, queue: TaskQueue) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "regiontx_http_requests",
            "HTTP requests by method, route template and status",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "regiontx_http_request_duration_seconds",
            "HTTP request latency by method and route template",
            ["method", "route"],
            registry=self.registry,
        )
        self.registry.register(_JobCollector(store, queue))

    def render(self) -> bytes:
        """Return the text exposition of every metric."""
        return generate_latest(self.registry)


class RequestMetricsMiddleware:
    """ASGI middleware that counts and times requests by route template."""

    def __init__(self, app: ASGIApp, metrics: ApiMetrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        started = time.perf_counter()
        status = 500

        async def send_wrapper(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            # The template, not the raw path, keeps label cardinality bounded.
            template = getattr(route, "path", None) or "unmatched"
            method = scope.get("method", "")
            self.metrics.requests.labels(method, template, str(status)).inc()
            self.metrics.latency.labels(method, template).observe(time.perf_counter() - started)
