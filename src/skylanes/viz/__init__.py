"""Figures: the flight graph with approved routes (paper Figure 3(b) style)."""

from __future__ import annotations

from skylanes.viz.routes import plot_routes

__all__ = ["plot_routes"]
