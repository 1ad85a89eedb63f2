"""Energy-constrained package delivery (UAS-ECDS, paper Section IV-D, docs/model.md section 7).

A :class:`DeliveryRequest` ``(client, W_s, W_f, C, t_s, maxTimeClient, maxTimeWf)`` with a
battery of ``H`` steps and a charge time. The operator tries the paper's four waypoint-group
requests in order and keeps the first one the USS approves:

1. ``W_s -> client -> W_f`` (only when the idle-graph distance allows it),
2. ``W_s -> client -> C -> W_f``,
3. ``W_s -> C -> client -> W_f``,
4. ``W_s -> C -> client -> C -> W_f``,

each with exactly the paper's time constraints: ``Time(WG_a, WG_b) <= T`` becomes
``MaxFlight(a, b, T)`` (battery ``H`` between charges, ``maxTimeClient`` from the start
to the client, ``maxTimeWf`` from the start to the final warehouse) and charging is a
ground :class:`~skylanes.requests.Dwell` of ``charge_time`` steps at the charger.

Chargers are the unit vertices nearest to the k-means centres of all unit vertex
positions (:func:`place_chargers`); warehouses are sampled uniformly (:func:`sample_warehouses`).
Streams of deliveries for the simulator (paper Table 6) are drawn by
:func:`skylanes.sim.generate_deliveries`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, TypeVar

import numpy as np

from skylanes.errors import InvalidRequestError, ParameterError
from skylanes.graph.hops import hop_distances
from skylanes.plans import Plan, Rejection, RejectionReason
from skylanes.requests import Constraint, Dwell, GroupRequest, MaxFlight

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    from skylanes.airspace import Airspace
    from skylanes.graph.unit import UnitGraph

__all__ = [
    "DeliveryRequest",
    "DeliveryResult",
    "delivery_cases",
    "place_chargers",
    "plan_delivery",
    "sample_warehouses",
]


AirspaceT = TypeVar("AirspaceT", bound="Airspace")
"""The airspace a delivery is planned on and its planner takes (plain or compiled)."""


@dataclass(frozen=True)
class DeliveryRequest:
    """``(client, W_s, W_f, C, t_s, maxTimeClient, maxTimeWf)``, battery and charge time.

    ``max_time_client`` and ``max_time_wf`` are durations in steps from the start, as the
    paper's ``Time(WG_0, WG_client) <= maxTimeClient``. ``battery`` is ``H`` steps of flight
    between charges; ``charge_time`` the ground dwell at a charger.
    """

    client: int
    start_warehouses: tuple[int, ...]
    final_warehouses: tuple[int, ...]
    chargers: tuple[int, ...]
    earliest_departure: int
    max_time_client: int
    max_time_wf: int
    battery: int
    charge_time: int = 0
    operation_id: str = "delivery"
    require_subset: bool = True

    def __post_init__(self) -> None:
        for name in ("start_warehouses", "final_warehouses", "chargers"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))
        if not self.start_warehouses:
            msg = "a delivery needs at least one start warehouse"
            raise InvalidRequestError(msg)
        if not self.final_warehouses:
            msg = "a delivery needs at least one final warehouse"
            raise InvalidRequestError(msg)
        if self.require_subset and not set(self.start_warehouses) <= set(self.final_warehouses):
            msg = "the start warehouses must be final warehouses too (W_s subset of W_f)"
            raise InvalidRequestError(msg)
        if self.max_time_client <= 0 or self.max_time_wf <= 0:
            msg = "the client and return deadlines must come after the start (positive steps)"
            raise InvalidRequestError(msg)
        if self.battery <= 0:
            msg = f"battery must be a positive number of steps, got {self.battery}"
            raise InvalidRequestError(msg)
        if self.charge_time < 0:
            msg = f"charge time must be >= 0, got {self.charge_time}"
            raise InvalidRequestError(msg)

    def check_vertices(self, unit: UnitGraph) -> None:
        """Raise :class:`InvalidRequestError` for vertices not in ``unit``."""
        n = unit.n_vertices
        if not 0 <= self.client < n:
            msg = f"client {self.client} is not a unit vertex (the graph has {n})"
            raise InvalidRequestError(msg)
        for name in ("start_warehouses", "final_warehouses", "chargers"):
            bad = [v for v in getattr(self, name) if not 0 <= v < n]
            if bad:
                msg = f"{name.replace('_', ' ')} {bad} are not unit vertices"
                raise InvalidRequestError(msg)


@dataclass(frozen=True)
class DeliveryResult:
    """The answer of the first approved case (``case`` 1-4), or the last rejection."""

    case: int | None
    answer: Plan | Rejection
    tried: tuple[int, ...]

    @property
    def approved(self) -> bool:
        """Whether a case was approved."""
        return self.answer.approved


def _idle_round_trip(unit: UnitGraph, request: DeliveryRequest) -> int | None:
    """Fewest idle-graph steps ``w -> client -> wf`` (``None`` when beyond the battery)."""
    dist = hop_distances(
        unit.out_ptr, unit.out_edge, unit.edge_dst, request.client, request.battery
    )
    starts = [int(dist[w]) for w in request.start_warehouses if dist[w] >= 0]
    finals = [int(dist[w]) for w in request.final_warehouses if dist[w] >= 0]
    if not starts or not finals:
        return None
    return min(starts) + min(finals)


def delivery_cases(request: DeliveryRequest) -> list[tuple[int, GroupRequest]]:
    """The paper's four waypoint-group requests, in order (cases 2-4 need chargers)."""
    ws, wf, c = request.start_warehouses, request.final_warehouses, request.chargers
    cl = (request.client,)
    h, mtc, mtw = request.battery, request.max_time_client, request.max_time_wf
    charge = request.charge_time
    t_s, op = request.earliest_departure, request.operation_id

    def make(groups: Sequence[tuple[int, ...]], cons: list[Constraint]) -> GroupRequest:
        return GroupRequest(tuple(groups), t_s, tuple(cons), op, None)

    def charging(*groups: int) -> list[Constraint]:
        return [Dwell(g, charge, ground=True) for g in groups] if charge else []

    out = [
        (1, make([ws, cl, wf], [MaxFlight(0, 2, h), MaxFlight(0, 1, mtc), MaxFlight(0, 2, mtw)]))
    ]
    if c:
        case2 = [
            MaxFlight(0, 2, h),
            MaxFlight(2, 3, h),
            MaxFlight(0, 1, mtc),
            MaxFlight(0, 3, mtw),
        ]
        case3 = [
            MaxFlight(0, 1, h),
            MaxFlight(1, 3, h),
            MaxFlight(0, 2, mtc),
            MaxFlight(0, 3, mtw),
        ]
        case4 = [
            MaxFlight(0, 1, h),
            MaxFlight(1, 3, h),
            MaxFlight(3, 4, h),
            MaxFlight(0, 2, mtc),
            MaxFlight(0, 4, mtw),
        ]
        out.append((2, make([ws, cl, c, wf], case2 + charging(2))))
        out.append((3, make([ws, c, cl, wf], case3 + charging(1))))
        out.append((4, make([ws, c, cl, c, wf], case4 + charging(1, 3))))
    return out


def plan_delivery(
    airspace: AirspaceT,
    request: DeliveryRequest,
    planner: Callable[[AirspaceT, GroupRequest], Plan | Rejection],
    *,
    allocate: bool = False,
) -> DeliveryResult:
    """Try the four cases in the paper's order with ``planner``; keep the first approved.

    Case 1 is tried only when the idle-graph distance ``w -> client -> wf`` is within the
    battery, as the paper says. When every case is rejected, the answer is the rejection
    of the first case refused with reason ``zone`` (the zones alone keep it out: the case
    the delivery would take with them lifted, for a planner that explains its rejections
    so), else that of the last case tried.

    Parameters
    ----------
    airspace
        The airspace; read only, unless ``allocate``.
    request
        The delivery.
    planner
        Plans one case without allocating it, as every planner of
        :mod:`skylanes.planners` does by default (for example
        ``lambda a, r: fast_plan(a, r, semantics="skylanes")``).
    allocate
        Also allocate the approved case in the airspace. By default the airspace is not
        changed.

    Returns
    -------
    DeliveryResult

    Raises
    ------
    InvalidRequestError
        Vertices that are not in the airspace's unit graph, or what ``planner`` raises.
    """
    request.check_vertices(airspace.unit)
    tried: list[int] = []
    last: Plan | Rejection | None = None
    by_zone: Rejection | None = None  # the first case the zones alone keep out
    for case, group_request in delivery_cases(request):
        if case == 1:
            idle = _idle_round_trip(airspace.unit, request)
            if idle is None or idle > request.battery:
                continue
        tried.append(case)
        last = planner(airspace, group_request)
        if isinstance(last, Plan):
            if allocate:
                airspace.allocate(last.operation_id, last.trajectory)
            return DeliveryResult(case, last, tuple(tried))
        if by_zone is None and last.reason is RejectionReason.ZONE:
            by_zone = last
    if by_zone is not None:
        return DeliveryResult(None, by_zone, tuple(tried))
    if last is None:
        last = Rejection(
            request.operation_id,
            RejectionReason.CONSTRAINT,
            "no case applies: the client is beyond the battery and there are no chargers",
        )
    return DeliveryResult(None, last, tuple(tried))


def place_chargers(unit: UnitGraph, n: int, *, seed: int = 0) -> tuple[int, ...]:
    """``n`` charger vertices: nearest unit vertices to the k-means centres of all vertices."""
    if n < 0:
        msg = f"number of chargers must be >= 0, got {n}"
        raise ParameterError(msg)
    if n == 0:
        return ()
    if n > unit.n_vertices:
        msg = f"cannot place {n} chargers on {unit.n_vertices} vertices"
        raise ParameterError(msg)
    from scipy.cluster.vq import kmeans2
    from scipy.spatial import cKDTree

    pts = unit.xyz[:, :2]
    centres, _ = kmeans2(pts, n, minit="++", seed=np.random.default_rng(seed))
    _, idx = cKDTree(pts).query(centres)
    return tuple(int(v) for v in dict.fromkeys(np.atleast_1d(idx).tolist()))


def sample_warehouses(unit: UnitGraph, n: int, *, seed: int = 0) -> tuple[int, ...]:
    """``n`` distinct random unit vertices as warehouses (Table 6's ``Nw``), seeded."""
    if not 1 <= n <= unit.n_vertices:
        msg = f"number of warehouses must be in [1, {unit.n_vertices}], got {n}"
        raise ParameterError(msg)
    rng = np.random.default_rng(seed)
    return tuple(int(v) for v in rng.choice(unit.n_vertices, n, replace=False))
