"""Simulation: workloads of the paper's Section V and the runner that plans them."""

from __future__ import annotations

from skylanes.sim.runner import InFlightOptions, PlannerOptions, SimulationResult, simulate
from skylanes.sim.workload import (
    DeliveryWorkload,
    StreamRequest,
    WorkloadConfig,
    generate_deliveries,
    generate_requests,
    read_requests,
    write_requests,
)

__all__ = [
    "DeliveryWorkload",
    "InFlightOptions",
    "PlannerOptions",
    "SimulationResult",
    "StreamRequest",
    "WorkloadConfig",
    "generate_deliveries",
    "generate_requests",
    "read_requests",
    "simulate",
    "write_requests",
]
