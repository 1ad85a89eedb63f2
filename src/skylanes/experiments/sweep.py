"""The sweep runner: every (point, iteration) is an independent task on Dask.

The client process builds the flight graph once and saves it as ``DIR/graph.npz``; each
worker process loads it once (a per-process cache keyed by path and modification time) and
reuses it for every task it runs. Each finished run is written at once as
``DIR/runs/RUN_ID.parquet`` (written to a temporary name, then renamed), so an interrupted
sweep loses at most the runs in flight; a rerun skips the run ids already on disk. At the
end every run of the definition is gathered into ``DIR/results.parquet`` and
``DIR/results.csv`` (one row per run: identity, all parameters, all metrics).

The cluster: a ``LocalCluster`` of single-threaded worker processes by default, an
existing scheduler by address, or a SLURM cluster started with dask-jobqueue.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import time
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from skylanes._extras import require_extra
from skylanes.errors import OutputError, ParameterError

if TYPE_CHECKING:
    from collections.abc import Callable, Iterator

    import pandas as pd
    from distributed import Client

    from skylanes.airspace import HoverPolicy
    from skylanes.experiments.config import ExperimentConfig, RunSpec
    from skylanes.graph.unit import UnitGraph
    from skylanes.requests import Semantics
    from skylanes.sim.workload import StreamRequest

__all__ = [
    "METRICS",
    "SlurmOptions",
    "SweepReport",
    "execute_run",
    "graph_loads",
    "make_slurm_cluster",
    "open_client",
    "prepare_graph",
    "read_results",
    "run_sweep",
]

logger = logging.getLogger(__name__)

#: Metric columns of the results table (besides identity and parameters).
METRICS: tuple[str, ...] = (
    "requests",
    "admitted",
    "admission_ratio",
    "mean_tour_delay_s",
    "mean_delay_to_client_s",
    "plan_ms_median",
    "plan_ms_mean",
    "plan_ms_p99",
    "plan_seconds_total",
    "wall_seconds",
    "task_seconds",
    "peak_in_flight",
    "violations",
    "violations_with_hover",
    "min_separation_m",
    "kinematics_ok",
    "rejections",
    "cases",
)


# -- the graph, once per worker ----------------------------------------------------------


@functools.lru_cache(maxsize=4)
def _load_graph_cached(path: str, mtime_ns: int) -> UnitGraph:  # noqa: ARG001 (cache key)
    from skylanes.graph import load_graph

    logger.info("worker %d loads the flight graph %s", os.getpid(), path)
    unit = load_graph(path)
    _warm_up(unit)
    return unit


def _warm_up(unit: UnitGraph) -> None:
    """Plan a few requests with each planner once per process.

    Loading the compiled kernels (numba's cache) is then paid here and not inside the first
    run's planning times.
    """
    from skylanes.sim import PlannerOptions, WorkloadConfig, generate_requests, simulate

    stream = generate_requests(
        unit, WorkloadConfig(rate=1.0, duration=3.0, groups=2, group_size=2, leg_limit=20)
    )
    semantics: tuple[Semantics, ...] = ("paper", "skylanes")
    hovers: tuple[HoverPolicy, ...] = ("free", "reserved")
    for planner in ("fast", "baseline"):
        for sem in semantics:
            for hover in hovers:
                options = PlannerOptions(planner=planner, hover=hover, semantics=sem)
                simulate(unit, stream, options)


def worker_graph(path: str) -> UnitGraph:
    """The unit graph saved at ``path``, loaded once per process (and again if it changed)."""
    return _load_graph_cached(path, Path(path).stat().st_mtime_ns)


def graph_loads() -> int:
    """How many times this process has loaded a graph file (for tests and logs)."""
    return _load_graph_cached.cache_info().misses


def prepare_graph(config: ExperimentConfig, out: Path) -> Path:
    """Build the flight graph of ``config`` once into ``out/graph.npz`` (reused if it matches).

    ``out/graph.json`` records the map, crop and ``d`` it was built from; a mismatch
    rebuilds it.
    """
    from skylanes.graph import build_unit_graph, load_graph, load_map, save_graph

    npz, meta = out / "graph.npz", out / "graph.json"
    want = {"map": config.map, "crop": config.crop, "d": config.d}
    if npz.is_file() and meta.is_file():
        try:
            have = json.loads(meta.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            have = None
        if have == want:
            logger.info("reusing the flight graph %s", npz)
            return npz
    t0 = time.perf_counter()
    if config.map.lower().endswith(".npz"):
        unit = load_graph(config.map)
        if abs(unit.d - config.d) > 1e-12:
            msg = f"{config.map} was built with d = {unit.d:g}; the experiment needs {config.d:g}"
            raise ParameterError(msg)
    else:
        unit = build_unit_graph(load_map(config.map, crop_to_bounds=config.crop), d=config.d)
    tmp = out / "graph.tmp.npz"
    save_graph(unit, tmp)
    tmp.replace(npz)
    _write_text(meta, json.dumps(want) + "\n")
    logger.info(
        "built the flight graph of %s (%d vertices) in %.1f s",
        config.map,
        unit.n_vertices,
        time.perf_counter() - t0,
    )
    return npz


# -- one run -----------------------------------------------------------------------------


def _stream(unit: UnitGraph, workload: str, spec: RunSpec) -> list[StreamRequest]:
    p = dict(spec.params)
    if workload == "delivery":
        from skylanes.sim import DeliveryWorkload, generate_deliveries

        return generate_deliveries(
            unit,
            DeliveryWorkload(
                rate=float(p["rate"]),
                duration=float(p["duration"]),
                warehouses=int(p["warehouses"]),
                chargers=int(p["chargers"]),
                battery=int(p["battery"]),
                client_deadline=int(p["client_deadline"]),
                return_deadline=int(p["return_deadline"]),
                charge_time=int(p["charge_time"]),
                seed=spec.seed,
            ),
        )
    from skylanes.sim import WorkloadConfig, generate_requests

    return generate_requests(
        unit,
        WorkloadConfig(
            rate=float(p["rate"]),
            duration=float(p["duration"]),
            groups=int(p["groups"]),
            group_size=int(p["group_size"]),
            leg_limit=int(p["leg_limit"]),
            seed=spec.seed,
        ),
    )


def execute_run(spec: RunSpec, graph_path: str, identity: dict[str, Any]) -> dict[str, Any]:
    """Simulate one run and verify it; returns its row of the results table.

    Runs on a worker. ``identity`` holds the columns shared by every run of the sweep
    (definition name, version, variant, workload, map, crop, d, base seed).
    """
    import numpy as np

    from skylanes.sim import PlannerOptions, simulate
    from skylanes.sim.outputs import verify_result

    t0 = time.perf_counter()
    unit = worker_graph(graph_path)
    p = dict(spec.params)
    stream = _stream(unit, str(identity["workload"]), spec)
    delivery = identity["workload"] == "delivery"
    planner = "baseline" if delivery and p["algorithm"] == "baseline" else str(p["planner"])
    result = simulate(
        unit,
        stream,
        PlannerOptions(
            planner=planner,
            hover=p["hover"],  # type: ignore[arg-type]
            semantics=p["semantics"],  # type: ignore[arg-type]
        ),
    )
    summary = result.summary()
    check = verify_result(unit, result)
    plan_ms = result.records["plan_ms"].to_numpy(dtype=float) if len(result.records) else None
    row: dict[str, Any] = {
        "run_id": spec.run_id,
        **identity,
        "point": spec.point,
        "iteration": spec.iteration,
        "run_seed": spec.seed,
        **p,
        "requests": summary["requests"],
        "admitted": summary["admitted"],
        "admission_ratio": summary["admission_ratio"],
        "mean_tour_delay_s": summary["mean_tour_delay_s"],
        "mean_delay_to_client_s": summary.get("mean_delay_to_client_s"),
        "plan_ms_median": summary["plan_ms_median"],
        "plan_ms_mean": None if plan_ms is None else round(float(np.mean(plan_ms)), 4),
        "plan_ms_p99": summary["plan_ms_p99"],
        "plan_seconds_total": summary["plan_seconds_total"],
        "wall_seconds": summary["wall_seconds"],
        "task_seconds": round(time.perf_counter() - t0, 3),
        "peak_in_flight": summary["peak_in_flight"],
        "violations": check["violations"],
        "violations_with_hover": check["violations_with_hover"],
        "min_separation_m": check["min_separation_m"],
        "kinematics_ok": check["kinematics_ok"],
        "rejections": json.dumps(summary["rejections"], sort_keys=True),
        "cases": json.dumps(summary.get("cases", {}), sort_keys=True),
    }
    return row


# -- files -------------------------------------------------------------------------------


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(path.name + ".tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
    except OSError as exc:
        msg = f"cannot write {path}: {exc.strerror or exc}"
        raise OutputError(msg) from exc


def _frame(rows: list[dict[str, Any]]) -> pd.DataFrame:
    import pandas as pd

    df = pd.DataFrame(rows)
    for col in ("mean_tour_delay_s", "mean_delay_to_client_s", "min_separation_m"):
        if col in df:
            df[col] = df[col].astype(float)
    return df


def _write_run(runs_dir: Path, row: dict[str, Any]) -> None:
    path = runs_dir / f"{row['run_id']}.parquet"
    tmp = runs_dir / f".{row['run_id']}.parquet.tmp"
    try:
        _frame([row]).to_parquet(tmp, index=False)
        tmp.replace(path)
    except OSError as exc:
        msg = f"cannot write {path}: {exc.strerror or exc}"
        raise OutputError(msg) from exc


def read_results(out: str | Path) -> pd.DataFrame:
    """The results table of a sweep directory (``results.parquet``)."""
    import pandas as pd

    path = Path(out) / "results.parquet"
    if not path.is_file():
        msg = f"no results table in {out} (expected {path.name}; run `skylanes experiment` first)"
        raise ParameterError(msg)
    return pd.read_parquet(path)


def _consolidate(out: Path, runs: list[RunSpec]) -> pd.DataFrame:
    import pandas as pd

    frames = [pd.read_parquet(out / "runs" / f"{s.run_id}.parquet") for s in runs]
    df = pd.concat(frames, ignore_index=True) if frames else pd.DataFrame()
    if len(df):
        df = df.sort_values(["point", "iteration"], kind="stable").reset_index(drop=True)
    tmp_pq, tmp_csv = out / ".results.parquet.tmp", out / ".results.csv.tmp"
    try:
        df.to_parquet(tmp_pq, index=False)
        df.to_csv(tmp_csv, index=False)
        tmp_pq.replace(out / "results.parquet")
        tmp_csv.replace(out / "results.csv")
    except OSError as exc:
        msg = f"cannot write the results table into {out}: {exc.strerror or exc}"
        raise OutputError(msg) from exc
    return df


# -- clusters ----------------------------------------------------------------------------


@dataclass(frozen=True)
class SlurmOptions:
    """Resources of each SLURM job that dask-jobqueue submits.

    One job runs ``cores`` single-threaded worker processes.
    """

    cores: int = 1
    memory: str = "4GB"
    walltime: str = "02:00:00"
    queue: str | None = None
    account: str | None = None

    def __post_init__(self) -> None:
        if self.cores < 1:
            msg = f"SLURM cores per job must be at least 1, got {self.cores}"
            raise ParameterError(msg)


def make_slurm_cluster(options: SlurmOptions) -> Any:  # noqa: ANN401 (dask_jobqueue is untyped)
    """A ``dask_jobqueue.SLURMCluster`` for ``options``; no job is submitted until it scales."""
    require_extra("a SLURM cluster", "experiments")
    from dask_jobqueue.slurm import SLURMCluster

    return SLURMCluster(
        cores=options.cores,
        processes=options.cores,
        memory=options.memory,
        walltime=options.walltime,
        queue=options.queue,
        account=options.account,
        job_name="skylanes",
    )


@contextlib.contextmanager
def open_client(
    *,
    workers: int = 2,
    scheduler: str | None = None,
    slurm: SlurmOptions | None = None,
    connect_timeout: float = 20.0,
) -> Iterator[Client]:
    """A Dask client on a cluster, closed (with the cluster it started) on exit.

    A LocalCluster of ``workers`` single-threaded processes by default, an existing
    ``scheduler`` by address (given up after ``connect_timeout`` seconds), or a SLURM
    cluster scaled to ``workers`` worker processes.

    Raises
    ------
    MissingExtraError
        Dask is not installed (``pip install 'skylanes[experiments]'``).
    """
    require_extra("a Dask cluster", "experiments")
    from distributed import Client, LocalCluster

    if workers < 1:
        msg = f"workers must be at least 1, got {workers}"
        raise ParameterError(msg)
    if scheduler is not None and slurm is not None:
        msg = "choose one of a scheduler address and --slurm"
        raise ParameterError(msg)
    if scheduler is not None:
        try:
            client = Client(scheduler, timeout=f"{connect_timeout}s")
        except (OSError, TimeoutError) as exc:
            msg = f"cannot reach the Dask scheduler at {scheduler}: {exc}"
            raise ParameterError(msg) from exc
        with client:
            yield client
        return
    if slurm is not None:
        cluster = make_slurm_cluster(slurm)
        cluster.scale(n=workers)
    else:
        cluster = LocalCluster(
            n_workers=workers,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",
            silence_logs=logging.WARNING,
        )
    with cluster, Client(cluster) as client:
        yield client


# -- the sweep ---------------------------------------------------------------------------


@dataclass(frozen=True)
class SweepReport:
    """What a sweep did: runs planned, skipped (already on disk) and executed, its time."""

    total: int
    skipped: int
    executed: int
    seconds: float
    results: Path
    csv: Path


def run_sweep(
    config: ExperimentConfig,
    out: str | Path,
    client: Client,
    *,
    progress: Callable[[int, int], None] | None = None,
) -> SweepReport:
    """Run every (point, iteration) of ``config`` not yet in ``out/runs/`` on ``client``.

    Parameters
    ----------
    config
        The experiment (one variant).
    out
        Output directory: ``graph.npz``, ``experiment.json``, ``runs/``, ``results.parquet``,
        ``results.csv``.
    client
        A connected Dask client.
    progress
        Called as ``progress(done, to_do)`` after each run finishes.
    """
    from distributed import as_completed

    t0 = time.perf_counter()
    out = Path(out)
    runs_dir = out / "runs"
    try:
        runs_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        msg = f"cannot create output directory {out}: {exc.strerror or exc}"
        raise OutputError(msg) from exc
    _write_text(out / "experiment.json", json.dumps(config.to_dict(), indent=2) + "\n")
    plan = config.runs()
    done = {p.stem for p in runs_dir.glob("*.parquet")}
    todo = [s for s in plan if s.run_id not in done]
    logger.info(
        "%s (%s): %d runs, %d already done, %d to run",
        config.name,
        config.variant,
        len(plan),
        len(plan) - len(todo),
        len(todo),
    )
    if todo:
        graph = str(prepare_graph(config, out).resolve())
        identity = {
            "config": config.name,
            "config_version": config.version,
            "variant": config.variant,
            "workload": config.workload,
            "map": config.map,
            "crop": config.crop,
            "d": config.d,
            "base_seed": config.seed,
        }
        # keys unique per sweep: a rerun on the same scheduler must not meet the keys of
        # an interrupted one that the scheduler may still be forgetting
        token = uuid.uuid4().hex[:8]
        futures = [
            client.submit(execute_run, s, graph, identity, key=f"run-{s.run_id}-{token}")
            for s in todo
        ]
        try:
            for n, fut in enumerate(as_completed(futures), start=1):
                _write_run(runs_dir, fut.result())
                if progress is not None:
                    progress(n, len(todo))
        finally:
            client.cancel([f for f in futures if not f.done()])
    results = _consolidate(out, plan)
    logger.info("wrote %d rows to %s", len(results), out / "results.parquet")
    return SweepReport(
        total=len(plan),
        skipped=len(plan) - len(todo),
        executed=len(todo),
        seconds=time.perf_counter() - t0,
        results=out / "results.parquet",
        csv=out / "results.csv",
    )
