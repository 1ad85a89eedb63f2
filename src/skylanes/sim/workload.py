"""Request streams of the paper's Section V (docs/model.md section 8), seeded and replayable.

Requests arrive as a Poisson process of rate ``lambda`` during the simulated time. Each
has ``k`` groups of ``p`` random unit vertices, drawn so that a feasible path exists in the
idle graph within the route limit: one *anchor* chain ``v_0, ..., v_{k-1}`` is drawn with
every ``v_{i+1}`` at most ``leg_limit`` steps (unit edges) from ``v_i`` (breadth-first
search on the unit graph), and the other ``p - 1`` vertices of each group are uniform over
the graph. The request carries the paper's constraints: ``MaxFlight(i, i+1, leg_limit)``
for every leg and ``MaxFlight(0, k-1, leg_limit * (k-1))`` for the route.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from skylanes._numba import jit
from skylanes.delivery import DeliveryRequest, place_chargers, sample_warehouses
from skylanes.errors import InputError, NotFoundError, ParameterError
from skylanes.graph.hops import hop_ball
from skylanes.requests import Constraint, Deadline, Dwell, GroupRequest, MaxFlight

if TYPE_CHECKING:
    from collections.abc import Sequence

    from skylanes.graph.unit import UnitGraph

__all__ = [
    "DeliveryWorkload",
    "StreamRequest",
    "WorkloadConfig",
    "generate_deliveries",
    "generate_requests",
    "read_requests",
    "write_requests",
]

IntArray = npt.NDArray[np.int64]


def _check_stream(rate: float, duration: float) -> None:
    """A Poisson stream needs a positive finite rate and duration."""
    if not (math.isfinite(rate) and rate > 0):
        msg = f"rate must be a positive number of requests per second, got {rate}"
        raise ParameterError(msg)
    if not (math.isfinite(duration) and duration > 0):
        msg = f"duration must be a positive number of seconds, got {duration}"
        raise ParameterError(msg)


@dataclass(frozen=True)
class WorkloadConfig:
    """Parameters of a group-request workload (paper Tables 4-5).

    ``rate`` in requests per second, ``duration`` in seconds of simulated time, ``groups``
    (``k``) and ``group_size`` (``p``), ``leg_limit`` in steps (200 in Table 4).
    """

    rate: float = 1.0
    duration: float = 600.0
    groups: int = 3
    group_size: int = 2
    leg_limit: int = 200
    seed: int = 0

    def __post_init__(self) -> None:
        _check_stream(self.rate, self.duration)
        if self.groups < 2:
            msg = f"a request needs at least 2 groups, got {self.groups}"
            raise ParameterError(msg)
        if self.group_size < 1:
            msg = f"group size must be at least 1, got {self.group_size}"
            raise ParameterError(msg)
        if self.leg_limit < 1:
            msg = f"leg limit must be at least 1 step, got {self.leg_limit}"
            raise ParameterError(msg)


@dataclass(frozen=True)
class StreamRequest:
    """A request of a stream: when it arrives (seconds) and what it asks for."""

    request_id: int
    arrival_s: float
    request: GroupRequest | DeliveryRequest


def paper_constraints(k: int, leg_limit: int) -> tuple[Constraint, ...]:
    """``MaxFlight`` per leg and for the whole route (Table 4)."""
    legs: list[Constraint] = [MaxFlight(i, i + 1, leg_limit) for i in range(k - 1)]
    if k > 2:
        legs.append(MaxFlight(0, k - 1, leg_limit * (k - 1)))
    return tuple(legs)


def generate_requests(unit: UnitGraph, config: WorkloadConfig) -> list[StreamRequest]:
    """A seeded Poisson stream of group requests on ``unit``.

    Examples
    --------
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> unit = build_unit_graph(load_map("grid:5x5:30"), d=10)
    >>> reqs = generate_requests(unit, WorkloadConfig(rate=0.5, duration=60, seed=1))
    >>> reqs == generate_requests(unit, WorkloadConfig(rate=0.5, duration=60, seed=1))
    True
    """
    if unit.n_vertices < 2:
        msg = "the unit graph needs at least two vertices for a workload"
        raise ParameterError(msg)
    if config.group_size > unit.n_vertices:
        msg = (
            f"group size {config.group_size} is larger than the map "
            f"({unit.n_vertices} unit vertices)"
        )
        raise ParameterError(msg)
    from skylanes.planners.fast import hop_table_of

    hops = hop_table_of(unit)
    rng = np.random.default_rng(config.seed)
    out: list[StreamRequest] = []
    t = 0.0
    k, p = config.groups, config.group_size
    constraints = paper_constraints(k, config.leg_limit)
    ball_sizes: dict[int, int] = {}
    while True:
        t += float(rng.exponential(1.0 / config.rate))
        if t >= config.duration:
            break
        anchor = [int(rng.integers(unit.n_vertices))]
        for _ in range(k - 1):
            v = anchor[-1]
            if hops is None:
                ball = _ball(unit, hops, v, config.leg_limit)
                anchor.append(int(ball[rng.integers(ball.shape[0])]) if ball.size else v)
                continue
            # the same draw as from _ball's array, without making it: its size (kept per
            # vertex), then its j-th vertex
            size = ball_sizes.get(v)
            if size is None:
                size = ball_sizes[v] = int(_ball_size(hops[v], config.leg_limit))
            j = int(rng.integers(size)) if size else 0
            anchor.append(int(_ball_at(hops[v], config.leg_limit, j)) if size else v)
        groups = []
        for i in range(k):
            others = rng.choice(unit.n_vertices - 1, size=p - 1, replace=False)
            others[others >= anchor[i]] += 1  # any vertex but the anchor
            groups.append((anchor[i], *(int(v) for v in others)))
        rid = len(out)
        req = GroupRequest(tuple(groups), math.ceil(t), constraints, f"r{rid}")
        out.append(StreamRequest(rid, t, req))
    return out


@jit
def _ball_size(row: npt.NDArray[np.uint16], limit: int) -> int:  # pragma: no cover - compiled
    """How many vertices are within ``1 .. limit`` hops (one row of the hop table)."""
    count = 0
    for v in range(row.shape[0]):
        if 0 < row[v] <= limit:
            count += 1
    return count


@jit
def _ball_at(row: npt.NDArray[np.uint16], limit: int, j: int) -> int:  # pragma: no cover
    """The ``j``-th vertex (in increasing id) within ``1 .. limit`` hops: ``_ball(...)[j]``."""
    for v in range(row.shape[0]):
        if 0 < row[v] <= limit:
            if j == 0:
                return v
            j -= 1
    return -1


def _ball(unit: UnitGraph, hops: npt.NDArray[np.uint16] | None, v: int, limit: int) -> IntArray:
    """Vertices within ``1 .. limit`` unit edges of ``v``, in increasing id."""
    if hops is None:
        return hop_ball(unit.out_ptr, unit.out_edge, unit.edge_dst, v, limit)
    row = hops[v]
    return np.flatnonzero((row > 0) & (row <= limit)).astype(np.int64)


# -- saving and replaying ----------------------------------------------------------------
def _constraint_to_json(c: Constraint) -> dict[str, Any]:
    if isinstance(c, MaxFlight):
        return {"type": "max_flight", "start": c.start, "end": c.end, "steps": c.steps}
    if isinstance(c, Deadline):
        return {"type": "deadline", "group": c.group, "step": c.step}
    return {"type": "dwell", "group": c.group, "steps": c.steps, "ground": c.ground}


def _constraint_from_json(d: dict[str, Any]) -> Constraint:
    kind = d.get("type")
    if kind == "max_flight":
        return MaxFlight(int(d["start"]), int(d["end"]), int(d["steps"]))
    if kind == "deadline":
        return Deadline(int(d["group"]), int(d["step"]))
    if kind == "dwell":
        return Dwell(int(d["group"]), int(d["steps"]), bool(d.get("ground", True)))
    msg = f"unknown constraint type {kind!r}"
    raise InputError(msg)


def _row(r: StreamRequest) -> dict[str, Any]:
    q = r.request
    if not isinstance(q, GroupRequest):
        return {
            "request_id": r.request_id,
            "arrival_s": r.arrival_s,
            "earliest_departure": q.earliest_departure,
            "operation_id": q.operation_id,
            "groups": json.dumps(
                {
                    "kind": "delivery",
                    "client": q.client,
                    "start_warehouses": list(q.start_warehouses),
                    "final_warehouses": list(q.final_warehouses),
                    "chargers": list(q.chargers),
                    "max_time_client": q.max_time_client,
                    "max_time_wf": q.max_time_wf,
                    "battery": q.battery,
                    "charge_time": q.charge_time,
                    "require_subset": q.require_subset,
                }
            ),
            "constraints": "[]",
            "horizon": -1,
        }
    return {
        "request_id": r.request_id,
        "arrival_s": r.arrival_s,
        "earliest_departure": q.earliest_departure,
        "operation_id": q.operation_id,
        "groups": json.dumps([list(g) for g in q.groups]),
        "constraints": json.dumps([_constraint_to_json(c) for c in q.constraints]),
        "horizon": -1 if q.horizon is None else q.horizon,
    }


def write_requests(requests: Sequence[StreamRequest], path: str | Path) -> Path:
    """Save a stream as Parquet (``.parquet``) or JSON lines (``.jsonl``)."""
    import pandas as pd

    path = Path(path)
    rows = [_row(r) for r in requests]
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".parquet":
        pd.DataFrame(rows, columns=list(_row_columns())).to_parquet(path, index=False)
    elif path.suffix == ".jsonl":
        with path.open("w", encoding="utf-8") as fh:
            for row in rows:
                fh.write(json.dumps(row) + "\n")
    else:
        msg = f"request stream file must end in .parquet or .jsonl, got {path.name!r}"
        raise InputError(msg)
    return path


def _row_columns() -> tuple[str, ...]:
    return (
        "request_id",
        "arrival_s",
        "earliest_departure",
        "operation_id",
        "groups",
        "constraints",
        "horizon",
    )


def read_requests(path: str | Path) -> list[StreamRequest]:
    """Read a stream written by :func:`write_requests`."""
    import pandas as pd

    path = Path(path)
    if not path.is_file():
        msg = f"request stream {path} not found"
        raise NotFoundError(msg)
    try:
        if path.suffix == ".parquet":
            rows = pd.read_parquet(path).to_dict("records")
        elif path.suffix == ".jsonl":
            with path.open(encoding="utf-8") as fh:
                rows = [json.loads(line) for line in fh if line.strip()]
        else:
            msg = f"request stream file must end in .parquet or .jsonl, got {path.name!r}"
            raise InputError(msg)
        out: list[StreamRequest] = []
        for row in rows:
            horizon = int(row["horizon"])
            spec = json.loads(row["groups"])
            if isinstance(spec, dict):  # a delivery
                delivery = DeliveryRequest(
                    int(spec["client"]),
                    tuple(spec["start_warehouses"]),
                    tuple(spec["final_warehouses"]),
                    tuple(spec["chargers"]),
                    int(row["earliest_departure"]),
                    int(spec["max_time_client"]),
                    int(spec["max_time_wf"]),
                    int(spec["battery"]),
                    int(spec["charge_time"]),
                    str(row["operation_id"]),
                    bool(spec.get("require_subset", True)),
                )
                out.append(
                    StreamRequest(int(row["request_id"]), float(row["arrival_s"]), delivery)
                )
                continue
            req = GroupRequest(
                tuple(tuple(int(v) for v in g) for g in json.loads(row["groups"])),
                int(row["earliest_departure"]),
                tuple(_constraint_from_json(c) for c in json.loads(row["constraints"])),
                str(row["operation_id"]),
                None if horizon < 0 else horizon,
            )
            out.append(StreamRequest(int(row["request_id"]), float(row["arrival_s"]), req))
    except (KeyError, ValueError, TypeError, OSError) as exc:
        msg = f"{path} is not a skylanes request stream: {exc}"
        raise InputError(msg) from exc
    return sorted(out, key=lambda r: (r.arrival_s, r.request_id))


@dataclass(frozen=True)
class DeliveryWorkload:
    """A delivery workload (paper Table 6): Poisson requests to random clients.

    ``warehouses`` start/final warehouses shared by every request (``W_s = W_f``), ``chargers``
    placed by k-means; deadlines and battery in steps.
    """

    rate: float = 1.0
    duration: float = 600.0
    warehouses: int = 1
    chargers: int = 0
    battery: int = 250
    client_deadline: int = 250
    return_deadline: int = 1000
    charge_time: int = 10
    seed: int = 0

    def __post_init__(self) -> None:
        _check_stream(self.rate, self.duration)
        if self.battery <= 0 or self.client_deadline <= 0 or self.return_deadline <= 0:
            msg = "battery and deadlines must be positive numbers of steps"
            raise ParameterError(msg)
        if self.charge_time < 0:
            msg = f"charge time must be >= 0, got {self.charge_time}"
            raise ParameterError(msg)


def generate_deliveries(unit: UnitGraph, config: DeliveryWorkload) -> list[StreamRequest]:
    """A seeded stream of deliveries; warehouses and chargers are drawn once for the run."""
    houses = sample_warehouses(unit, config.warehouses, seed=config.seed)
    chargers = place_chargers(unit, config.chargers, seed=config.seed)
    rng = np.random.default_rng(config.seed + 1)
    out: list[StreamRequest] = []
    t = 0.0
    while True:
        t += float(rng.exponential(1.0 / config.rate))
        if t >= config.duration:
            break
        client = int(rng.integers(unit.n_vertices))
        rid = len(out)
        req = DeliveryRequest(
            client,
            houses,
            houses,
            chargers,
            math.ceil(t),
            config.client_deadline,
            config.return_deadline,
            config.battery,
            config.charge_time,
            f"r{rid}",
        )
        out.append(StreamRequest(rid, t, req))
    return out
