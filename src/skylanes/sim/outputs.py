"""Writing a simulation's files and verifying its schedule (every run checks itself)."""

from __future__ import annotations

import json
import logging
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

from skylanes.errors import OutputError
from skylanes.schedule import schedule_table, write_schedule
from skylanes.sim.workload import write_requests
from skylanes.verify import check_kinematics, check_separation, motions, zone_incursions

if TYPE_CHECKING:
    from collections.abc import Sequence

    import pandas as pd

    from skylanes.graph.unit import UnitGraph
    from skylanes.sim.runner import SimulationResult
    from skylanes.sim.workload import StreamRequest

__all__ = ["verify_result", "write_run"]

logger = logging.getLogger(__name__)


def verify_result(
    unit: UnitGraph, result: SimulationResult, *, table: pd.DataFrame | None = None
) -> dict[str, Any]:
    """The independent separation and kinematics check of a run's schedule.

    With zones, also their incursions (:func:`skylanes.verify.zone_incursions`, from the
    positions alone): ``zone_incursions`` and ``zone_incursion_examples``. A run that
    replanned in flight counts them with its ``lead``: from each zone's ``announce +
    lead`` on, but the way out of a drone inside it then.

    ``table`` is the run's schedule table when the caller has it already.
    """
    if table is None:
        table = schedule_table(unit, result.trajectories)
    steps = motions(table)  # once for both checks, which run side by side
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="skylanes-check") as pool:
        kinematics = pool.submit(check_kinematics, table, d=unit.d, unit=unit, steps=steps)
        sep = check_separation(table, d=unit.d, steps=steps)
        kin = kinematics.result()
    zones: dict[str, Any] = {}
    if result.zones:
        crs = result.zone_crs or unit.crs
        assert crs is not None  # (the zones were placed in it)
        report = zone_incursions(table, result.zones, crs=crs, steps=steps, lead=result.lead)
        zones = {
            "zone_incursions": report.zone_incursions,
            "zone_incursion_examples": report.examples,
        }
    return {
        **zones,
        "violations": sep.violations,
        "violations_with_hover": sep.violations_with_hover,
        "min_separation_m": None
        if sep.min_separation_m is None
        else round(sep.min_separation_m, 6),
        "max_step_m": round(kin.max_step_m, 6),
        "kinematics_ok": kin.ok,
        "violation_examples": sep.examples,
    }


def write_run(
    unit: UnitGraph,
    requests: Sequence[StreamRequest],
    result: SimulationResult,
    out: str | Path,
    *,
    extra: dict[str, Any] | None = None,
) -> tuple[dict[str, Any], dict[str, Path]]:
    """Write a run's files into ``out``; return the summary (verified) and the paths.

    Files: ``requests.parquet`` (the stream, replayable), ``records.parquet`` (one row per
    request), ``schedule.parquet`` (docs/model.md section 4, CRS recorded), ``summary.json``,
    for a run with zones ``zones.geojson`` (its zones, times in steps; the summary's
    ``zone_crs`` is the CRS they were placed in), which ``skylanes view`` shows, and for a
    run that replanned in flight ``versions.parquet`` (one row per version of every flight;
    the schedule holds what each flew).
    """
    out = Path(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        msg = f"cannot create output directory {out}: {exc.strerror or exc}"
        raise OutputError(msg) from exc
    t0 = time.perf_counter()
    table = schedule_table(unit, result.trajectories)
    t1 = time.perf_counter()
    # the stream and the schedule are written while the checks run (both mostly in
    # numpy, SciPy and Arrow, which let the GIL go)
    with ThreadPoolExecutor(max_workers=1, thread_name_prefix="skylanes-write") as pool:
        written = pool.submit(
            lambda: (
                write_requests(requests, out / "requests.parquet"),
                write_schedule(
                    table, out / "schedule.parquet", crs=unit.crs, d=unit.d, lead=result.lead
                ),
            )
        )
        checks = verify_result(unit, result, table=table)
        t2 = time.perf_counter()
        requests_path, schedule_path = written.result()
    logger.info(
        "schedule table (%d rows) in %.1f s, checks in %.1f s, files %.1f s later",
        len(table),
        t1 - t0,
        t2 - t1,
        time.perf_counter() - t2,
    )
    summary = {**result.summary(), **(extra or {}), **checks}
    if result.zones:
        summary["zone_crs"] = result.zone_crs
    paths = {
        "requests": requests_path,
        "schedule": schedule_path,
        "records": out / "records.parquet",
        "summary": out / "summary.json",
    }
    if result.zones:
        paths["zones"] = out / "zones.geojson"
    if result.versions is not None:
        paths["versions"] = out / "versions.parquet"
    try:
        if result.zones:
            features = [z.to_geojson() for z in result.zones]
            doc = {"type": "FeatureCollection", "features": features}
            paths["zones"].write_text(json.dumps(doc) + "\n", encoding="utf-8")
        result.records.to_parquet(paths["records"], index=False)
        if result.versions is not None:
            result.versions.to_parquet(paths["versions"], index=False)
        paths["summary"].write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    except OSError as exc:
        msg = f"cannot write into {out}: {exc.strerror or exc}"
        raise OutputError(msg) from exc
    return summary, paths
