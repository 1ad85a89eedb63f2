"""The way out of overlapping zones against a search over every way, written from the model.

A drone inside several zones at ``T + lead`` must leave them without entering one again:
along its new steps the zones it is inside may only fall away (docs/inflight.md). The
search here knows nothing of the planner: it runs over ``(vertex, zones still inside)``
step by step from where the drone is at ``since``, through the flight graph's unit edges
and hovers, on the airspace the replan plans on (the drone's own steps from ``since`` on
released), a step allowed when the other operations leave its resource free (under the
airspace's hover policy) and every zone blocking it then is one the drone is still
inside. The drone is out at a vertex whose hover point none of the zones it is still
inside blocks. Past the last step anything changes (the last operation's landing, the
last zone's end) the search is the same at every step, so it stops when a set of states
comes back: no way out then means none at all.

The replan's answer must be such a way when one exists (never a landing where the drone
is), and land where the drone is when none does; every answer is checked by
``skylanes.verify`` too. Two cases drawn once are kept as examples: a way out that waits
inside a zone for the zone's window to end, and one in which every piece of fastest ways
the replan tries first (docs/inflight.md) is a dead end while a slower way out enters no
zone again.
"""

from __future__ import annotations

import dataclasses

from hypothesis import HealthCheck, assume, example, given, settings
from hypothesis import strategies as st

from skylanes.airspace import CompiledAirspace
from skylanes.planners import fast_plan
from skylanes.planners.replan import replan
from skylanes.plans import Plan, Visit
from skylanes.requests import GroupRequest
from skylanes.schedule import schedule_table
from skylanes.trajectory import Trajectory
from skylanes.verify import check_kinematics, check_separation, zone_incursions
from tests.nojit import examples
from tests.zones.helpers import LOCAL, grid, square

UNIT = grid("grid:5x5:10")
N_E = UNIT.n_edges
MAX_STEPS = 400
"""A bound the search never reaches on these grids (it stops on a repeated set first)."""


def _moves(v: int) -> list[tuple[int, int]]:
    """``(next vertex, resource flown)`` of every step from ``v``: the hover, then edges."""
    out = [(v, N_E + v)]
    out += [(int(UNIT.edge_dst[e]), int(e)) for e in UNIT.out_edges(v)]
    return out


def _resource(u: int, v: int) -> int:
    return N_E + u if u == v else int(UNIT.find_edge(u, v))


def _last_change(air: CompiledAirspace) -> int:
    """The first step from which nothing the airspace holds changes any more."""
    ends = [tr.t_end for tr in air.trajectories().values()]
    ends += [z.end for z in air.zones if z.end is not None]
    return max([air.now, *ends])


def earliest_way_out(air: CompiledAirspace, p: int, since: int, inside: list[str]) -> int | None:
    """The earliest step at which a way out of ``inside`` from ``p`` at ``since`` is out.

    ``None`` when there is no such way at all.
    """
    frontier = {(p, frozenset(inside))}
    static, seen = _last_change(air), set()

    def zones(r: int, t: int) -> frozenset[str]:
        return frozenset(air.zones_at(r, t))

    for t in range(since, since + MAX_STEPS):
        if t >= static:
            key = frozenset(frontier)
            if key in seen:
                return None
            seen.add(key)
        nxt = set()
        for v, still in frontier:
            for w, r in _moves(v):
                if not air.available(r, t, zones=False):
                    continue
                on = zones(r, t)
                if not on <= still:
                    continue
                if not on & zones(N_E + w, t + 1):
                    return t + 1
                nxt.add((w, on))
        if not nxt:
            return None
        frontier = nxt
    msg = f"the search ran {MAX_STEPS} steps without an answer"
    raise AssertionError(msg)


def out_step(air: CompiledAirspace, tr, since: int, inside: list[str]) -> int | None:
    """The step at which ``tr`` (from ``since`` on) is out of ``inside``, entering none again.

    Fails when a step from ``since`` on enters a zone the drone is not still inside (a
    step on the ground is inside none). ``None``: the trajectory ends before it is out.
    """
    still = set(inside)
    verts = tr.vertices.tolist()
    out = None
    for t in range(since, tr.t_end):
        i = t - tr.t0
        u, v = verts[i], verts[i + 1]
        on = set() if tr.ground_flags[i] else set(air.zones_at(_resource(u, v), t))
        assert on <= still, f"step {t} ({u} -> {v}) enters {sorted(on - still)}"
        still = on
        if out is None and not on & set(air.zones_at(N_E + v, t + 1)):
            out = t + 1
    return out


@dataclasses.dataclass
class Case:
    """One drawn airspace: traffic, the drone, the zones over it at ``since``."""

    air: CompiledAirspace
    request: GroupRequest
    trajectory: Trajectory
    visits: tuple[Visit, ...] | None
    since: int
    lead: int
    zones: list


def make_case(
    traffic: list[tuple[int, int, int]],
    drone: tuple[int, int, int],
    cut: float,
    lead: int,
    over: list[tuple[int, int, int, int, int | None]],
    other: tuple[int, int, int, int, int, int | None] | None,
    hover: str,
) -> Case | None:
    """The case drawn, or ``None`` when the drone is not in the air at a step to cut at."""
    air = CompiledAirspace(UNIT, hover=hover)  # type: ignore[arg-type]
    a, b, t0 = drone
    if a == b:
        return None
    req = GroupRequest(((a,), (b,)), t0, operation_id="s")
    plan = fast_plan(air, req, allocate=True)
    if not isinstance(plan, Plan):
        return None
    tr = plan.trajectory
    airborne = [t for t in range(tr.t0 + 1, tr.t_end) if not tr.ground_flags[t - tr.t0 - 1]]
    airborne = [t for t in airborne if t - lead >= 0]
    if not airborne:
        return None
    since = airborne[min(int(cut * len(airborne)), len(airborne) - 1)]
    for k, (u, v, t) in enumerate(traffic):
        if u != v:
            fast_plan(air, GroupRequest(((u,), (v,)), t, operation_id=f"op{k}"), allocate=True)
    at = since - lead
    air.advance(at)
    px, py = UNIT.xyz[int(tr.vertices[since - tr.t0]), :2]
    zones = []
    for k, (left, right, down, up, end) in enumerate(over):
        box = (px - 10 * left - 2, py - 10 * down - 2, px + 10 * right + 2, py + 10 * up + 2)
        zones.append(square(f"z{k}", *box, start=at, end=None if end is None else since + end))
    if other is not None:
        x, y, w, h, start, end = other
        box = (10 * x - 2, 10 * y - 2, 10 * (x + w) + 2, 10 * (y + h) + 2)
        first = at + start
        zones.append(square("x", *box, start=first, end=None if end is None else first + end))
    zones = [dataclasses.replace(z, announce=at) for z in zones]
    for z in zones:
        air.add_zone(z)
    return Case(air, req, tr, plan.visits, since, lead, zones)


def check_case(case: Case) -> tuple[int | None, int | None]:
    """Replan the drone and check its answer; ``(the search's earliest, the answer's)``."""
    air, since, tr = case.air, case.since, case.trajectory
    p = int(tr.vertices[since - tr.t0])
    inside = air.zones_at(N_E + p, since)
    scratch = air.copy()
    scratch.release("s", since=since)
    best = earliest_way_out(scratch, p, since, inside)
    answer = replan(air, case.request, tr, since - case.lead, lead=case.lead, visits=case.visits)
    assert answer.since == since
    new = answer.trajectory
    assert new.path()[: since - tr.t0 + 1] == tr.path()[: since - tr.t0 + 1]
    got = out_step(scratch, new, since, inside)
    if best is None:  # no way out at all: it lands where it is
        assert answer.outcome == "landed", answer
        assert (new.t_end, answer.landing) == (since, p)
    else:
        assert not (answer.outcome == "landed" and new.t_end == since), (
            f"a way out is out at step {best}; the replan lands at {p}: {answer.reason}"
        )
        assert got is not None, "the answer never gets out"
        assert set(answer.left_zones) == set(inside)
        assert got >= best  # the search sees every way: none is out before its earliest
    table = schedule_table(UNIT, air.trajectories())
    if air.hover == "reserved":  # (the separation promise holds under it only)
        assert check_separation(table).violations == 0
    assert check_kinematics(table, unit=UNIT, d=UNIT.d).ok
    mine = table[table["operation_id"] == "s"]
    report = zone_incursions(mine, case.zones, crs=LOCAL, lead=case.lead)
    assert report.zone_incursions == 0, report.examples
    return best, got


SPAN = st.integers(0, 2)
END = st.none() | st.integers(1, 9)


@settings(
    max_examples=examples(100, 5),
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
)
@given(
    traffic=st.lists(
        st.tuples(st.integers(0, 24), st.integers(0, 24), st.integers(0, 4)), max_size=10
    ),
    drone=st.tuples(st.integers(0, 24), st.integers(0, 24), st.integers(0, 2)),
    cut=st.integers(0, 99),
    lead=st.integers(1, 3),
    over=st.lists(st.tuples(SPAN, SPAN, SPAN, SPAN, END), min_size=2, max_size=3),
    other=st.none()
    | st.tuples(
        st.integers(0, 3),
        st.integers(0, 3),
        st.integers(1, 2),
        st.integers(1, 2),
        st.integers(0, 4),
        END,
    ),
    hover=st.sampled_from(["reserved", "free"]),
)
@example(  # the fastest way out of all three leaves z0 and comes back into it
    traffic=[
        (21, 9, 0),
        (12, 6, 2),
        (19, 13, 1),
        (5, 16, 3),
        (0, 7, 3),
        (7, 23, 1),
        (2, 19, 1),
        (1, 13, 4),
    ],
    drone=(7, 4, 1),
    cut=36,
    lead=2,
    over=[(2, 0, 2, 2, None), (2, 2, 2, 1, None), (0, 1, 1, 2, None)],
    other=None,
    hover="reserved",
)
@example(  # the same out of two
    traffic=[(0, 18, 4), (8, 19, 3), (2, 20, 3), (15, 11, 0), (14, 20, 0)],
    drone=(7, 22, 2),
    cut=39,
    lead=1,
    over=[(1, 1, 2, 1, None), (2, 2, 1, 2, None)],
    other=None,
    hover="reserved",
)
@example(  # no way out at all: it lands
    traffic=[
        (13, 7, 0),
        (3, 7, 4),
        (24, 7, 1),
        (21, 2, 3),
        (14, 12, 4),
        (2, 7, 3),
        (7, 1, 2),
        (24, 19, 4),
        (7, 7, 0),
        (3, 6, 4),
        (16, 11, 2),
    ],
    drone=(3, 12, 1),
    cut=91,
    lead=1,
    over=[(0, 0, 1, 1, None), (0, 0, 1, 1, 9), (2, 2, 2, 0, None)],
    other=None,
    hover="reserved",
)
@example(  # out a step after the earliest: the search waits for a window to end
    traffic=[(11, 14, 3), (8, 3, 3), (20, 17, 0)],
    drone=(12, 24, 2),
    cut=3,
    lead=3,
    over=[(0, 2, 1, 2, 2), (1, 0, 2, 1, 3)],
    other=(0, 3, 2, 2, 0, 6),
    hover="reserved",
)
@example(  # three zones, traffic, one of the zones ending on the way out
    traffic=[(11, 16, 3), (4, 4, 0), (13, 9, 4), (20, 4, 3), (11, 1, 0), (20, 3, 2), (12, 19, 2),
             (13, 16, 1), (21, 16, 3), (23, 8, 3), (12, 9, 3)],
    drone=(3, 20, 2), cut=79, lead=1,
    over=[(0, 2, 2, 1, 3), (0, 1, 2, 0, None), (2, 0, 2, 0, 2)], other=None, hover="reserved",
)  # fmt: skip
def test_the_way_out_of_overlapping_zones_is_one_the_search_finds(
    traffic, drone, cut, lead, over, other, hover
):
    """Inside 2-3 zones at ``since``: a way out entering none again, else it lands.

    Under ``free`` no zone starts after the announcement: a hover through a zone's start
    is what that policy lets through (docs/model.md), not a way out's doing.
    """
    if hover == "free" and other is not None:
        other = (*other[:4], 0, other[5])
    case = make_case(traffic, drone, cut / 100, lead, over, other, hover)
    assume(case is not None)
    assert case is not None
    check_case(case)


def test_a_way_out_that_waits_for_a_zone_to_end_is_found():
    """z0 over the whole grid until step 4, z1 around the drone only; no traffic."""
    case = make_case(
        [], (10, 14, 0), 0.5, 1, [(2, 2, 2, 2, 2), (0, 0, 0, 0, None)], None, "reserved"
    )
    assert case is not None
    assert (case.since, case.air.zones_at(N_E + 12, 2)) == (2, ["z0", "z1"])
    best, got = check_case(case)  # (it hovers inside both until z0 ends)
    assert best == 4
    assert got is not None


def test_a_way_out_that_no_fastest_piece_begins_is_found():
    """z1 over the column x = 40, z2 over the rows y <= 20, z3 a wall at y = 30, x <= 30.

    The drone is at vertex 4 (40, 0) at step 2, inside z1 and z2; another hovers at
    vertex 9 (40, 10) until step 6. Out of z1 first is a dead end: z3 walls the rest of
    z2 in (a zone the drone is not inside), and z1 may not be entered again.
    """
    air = CompiledAirspace(UNIT)
    air.allocate("hover", Trajectory(0, [9] * 7))
    mine = Trajectory(0, [3, 4, 4, 4, 3, 2])
    air.allocate("s", mine)
    air.advance(1)
    boxes = {"z1": (38, -2, 42, 42), "z2": (-2, -2, 42, 22), "z3": (-2, 28, 32, 32)}
    zones = [square(z, *box, start=1, announce=1) for z, box in boxes.items()]
    for z in zones:
        air.add_zone(z)
    request = GroupRequest(((3,), (2,)), 0, operation_id="s")
    case = Case(air, request, mine, None, 2, 1, zones)
    assert air.zones_at(N_E + 4, 2) == ["z1", "z2"]
    check_case(case)
