"""Experiment sweeps of the paper's Section V: definitions, the Dask runner and figures.

``load_config("fig6", quick=True)`` reads a packaged definition; ``run_sweep`` runs every
(point, iteration) as an independent Dask task and writes one tidy results table;
``plot_experiment`` draws the paper-style figure from that table.
"""

from __future__ import annotations

from skylanes.experiments.config import (
    CONFIG_NAMES,
    ExperimentConfig,
    RunSpec,
    load_config,
    parse_config,
)

__all__ = ["CONFIG_NAMES", "ExperimentConfig", "RunSpec", "load_config", "parse_config"]
