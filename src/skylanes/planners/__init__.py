"""Planners: pure functions of (unit graph, airspace, request) that return a plan."""

from __future__ import annotations

from skylanes.planners.reference import utm_compute_path
from skylanes.planners.validate import validate_path

__all__ = ["utm_compute_path", "validate_path"]
