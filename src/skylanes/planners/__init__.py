"""Planners: pure functions of (unit graph, airspace, request) that return a plan."""

from __future__ import annotations

from skylanes.planners.validate import validate_path

__all__ = ["validate_path"]
