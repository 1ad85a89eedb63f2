"""The ``fast`` planner: a compiled, layered earliest-arrival / safe-interval search.

One label-setting search over all waypoint-group layers at once (numba, over the graph's
CSR arrays and the airspace's compiled block store), in time order:

* **hover ``free``**: a time-dependent earliest-arrival search. A label at vertex ``v`` at
  time ``t`` can wait for free, so for every out-edge only the first step ``>= t`` at which
  the edge is available matters (the FIFO property).
* **hover ``reserved``**: a safe-interval search (SIPP). Waiting at ``v`` needs the hover
  point ``h(v)``, so a label can only wait until the next step ``h(v)`` is blocked, and an
  edge is tried at the first available departure whose arrival falls in each hover
  interval of the next vertex.
* **groups**: a label standing on a vertex of the next group *claims* it (checking the
  constraints that end there), dwells as the request says, and seeds the next layer there
  at its own time: every vertex of group ``i`` seeds leg ``i + 1`` at its own earliest time.
  The first claim of the last group taken from the time-ordered queue is the answer.
* **``max_flight``**: every label carries, for each open constraint, the step its clock
  started. With greedy clocks a later label at a vertex, layer and hover interval is
  dropped (as the paper does, ties kept); with Pareto labels it is kept unless an earlier
  one has every clock started at least as late, and every later claim or take-off that
  starts a clock gets a label, which makes the search exact with these constraints too.
  By default (``clocks="certified"``) the greedy answer is proven exact or the search is
  made again with Pareto labels.

Semantics: ``paper`` (take-off at ``t_s``; ``max_flight`` between arrivals) and
``skylanes`` (take-off may wait on the ground at the start; ``max_flight`` counts from the
departure of its origin group, arrival plus dwell). Under ``skylanes`` a label still on the
ground at the start takes off by a move or by claiming the next group at its own vertex,
either at any later step (one label per hover interval it lands in), and no later than a
deadline on group 0 allows (a later departure takes off then and hovers). See
``docs/fast-planner.md`` for why the search is exact, where it is not, and its cost.

Ties are broken deterministically: labels of one queue key (arrival plus bound) are taken
last in, first out, so a label made on the key of the one just taken is taken next (a
depth-first tie-break, toward the goal); labels are made from the start vertices in the
order of the request and along edges in increasing edge id.
"""

from __future__ import annotations

import threading
import weakref
from typing import TYPE_CHECKING, Literal, NamedTuple, get_args

import numpy as np

from skylanes.airspace import CompiledAirspace
from skylanes.airspace._blockstore import BIG, STEP_LIMIT
from skylanes.airspace.compiled import ZoneFreeLists
from skylanes.errors import InvalidRequestError, WorkBudgetError
from skylanes.graph.hops import HopRows
from skylanes.planners import _fast_kernel as fk
from skylanes.planners._zones import closed_group, zone_cause
from skylanes.plans import Plan, Rejection, RejectionReason, Visit
from skylanes.requests import Dwell
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

    from skylanes.graph.unit import UnitGraph
    from skylanes.requests import GroupRequest, Semantics

__all__ = ["CLOCKS", "DEFAULT_HORIZON", "MAX_LABELS", "Clocks", "WorkBudget", "fast_plan"]

Clocks = Literal["greedy", "certified", "pareto"]
"""How :func:`fast_plan` treats the ``max_flight`` clocks (its ``clocks`` parameter)."""
CLOCKS: tuple[Clocks, ...] = get_args(Clocks)

DEFAULT_HORIZON = 2000
"""Search horizon in steps from ``t_s`` when the request has none."""
MAX_LABELS = 5_000_000
"""Safety cap on the labels of one search."""

_LOCAL = threading.local()

_NO_ZONE_FREE = ZoneFreeLists(
    np.empty(0, dtype=np.int64),
    np.empty(0, dtype=np.int64),
    np.empty(0, dtype=np.int64),
    np.empty(0, dtype=np.int32),
    np.empty(0, dtype=np.int32),
)
"""The ``Air`` fields of a search that reads the zones as the airspace holds them."""


HOP_TABLE_MAX_VERTICES = 12_000
"""Graphs up to this many unit vertices get an all-pairs hop table (at most 288 MB)."""

_HOPS: weakref.WeakKeyDictionary[UnitGraph, HopRows] = weakref.WeakKeyDictionary()
_HOPS_LOCK = threading.Lock()


def _hop_rows(unit: UnitGraph) -> HopRows | None:
    """The hop table of ``unit``, rows made as asked; ``None`` for big graphs."""
    if unit.n_vertices > HOP_TABLE_MAX_VERTICES:
        return None
    rows = _HOPS.get(unit)
    if rows is None:
        with _HOPS_LOCK:
            rows = _HOPS.get(unit)
            if rows is None:
                rows = _HOPS[unit] = HopRows(unit.out_ptr, unit.out_edge, unit.edge_dst)
    return rows


def hop_table_of(unit: UnitGraph) -> np.ndarray | None:
    """The all-pairs hop table of ``unit``, whole; ``None`` for big graphs.

    The planner itself reads only the rows of the vertices of a request's groups, made
    the first time a request asks for them (:class:`~skylanes.graph.hops.HopRows`):
    with them the per-request lower bounds are a few table rows instead of breadth-first
    searches (the same values; the tests check both against each other). This makes
    every row at once (about a second for a city district, 8,600 vertices), for callers
    that read any row (the workload generator).
    """
    rows = _hop_rows(unit)
    return None if rows is None else rows.full()


TABLE_ROWS_MAX = 256
"""Vertices in a request's groups (but the first) up to which its bounds read table rows.

Beyond, a multi-source breadth-first search per group makes the same bounds for a cost
that does not grow with the group (a table reads every vertex's distance to each member:
a way out of a zone, to every vertex outside it, would read thousands of rows).
"""


def _tabled(unit: UnitGraph, enc: fk.Request) -> np.ndarray | None:
    """The hop table with the rows a request's bounds read (its groups but the first).

    ``None`` for big graphs, and for requests whose groups hold more than
    :data:`TABLE_ROWS_MAX` vertices (searched breadth-first instead).
    """
    rows = _hop_rows(unit)
    asked = enc.group_v[enc.group_ptr[1] :]
    if rows is None or asked.shape[0] > TABLE_ROWS_MAX:
        return None
    return rows.with_rows(asked)


def _scratch(unit: UnitGraph, k: int) -> np.ndarray:
    """The search's ``(k * V,)`` scratch of -1, one per thread (searches may run at once)."""
    need = k * unit.n_vertices
    cache = getattr(_LOCAL, "scratch", None)
    if cache is None:
        cache = _LOCAL.scratch = weakref.WeakKeyDictionary()
    arr = cache.get(unit)
    if arr is None or arr.shape[0] < need:
        arr = np.full(need, -1, dtype=np.int64)
        cache[unit] = arr
    return arr


LABELS_KEPT = 1 << 20
"""Cells (int64) of the label table a thread keeps between searches (8 MiB).

A search starts in it, as many rows as fit its width; one that needs more grows a table
of its own (doubling), which is given back when the search ends.
"""


def _labels(width: int, rows: int) -> np.ndarray:
    """The thread's kept label table as at most ``rows`` rows of ``width`` columns."""
    flat = getattr(_LOCAL, "labels", None)
    if flat is None:
        flat = _LOCAL.labels = np.empty(LABELS_KEPT, dtype=np.int64)
    rows = max(1, min(rows, flat.shape[0] // width))
    return flat[: rows * width].reshape(rows, width)


class WorkBudget:
    """What one request may spend on its searches: labels in all, and memory in each.

    One budget is shared by every search made for one request (a greedy search and its
    exact repetition, a draft and a plan made again, the legs of a delivery): each search
    may make at most the labels left, and holds at most ``memory`` bytes at once (its
    label table, doubling included, its queue, bounds and scratch). A search that cannot
    fit raises :class:`~skylanes.errors.WorkBudgetError` before it starts; one that spends
    what is left without an answer raises it when it stops.

    Parameters
    ----------
    labels
        Labels all the searches together may make.
    memory
        Bytes one search may hold.

    Examples
    --------
    >>> budget = WorkBudget(labels=100_000, memory=64 << 20)
    >>> budget.labels_left, budget.spent
    (100000, 0)
    """

    __slots__ = ("labels", "labels_left", "memory")

    def __init__(self, labels: int, memory: int) -> None:
        if labels < 1 or memory < 1:
            msg = f"a work budget needs labels >= 1 and memory >= 1, got {labels}, {memory}"
            raise InvalidRequestError(msg)
        self.labels = labels
        self.memory = memory
        self.labels_left = labels

    @property
    def spent(self) -> int:
        """Labels made so far."""
        return self.labels - self.labels_left

    def __repr__(self) -> str:
        return f"WorkBudget(labels={self.labels}, memory={self.memory}, spent={self.spent})"


def _table_rows(row_bytes: int, room: int) -> tuple[int, int]:
    """``(first rows, last rows)`` of a label table that doubles within ``room`` bytes.

    The table starts in the thread's kept one (``first`` rows, held throughout) and, when
    full, is copied into one twice as long (both alive during the copy): the last size
    ``R`` may be reached while ``first + R + R / 2`` rows are held.
    """
    first = max(1, min(LABELS_KEPT // (row_bytes // 8), room // row_bytes))
    last = first
    while (first + 3 * last) * row_bytes <= room:  # (doubling once more: first + 2L + L)
        last *= 2
    return first, last


def _label_cap(
    unit: UnitGraph, enc: fk.Request, span: int, width: int, budget: WorkBudget
) -> tuple[int, int]:
    """``(max labels, first rows)`` of one search within ``budget``; refuses what cannot fit.

    Raises
    ------
    WorkBudgetError
        The memory the search holds before its first label (queue, bounds, scratch), or
        the labels it needs at the least (a seed per start vertex, a claim per group),
        do not fit what is left of the budget.
    """
    k = len(enc.group_ptr) - 1
    fixed = 8 * (3 * k * unit.n_vertices + span + 2)  # bounds (2), scratch, queue
    row_bytes = 8 * width
    # a search may make a few labels past its cap (a move along each out-edge of the
    # label it expands, a take-off at a deadline, one claim) before it stops
    slack = (int(np.diff(unit.out_ptr).max()) if unit.n_vertices else 0) + 3
    need = int(enc.group_ptr[1]) + k - 1
    if fixed + (need + slack) * row_bytes > budget.memory:
        msg = (
            f"the request needs {(fixed + (need + slack) * row_bytes) / 2**20:.1f} MiB "
            f"before its search can start ({k} groups over {unit.n_vertices} vertices, "
            f"{span} steps, {row_bytes} bytes per label), over the "
            f"{budget.memory / 2**20:.1f} MiB one search may hold here"
        )
        raise WorkBudgetError(msg)
    first, last = _table_rows(row_bytes, budget.memory - fixed)
    cap = min(budget.labels_left, last - slack)
    if cap < need:
        msg = (
            f"the request's searches spent its work budget of {budget.labels} labels "
            f"({budget.labels_left} left, at least {need} needed)"
            if budget.spent
            else f"the request needs at least {need} labels (a seed per start vertex, a "
            f"claim per group), over its work budget of {budget.labels} labels"
        )
        raise WorkBudgetError(msg)
    return cap, first


def _encode(request: GroupRequest) -> fk.Request:
    """The request as the arrays the kernels read."""
    k = request.n_groups
    ptr = np.zeros(k + 1, dtype=np.int64)
    flat: list[int] = []
    for i, g in enumerate(request.groups):
        flat.extend(dict.fromkeys(g))
        ptr[i + 1] = len(flat)
    dwell = np.zeros(k, dtype=np.int64)
    ground = np.ones(k, dtype=np.bool_)
    for c in request.constraints:
        if isinstance(c, Dwell):
            dwell[c.group] += c.steps
            ground[c.group] &= c.ground
    deadline = np.full(k, BIG, dtype=np.int64)
    for d in request.deadlines():
        deadline[d.group] = min(deadline[d.group], d.step)
    mfs = request.max_flights()
    return fk.Request(
        group_ptr=ptr,
        group_v=np.array(flat, dtype=np.int64),
        dwell_steps=dwell,
        dwell_ground=ground,
        mf_start=np.array([c.start for c in mfs], dtype=np.int64),
        mf_end=np.array([c.end for c in mfs], dtype=np.int64),
        mf_steps=np.array([c.steps for c in mfs], dtype=np.int64),
        deadline=deadline,
    )


def _require_compiled(airspace: object) -> None:
    """Refuse a plain airspace at run time too, for callers that mypy does not check."""
    if not isinstance(airspace, CompiledAirspace):
        msg = "the fast planner needs a CompiledAirspace (skylanes.airspace.CompiledAirspace)"
        raise InvalidRequestError(msg)


def _check_options(semantics: object, clocks: object) -> None:
    """Refuse an unknown ``semantics`` or ``clocks`` (:class:`InvalidRequestError`)."""
    if semantics not in ("paper", "skylanes"):
        msg = f"semantics must be 'paper' or 'skylanes', got {semantics!r}"
        raise InvalidRequestError(msg)
    if clocks not in CLOCKS:
        msg = f"clocks must be one of {', '.join(map(repr, CLOCKS))}, got {clocks!r}"
        raise InvalidRequestError(msg)


def fast_plan(  # noqa: PLR0913 - the planners' shared keywords, and the work budget
    airspace: CompiledAirspace,
    request: GroupRequest,
    *,
    semantics: Semantics = "paper",
    clocks: Clocks = "certified",
    default_horizon: int = DEFAULT_HORIZON,
    allocate: bool = False,
    budget: WorkBudget | None = None,
    explain: bool = True,
    zone_bounds: bool = False,
    disregard: Sequence[str] = (),
) -> Plan | Rejection:
    """Plan a waypoint-group request with the compiled search.

    Parameters
    ----------
    airspace
        The airspace to plan on; read only, unless ``allocate``.
    request
        The request.
    semantics
        ``"paper"`` or ``"skylanes"``.
    clocks
        How the search treats the ``max_flight`` clocks (without ``max_flight``
        constraints the three give the same plan):

        * ``"greedy"``: one search with the paper's greedy clocks; a later label at a
          vertex is dropped whatever its clocks (labels of the same step are kept when
          their clocks differ). The fastest; not exact with ``max_flight``.
        * ``"certified"`` (default): the greedy search, proven exact when no constraint
          cut a label whose key is below the answer's arrival (or cut anything, when
          there is no answer); otherwise searched again with Pareto labels. Exact.
        * ``"pareto"``: Pareto labels over the clocks from the start: a later label is
          kept unless an earlier one has every clock started at least as late, and every
          later claim (and, under ``skylanes`` semantics, every later take-off) that
          starts a clock gets a label of its own. Exact.

        :mod:`skylanes.planners` says why each entry point has its default;
        ``docs/fast-planner.md`` what each costs (``benchmarks/bench_exactness.py``).
    default_horizon
        Search horizon in steps from ``t_s`` when the request gives none.
    allocate
        Also allocate the plan in the airspace. By default the airspace is not changed.
    budget
        The work the request may spend (see :class:`WorkBudget`), shared with its other
        searches, which spends it. Without one, a search stops at :data:`MAX_LABELS`
        labels (a rejection).
    explain
        When the search fails in an airspace that holds zones, search again with the
        zones disregarded, to tell a rejection the zones caused (reason ``zone``, naming
        the zones that plan would cross: :func:`skylanes.planners._zones.zone_cause`).
        That search is made with what is left of ``budget`` but does not spend it, and
        one that reaches its label limit explains nothing. ``False``: one search only,
        and a search's rejection keeps its search reason.
    zone_bounds
        Bound the search by distances in the graph without the unit edges that zones
        block at every step the search can use (from ``t_s`` to its last possible
        arrival): a tighter lower bound, still admissible, so the exact clocks find the
        same earliest arrival, and a request the zones cut off from a group is refused
        without a search (reason ``no_path``, or ``horizon`` when it is only too far
        around them). Only with ``explain=False`` (a rejection is not explained).
    disregard
        Zones of the airspace whose own blocks the search disregards (the operations'
        steps on their resources still count): a drone inside them leaves them so.
        Only with ``explain=False``.

    Returns
    -------
    Plan or Rejection

    Raises
    ------
    InvalidRequestError
        Unknown vertices, ``t_s`` before the airspace's ``now``, an unknown ``semantics``
        or ``clocks``, or a plain :class:`~skylanes.airspace.Airspace`.
    WorkBudgetError
        With a ``budget``: the request cannot fit it, or its search spent it without an
        answer.

    Examples
    --------
    >>> from skylanes.airspace import CompiledAirspace
    >>> from skylanes.graph import build_unit_graph, load_map
    >>> from skylanes.requests import GroupRequest
    >>> unit = build_unit_graph(load_map("grid:1x3:10"), d=10)  # 0 - 1 - 2
    >>> air = CompiledAirspace(unit, hover="reserved")
    >>> a = GroupRequest(((0,), (2,)), 0, operation_id="a")
    >>> fast_plan(air, a, allocate=True).trajectory.path()
    [(0, 0), (1, 1), (2, 2)]
    >>> b = GroupRequest(((0,), (2,)), 0, operation_id="b")
    >>> fast_plan(air, b, semantics="skylanes").trajectory.path()  # waits on the ground
    [(0, 1), (1, 2), (2, 3)]
    >>> air.operations  # b was only planned
    ['a']
    """
    _require_compiled(airspace)
    _check_options(semantics, clocks)
    lists = _disregarding(airspace, explain=explain, zone_bounds=zone_bounds, disregard=disregard)
    pareto = clocks == "pareto"  # Pareto labels from the start
    exact = clocks != "greedy"  # a greedy answer is proven exact, or searched again
    unit = airspace.unit
    request.check_vertices(unit)
    request.check_departure(airspace.now)
    # (a zone disregarded may close a group: the search itself tells)
    closed = None if disregard else closed_group(airspace, request)
    if closed is not None:
        return closed
    op = request.operation_id
    k = request.n_groups
    t_s = request.earliest_departure
    horizon = request.horizon if request.horizon is not None else default_horizon
    if not 0 < horizon < STEP_LIMIT - max(t_s, 0):
        msg = (
            f"horizon must be a positive number of steps that ends within the airspace's "
            f"step range ({STEP_LIMIT} steps), got {horizon} from step {t_s}"
        )
        raise InvalidRequestError(msg)
    enc = _encode(request)
    last_deadline = int(enc.deadline[-1])
    t_end = min(t_s + horizon, last_deadline)
    span = t_end - t_s + 1
    # no remaining route is longer than a max_flight over the whole route: search no farther
    routes = [c.steps for c in request.max_flights() if c.start == 0 and c.end == k - 1]
    limit = min(span, min(routes) + 1) if routes else span
    # a next group farther than every leg's budget is out of reach: stop the search there
    legs = [c.steps for c in request.max_flights() if c.end == c.start + 1]
    width = fk.REF + max(len(enc.mf_start), 1)
    if budget is not None:  # refused before any work when it cannot fit
        _label_cap(unit, enc, t_end - t_s + 2, width, budget)
    graph = _around_zones(airspace, request, semantics, t_end, disregard) if zone_bounds else None
    hlb, hnext = _bounds_pair(unit, enc, limit, min(span, max(legs) + 1) if legs else span, graph)
    bounds = fk.Bounds(hlb, hnext)
    opts = fk.Options(t_s, t_end, semantics == "skylanes", pareto, MAX_LABELS)
    status, goal, table = _certified(
        lambda o: _search_within(airspace, enc, bounds, o, budget, zone_free=lists),
        enc,
        opts,
        exact=exact,
    )
    if status == fk.NO_PATH and (hlb[0, enc.group_v[: enc.group_ptr[1]]] >= BIG).all():
        unlimited = _bounds(unit, enc, BIG, graph=graph)
        if (unlimited[0, enc.group_v[: enc.group_ptr[1]]] < BIG).any():
            status = fk.HORIZON  # reachable in the idle graph, but not within the horizon
    if status == fk.HORIZON and t_end == last_deadline:
        status = fk.CONSTRAINT  # the search was cut by the last group's deadline
    if status != fk.FOUND:
        reason, text = {
            fk.NO_PATH: (RejectionReason.NO_PATH, "no trajectory reaches the groups"),
            fk.CONSTRAINT: (RejectionReason.CONSTRAINT, "no trajectory meets the constraints"),
            fk.HORIZON: (RejectionReason.HORIZON, f"no trajectory within {horizon} steps"),
            fk.LIMIT: (RejectionReason.HORIZON, "the search reached its label limit"),
        }[int(status)]
        rejection = Rejection(op, reason, text)
        if not explain or status == fk.LIMIT or not _zones_met(airspace, table, t_s, t_end):
            return rejection
        del table  # (a table grown past the kept one is given back first)

        def zone_free() -> Plan | None:
            free = _Disregarding(airspace.zone_free_lists(), explaining=True)
            found = _certified(
                lambda o: _search_within(airspace, enc, bounds, o, budget, zone_free=free),
                enc,
                opts,
                exact=exact,
            )
            return None if found[0] != fk.FOUND else _plan(op, enc, found[2], found[1])

        return zone_cause(airspace, rejection, zone_free)
    plan = _plan(op, enc, table, goal)
    if allocate:
        airspace.allocate(op, plan.trajectory)
    return plan


def _zones_met(airspace: CompiledAirspace, table: np.ndarray, t_s: int, t_end: int) -> bool:
    """Whether a failed search may have met a zone: else the zones did not cause it.

    The search reads the airspace only at the resources around the vertices of its
    labels (their out-edges and hover points, and the hover points the edges lead to).
    When no zone active within ``[t_s, t_end]`` blocks any of them, the same search with
    the zones disregarded reads the same answers everywhere and fails the same way (and
    a plan within ``[t_s, t_end]`` could cross no other zone): no second search is needed.
    """
    unit = airspace.unit
    holds = [
        h
        for h in airspace.zones
        if (h.start is None or h.start <= t_end) and (h.end is None or t_s < h.end)
    ]
    if not holds or not table.shape[0]:
        return False
    zoned = np.zeros(unit.n_resources, dtype=np.bool_)
    zoned[np.concatenate([h.resources for h in holds])] = True
    seen = np.zeros(unit.n_vertices, dtype=np.bool_)
    seen[table[:, fk.VER]] = True
    verts = np.flatnonzero(seen)
    if zoned[unit.n_edges + verts].any():
        return True
    first, last = unit.out_ptr[verts], unit.out_ptr[verts + 1]
    counts = last - first
    total = int(counts.sum())
    if not total:
        return False
    starts = np.repeat(first - np.cumsum(counts) + counts, counts)
    edges = unit.out_edge[starts + np.arange(total)]
    return bool(zoned[edges].any() or zoned[unit.n_edges + unit.edge_dst[edges]].any())


def _plan(op: str, enc: fk.Request, table: np.ndarray, goal: int) -> Plan:
    """The plan of the goal label ``goal`` of a search's label table."""
    t0, verts, ground, rows = fk.reconstruct(table, int(goal), int(enc.dwell_steps[0]))
    trajectory = Trajectory(int(t0), verts, ground=ground)
    visits = tuple(Visit(*row) for row in rows.tolist())
    return Plan(op, trajectory, visits)


def _certified(
    run: Callable[[fk.Options], tuple[int, int, np.ndarray, int]],
    enc: fk.Request,
    opts: fk.Options,
    *,
    exact: bool,
) -> tuple[int, int, np.ndarray]:
    """``(status, goal, table)`` of the search ``run``, made again with Pareto labels if needed.

    With ``exact`` (clocks ``certified``), a greedy search a ``max_flight`` clock may
    have cut short of an earlier arrival is made again with Pareto labels.
    """
    status, goal, table, cuts = run(opts)
    if (
        exact
        and not opts.pareto
        and len(enc.mf_start)
        and status != fk.LIMIT
        and cuts < (int(table[goal, fk.TIM]) if status == fk.FOUND else BIG)
    ):
        # a clock cut a label that might have led to an earlier arrival: be exact
        del table  # (a table grown past the kept one is given back first)
        opts = opts._replace(pareto=True)
        status, goal, table, cuts = run(opts)
    return status, goal, table


class _Disregarding(NamedTuple):
    """What a search that disregards zones reads for their resources, and why it does."""

    lists: ZoneFreeLists
    explaining: bool = False


def _search_within(
    airspace: CompiledAirspace,
    enc: fk.Request,
    bounds: fk.Bounds,
    opts: fk.Options,
    budget: WorkBudget | None,
    *,
    zone_free: _Disregarding | None = None,
) -> tuple[int, int, np.ndarray, int]:
    """:func:`_search` within ``budget`` (spending it), or within :data:`MAX_LABELS`.

    With ``zone_free``, some zones are disregarded; a search that explains a rejection
    (``zone_free.explaining``) runs within what is left of ``budget`` without spending
    it, and returns ``LIMIT`` (no table) when it cannot fit it.
    """
    explaining = zone_free is not None and zone_free.explaining
    width = fk.REF + max(len(enc.mf_start), 1)
    if budget is None:
        cap, rows = MAX_LABELS, LABELS_KEPT // width
    elif explaining:
        try:
            cap, rows = _label_cap(airspace.unit, enc, opts.t_end - opts.t_s + 2, width, budget)
        except WorkBudgetError:
            return fk.LIMIT, -1, np.empty((0, width), dtype=np.int64), BIG
    else:
        cap, rows = _label_cap(airspace.unit, enc, opts.t_end - opts.t_s + 2, width, budget)
    found = _search(
        airspace,
        enc,
        bounds,
        opts._replace(max_labels=cap),
        _labels(width, rows),
        zone_free=None if zone_free is None else zone_free.lists,
    )
    if budget is not None and not explaining:
        budget.labels_left -= found[2].shape[0]
        if found[0] == fk.LIMIT:
            msg = (
                f"the search made its {cap} labels without an answer (the request's work "
                f"budget: {budget.labels} labels in all, {budget.memory / 2**20:.0f} MiB "
                "per search): ask for less (fewer or smaller groups, fewer max_flight "
                "constraints, a shorter horizon)"
            )
            raise WorkBudgetError(msg)
    return found


def _search(
    airspace: CompiledAirspace,
    enc: fk.Request,
    bounds: fk.Bounds,
    opts: fk.Options,
    labels: np.ndarray,
    *,
    zone_free: ZoneFreeLists | None = None,
) -> tuple[int, int, np.ndarray, int]:
    """One compiled search: ``(status, goal label, label table, least cut key)``.

    ``labels`` is where it starts its label table; a table it grows is its own, and is
    given back with the returned one. With ``zone_free`` the zones are disregarded.
    """
    unit = airspace.unit
    scratch = fk.Scratch(_scratch(unit, len(enc.group_ptr) - 1), labels)
    air = _air(airspace, zone_free)
    status, goal, table, _buffer, cuts = fk.search(_graph(unit), air, enc, bounds, opts, scratch)
    return int(status), int(goal), table, int(cuts)


def _graph(unit: UnitGraph) -> fk.Graph:
    """The unit graph as the search reads it."""
    return fk.Graph(unit.out_ptr, unit.out_edge, unit.edge_dst, unit.n_edges, unit.n_vertices)


def _air(airspace: CompiledAirspace, zone_free: ZoneFreeLists | None = None) -> fk.Air:
    """The airspace as the search reads it; with ``zone_free`` the zones disregarded."""
    head, size, pool_t, pool_c = airspace.block_lists()
    bitmap = airspace.bitmap()
    zf = _NO_ZONE_FREE if zone_free is None else zone_free
    return fk.Air(
        head,
        size,
        pool_t,
        pool_c,
        bitmap.bits,
        bitmap.meta,
        airspace.hover == "reserved",
        zone_free is not None,
        *zf,
    )


def _disregarding(
    airspace: CompiledAirspace, *, explain: bool, zone_bounds: bool, disregard: Sequence[str]
) -> _Disregarding | None:
    """What a search reads for the zones ``disregard``; ``None`` without them.

    Raises
    ------
    InvalidRequestError
        ``zone_bounds`` or ``disregard`` with ``explain``.
    UnknownZoneError
        A zone of ``disregard`` is not in the airspace.
    """
    if (zone_bounds or disregard) and explain:
        msg = "zone_bounds and disregard need explain=False (a rejection is not explained)"
        raise InvalidRequestError(msg)
    return _Disregarding(airspace.zone_free_lists(disregard)) if disregard else None


def _around_zones(
    airspace: CompiledAirspace,
    request: GroupRequest,
    semantics: Semantics,
    t_end: int,
    disregard: Sequence[str] = (),
) -> tuple[np.ndarray, np.ndarray] | None:
    """``(out_ptr, out_edge)`` for bounds around the zones active over a search's window.

    The window runs from ``t_s`` to the last step a label can have: ``t_end``, or under
    paper semantics ``t_s`` plus the tightest ``max_flight`` over the whole route (its
    clock starts at ``t_s``). The zones ``disregard`` are left out.

    The unit graph's out-edge CSR for the backward searches of :func:`_bounds`: an
    out-edge ``v -> u`` is kept when its reverse ``u -> v`` (``e ^ 1``, the step those
    searches stand for) is not blocked by a zone active at every step of the window;
    ``None`` when no such zone blocks an edge. A search within the window cannot use a
    removed edge, so distances in what is left are lower bounds of its moves.
    """
    first = request.earliest_departure
    k = request.n_groups
    routes = [c.steps for c in request.max_flights() if c.start == 0 and c.end == k - 1]
    last = min(t_end, first + min(routes)) if routes and semantics == "paper" else t_end
    unit = airspace.unit
    n_e = unit.n_edges
    holds = [
        h.resources for h in airspace.zones if h.covers(first, last) and h.zone_id not in disregard
    ]
    if not holds:
        return None
    blocked = np.zeros(n_e, dtype=np.bool_)
    res = np.concatenate(holds)
    blocked[res[res < n_e]] = True
    if not blocked.any():
        return None
    keep = ~blocked[unit.out_edge ^ 1]
    kept = np.zeros(keep.shape[0] + 1, dtype=np.int64)
    np.cumsum(keep, out=kept[1:])
    return kept[unit.out_ptr], unit.out_edge[keep]


def _bounds_pair(
    unit: UnitGraph,
    enc: fk.Request,
    limit_chain: int,
    limit_next: int,
    graph: tuple[np.ndarray, np.ndarray] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``(hlb, hnext)``: the bounds to the last group and to the next one.

    With ``graph`` (:func:`_around_zones`), searched in that graph.
    """
    if graph is not None:
        return (
            _bounds(unit, enc, limit_chain, graph=graph),
            _bounds(unit, enc, limit_next, chain=False, graph=graph),
        )
    hops = _tabled(unit, enc)
    if hops is not None:
        pair: tuple[np.ndarray, np.ndarray] = fk.lower_bounds_pair_from_table(
            hops, enc.group_ptr, enc.group_v, enc.dwell_steps, limit_chain, limit_next
        )
        return pair
    return _bounds(unit, enc, limit_chain), _bounds(unit, enc, limit_next, chain=False)


def _bounds(
    unit: UnitGraph,
    enc: fk.Request,
    limit: int,
    *,
    chain: bool = True,
    graph: tuple[np.ndarray, np.ndarray] | None = None,
) -> np.ndarray:
    hops = None if graph is not None else _tabled(unit, enc)
    if hops is not None:
        return fk.lower_bounds_from_table(
            hops, enc.group_ptr, enc.group_v, enc.dwell_steps, limit, chain
        )
    out_ptr, out_edge = (unit.out_ptr, unit.out_edge) if graph is None else graph
    return fk.lower_bounds(
        out_ptr,
        out_edge,
        unit.edge_dst,
        enc.group_ptr,
        enc.group_v,
        enc.dwell_steps,
        limit,
        chain,
    )


def _reconstruct_reference(
    table: np.ndarray, goal: int, s0: int
) -> tuple[Trajectory, tuple[Visit, ...]]:
    """Plain Python twin of :func:`_fast_kernel.reconstruct` (the tests compare them)."""
    chain = [goal]
    while table[chain[-1], fk.PAR] >= 0:
        chain.append(int(table[chain[-1], fk.PAR]))
    chain.reverse()
    first = table[chain[0]]
    v0 = int(first[fk.VER])
    if int(first[fk.KIND]) == fk.GROUND:
        take_off = int(table[chain[1], fk.DEP])
        t0 = take_off - s0
    else:
        t0 = int(first[fk.DEP])
        take_off = t0 + s0
    verts = [v0] * (s0 + 1)
    ground = [bool(first[fk.GND])] * s0 if s0 else []
    visits = [Visit(0, v0, t0, take_off)]
    cur = take_off
    prev_v = v0
    for lab in chain[1:]:
        row = table[lab]
        kind, v, t, dep = int(row[fk.KIND]), int(row[fk.VER]), int(row[fk.TIM]), int(row[fk.DEP])
        if kind == fk.MOVE:
            verts.extend([prev_v] * (dep - cur))  # hover until the departure
            ground.extend([False] * (dep - cur))
            verts.append(v)
            ground.append(False)
        else:  # a claim: hover until it, then dwell
            verts.extend([v] * (dep - cur))
            ground.extend([False] * (dep - cur))
            verts.extend([v] * (t - dep))
            ground.extend([bool(row[fk.GND])] * (t - dep))
            visits.append(Visit(int(row[fk.LAY]), v, dep, t))
        cur, prev_v = t, v
    return Trajectory(t0, verts, ground=ground), tuple(visits)
