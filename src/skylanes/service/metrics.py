"""Prometheus metrics of one service instance (its own registry, so apps do not share)."""

from __future__ import annotations

from prometheus_client import (
    CollectorRegistry,
    Counter,
    Gauge,
    Histogram,
    disable_created_metrics,
    generate_latest,
)

disable_created_metrics()  # type: ignore[no-untyped-call]  # _created series are noise here

__all__ = ["ServiceMetrics"]


class ServiceMetrics:
    """Requests, approvals, rejections by reason, planning latency, operations held, start-up."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "skylanes_http_requests",
            "HTTP requests answered",
            ["method", "route", "status"],
            registry=self.registry,
        )
        self.approvals = Counter(
            "skylanes_approvals", "approved operations", ["kind"], registry=self.registry
        )
        self.rejections = Counter(
            "skylanes_rejections",
            "rejected operation requests",
            ["kind", "reason"],
            registry=self.registry,
        )
        self.planning = Histogram(
            "skylanes_planning_seconds",
            "time to plan or validate one request (without storage)",
            ["kind"],
            buckets=(0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.2, 0.5, 1.0, 5.0),
            registry=self.registry,
        )
        self.replans = Counter(
            "skylanes_replans",
            "plans made beside others that met an allocation made meanwhile, made again alone",
            registry=self.registry,
        )
        self.in_airspace = Gauge(
            "skylanes_operations_in_airspace",
            "operations holding resources now",
            registry=self.registry,
        )
        self.log_behind = Gauge(
            "skylanes_log_behind_changes",
            "changes of other servers on the database not applied here yet (PostgreSQL)",
            registry=self.registry,
        )
        self.log_lag = Gauge(
            "skylanes_log_lag_seconds",
            "seconds since this server's airspace was last known to hold every change "
            "committed to the database (PostgreSQL; 0 when up to date)",
            registry=self.registry,
        )
        self.startup = Gauge(
            "skylanes_startup_seconds",
            "time the start-up spent, by phase (graph, storage, warm_up, rebuild)",
            ["phase"],
            registry=self.registry,
        )

    def render(self) -> bytes:
        """The Prometheus text exposition."""
        return generate_latest(self.registry)
