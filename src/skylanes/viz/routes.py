"""A map of the flight graph with a sample of approved routes (paper Figure 3(b))."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from skylanes.errors import OutputError

if TYPE_CHECKING:
    from collections.abc import Mapping, Sequence
    from pathlib import Path

    from skylanes.graph.unit import UnitGraph
    from skylanes.plans import Visit
    from skylanes.trajectory import Trajectory

__all__ = ["RouteSource", "plot_routes"]


class RouteSource(Protocol):
    """What :func:`plot_routes` reads of a run (a :class:`skylanes.sim.SimulationResult`)."""

    @property
    def trajectories(self) -> Mapping[str, Trajectory]:
        """Every approved trajectory by operation id."""

    @property
    def visits(self) -> Mapping[str, Sequence[Visit]]:
        """The group visits of every approved plan by operation id."""

    @property
    def settings(self) -> Mapping[str, Any]:
        """The run's ``planner``, ``hover`` and ``semantics``."""


def plot_routes(
    unit: UnitGraph,
    run: RouteSource,
    path: str | Path,
    *,
    duration_s: float | None = None,
    sample: int = 6,
    seed: int = 0,
) -> Path:
    """Draw the unit graph and ``sample`` routes of ``run``; mark start, waypoints and end.

    Start: green circle; intermediate group vertices: blue squares; end: red cross (as in
    the paper's Figure 3(b)). The title names the map and how many routes are drawn; the
    caption under it the planner, the simulated ``duration_s`` (when given), the hover
    policy and the semantics of the run. Written as PNG (or any format matplotlib knows
    from the suffix). Returns the path.
    """
    from pathlib import Path

    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    path = Path(path)
    xyz = unit.xyz
    x0, y0 = xyz[:, 0].min(), xyz[:, 1].min()
    pieces = np.stack(
        [xyz[unit.edge_src[0::2], :2] - (x0, y0), xyz[unit.edge_dst[0::2], :2] - (x0, y0)],
        axis=1,
    )
    fig, ax = plt.subplots(figsize=(8, 8), dpi=120)
    ax.add_collection(LineCollection(list(pieces), colors="#b8b8b8", linewidths=0.6, zorder=1))
    rng = np.random.default_rng(seed)
    trajectories, visits = run.trajectories, run.visits
    ops = sorted(trajectories)
    chosen = [ops[i] for i in sorted(rng.choice(len(ops), min(sample, len(ops)), replace=False))]
    colors = plt.get_cmap("tab10")
    for i, op in enumerate(chosen):
        tr = trajectories[op]
        pts = xyz[tr.vertices, :2] - (x0, y0)
        ax.plot(pts[:, 0], pts[:, 1], color=colors(i % 10), linewidth=1.8, zorder=2, label=op)
        marks = visits.get(op, ()) if visits else ()
        mids = [xyz[v.vertex, :2] - (x0, y0) for v in marks[1:-1]]
        if mids:
            m = np.array(mids)
            ax.scatter(m[:, 0], m[:, 1], marker="s", s=40, color="#1f77b4", zorder=3)
        ax.scatter([pts[0, 0]], [pts[0, 1]], marker="o", s=70, color="#2ca02c", zorder=4)
        ax.scatter([pts[-1, 0]], [pts[-1, 1]], marker="X", s=80, color="#d62728", zorder=4)
    ax.set_aspect("equal")
    ax.autoscale()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(
        f"{unit.source}: {len(chosen)} of {len(ops)} approved routes\n{_caption(run, duration_s)}",
        fontsize="medium",
    )
    if chosen:
        ax.legend(loc="upper right", fontsize=7, title="operation")
    ax.text(
        0.01,
        0.01,
        "start: green circle, waypoints: blue squares, end: red cross\n"
        "Map data (c) OpenStreetMap contributors, ODbL",
        transform=ax.transAxes,
        fontsize=7,
        color="#444444",
    )
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, bbox_inches="tight")
    except OSError as exc:
        msg = f"cannot write the figure {path}: {exc.strerror or exc}"
        raise OutputError(msg) from exc
    finally:
        plt.close(fig)
    return path


def _caption(run: RouteSource, duration_s: float | None) -> str:
    """``planner fast, 300 s simulated, hover reserved, paper semantics``."""
    settings = run.settings
    parts = [f"planner {settings.get('planner', '?')}"]
    if duration_s is not None:
        parts.append(f"{duration_s:g} s simulated")
    parts.append(f"hover {settings.get('hover', '?')}")
    parts.append(f"{settings.get('semantics', '?')} semantics")
    return ", ".join(parts)
