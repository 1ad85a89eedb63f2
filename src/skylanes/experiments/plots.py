"""Paper-style figures of a sweep, drawn from its results table alone.

Three panels as in the paper's Figures 4-9: admission ratio, tour delay (group workload)
or delay to client (delivery), and planning runtime (the sum of the planning times of all
requests of a run, the paper's "runtime", on a log scale). Each line is one combination of
the swept parameters other than the x axis; markers are the means over iterations and
error bars one standard deviation (no bar with a single iteration). A caption under the
title names the planner, the map, the simulated duration, the hover policy and the
semantics (the values, or "see legend" when they are swept) and says what the markers and
error bars are.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from skylanes.errors import OutputError, ParameterError

if TYPE_CHECKING:
    import pandas as pd
    from matplotlib.figure import Figure

__all__ = ["PARAMETER_COLUMNS", "caption", "plot_results", "series_columns"]

#: Parameter columns a results table may sweep, in legend order.
PARAMETER_COLUMNS: tuple[str, ...] = (
    "algorithm",
    "rate",
    "groups",
    "group_size",
    "leg_limit",
    "warehouses",
    "chargers",
    "battery",
    "client_deadline",
    "return_deadline",
    "charge_time",
    "duration",
    "planner",
    "hover",
    "semantics",
)

_LABELS = {
    "rate": "rate {}/s",
    "groups": "groups {}",
    "group_size": "size {}",
    "warehouses": "Nw={}",
    "chargers": "Nch={}",
    "hover": "hover {}",
    "semantics": "{} sem.",
    "planner": "{}",
    "duration": "{} s",
}
_AXIS = {
    "rate": "request rate [1/s]",
    "groups": "number of groups",
    "group_size": "group size (waypoints per group)",
    "warehouses": "warehouses per group (Nw)",
    "chargers": "chargers (Nch)",
}


def series_columns(results: pd.DataFrame, x: str) -> list[str]:
    """The parameter columns other than ``x`` that take more than one value."""
    return [c for c in PARAMETER_COLUMNS if c != x and c in results and results[c].nunique() > 1]


_CAPTIONED = (
    ("planner", "planner {}"),
    ("map", "map {}"),
    ("duration", "{} s simulated"),
    ("hover", "hover {}"),
    ("semantics", "{} semantics"),
)


def _shown(value: object) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def caption(results: pd.DataFrame) -> str:
    """What a figure of ``results`` shows: its settings, and what its marks and bars are.

    Examples
    --------
    >>> import pandas as pd
    >>> rows = pd.DataFrame({"planner": ["fast", "fast"], "map": ["grid:5x5:20"] * 2,
    ...                      "duration": [600.0, 600.0], "hover": ["free", "reserved"],
    ...                      "semantics": ["paper"] * 2, "iteration": [0, 1]})
    >>> print(caption(rows))
    planner fast, map grid:5x5:20, 600 s simulated, hover: see legend, paper semantics
    markers: mean over 2 iterations; error bars: one standard deviation over the iterations
    """
    parts = []
    for col, text in _CAPTIONED:
        if col not in results:
            continue
        values = results[col].unique()
        parts.append(text.format(_shown(values[0])) if len(values) == 1 else f"{col}: see legend")
    n = int(results["iteration"].nunique()) if "iteration" in results else 1
    marks = (
        f"markers: mean over {n} iterations; error bars: one standard deviation over the "
        "iterations"
        if n > 1
        else "markers: one run each (a single iteration: no error bars)"
    )
    return ", ".join(parts) + "\n" + marks


def _label(cols: list[str], values: tuple[object, ...]) -> str:
    parts = []
    for col, value in zip(cols, values, strict=True):
        if col == "algorithm":
            parts.append("w" if value == "groups" else "d")
        else:
            parts.append(_LABELS.get(col, col + " {}").format(_shown(value)))
    return ", ".join(parts) or "all"


def plot_results(
    results: pd.DataFrame,
    x: str,
    out_stem: str | Path,
    *,
    title: str | None = None,
) -> list[Path]:
    """Draw the three-panel figure of ``results`` against ``x``; write PNG and SVG.

    Parameters
    ----------
    results
        A results table (one row per run) as ``run_sweep`` writes it.
    x
        The column on the x axis.
    out_stem
        Output path without suffix; ``.png`` and ``.svg`` are written.
    title
        Figure title; the :func:`caption` of ``results`` is written under it.

    Returns
    -------
    list of Path
        The PNG and the SVG.
    """
    import matplotlib as mpl

    mpl.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    if x not in results or not len(results):
        msg = f"the results table has no rows with column {x!r}"
        raise ParameterError(msg)
    delivery = "workload" in results and bool((results["workload"] == "delivery").any())
    delay_col = "mean_delay_to_client_s" if delivery else "mean_tour_delay_s"
    panels = [
        ("admission_ratio", "admission ratio [%]", 100.0),
        (delay_col, "mean delay to client [s]" if delivery else "mean tour delay [s]", 1.0),
        ("plan_seconds_total", "runtime: planning, all requests [s]", 1.0),
    ]
    cols = series_columns(results, x)
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8), constrained_layout=True)
    groups = results.groupby(cols, sort=True) if cols else [((), results)]
    # one colour per combination of the series columns other than the algorithm, so that
    # "w" (solid) and "d" (dashed) of the same scenario share it
    colour_cols = [c for c in cols if c != "algorithm"]
    combos = sorted(set(zip(*(results[c] for c in colour_cols), strict=True)))
    colours = {k: i for i, k in enumerate(combos)} if colour_cols else {}
    cmap = plt.get_cmap("tab20" if len(colours) > 10 else "tab10")
    for key, sub in groups:
        values = key if isinstance(key, tuple) else (key,)
        dashed = "algorithm" in cols and values[cols.index("algorithm")] == "baseline"
        ckey = tuple(v for c, v in zip(cols, values, strict=True) if c != "algorithm")
        n = colours.get(ckey, 0)
        stats = sub.groupby(x, sort=True)
        for ax, (col, _, scale) in zip(axes, panels, strict=True):
            data = stats[col].agg(["mean", "std", "count"])
            xs = data.index.to_numpy(dtype=float)
            mean = data["mean"].to_numpy(dtype=float) * scale
            std = np.where(data["count"] > 1, data["std"].to_numpy(dtype=float), 0.0) * scale
            ax.errorbar(
                xs,
                mean,
                yerr=np.nan_to_num(std),
                marker="o",
                markersize=3.5,
                capsize=2.5,
                linestyle="--" if dashed else "-",
                color=cmap(n % cmap.N),
                label=_label(cols, values),
            )
    for ax, (_, ylabel, _) in zip(axes, panels, strict=True):
        ax.set_xlabel(_AXIS.get(x, x))
        ax.set_ylabel(ylabel)
        ax.grid(visible=True, alpha=0.3)
        xs = results[x].to_numpy(dtype=float)
        if x == "rate" and xs.min() > 0 and xs.max() / xs.min() >= 20:
            ax.set_xscale("log")
    axes[2].set_yscale("log")
    axes[0].set_ylim(-2, 102)
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(
        handles,
        labels,
        loc="outside lower center",
        ncol=min(6, max(1, len(labels))),
        fontsize="small",
        frameon=False,
    )
    fig.suptitle((f"{title}\n" if title else "") + caption(results), fontsize="medium")
    try:
        return _save(fig, Path(out_stem))
    finally:
        plt.close(fig)


def _save(fig: Figure, stem: Path) -> list[Path]:
    """Write ``fig`` as ``stem.png`` and ``stem.svg``."""
    paths = [stem.parent / f"{stem.name}.png", stem.parent / f"{stem.name}.svg"]
    try:
        stem.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(paths[0], dpi=110)
        fig.savefig(paths[1])
    except OSError as exc:
        msg = f"cannot write the figure to {stem.parent}: {exc.strerror or exc}"
        raise OutputError(msg) from exc
    return paths
