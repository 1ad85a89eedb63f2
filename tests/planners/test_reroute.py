"""Rerouting every operation a zone announced in flight crosses, checked independently."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from skylanes.airspace import CompiledAirspace
from skylanes.errors import InvalidRequestError
from skylanes.planners import fast_plan
from skylanes.planners.replan import replan
from skylanes.planners.reroute import Flight, affected_operations, reroute, retry_holding
from skylanes.plans import Plan
from skylanes.requests import GroupRequest
from skylanes.schedule import schedule_table
from skylanes.trajectory import Trajectory
from skylanes.verify import check_kinematics, check_separation, zone_incursions
from skylanes.versions import History
from tests.nojit import examples
from tests.zones.helpers import LOCAL, grid, square

GRID = grid("grid:5x5:10")


def vertex_at(x: float, y: float) -> int:
    d = np.linalg.norm(GRID.xyz[:, :2] - np.array([x, y]), axis=1)
    return int(np.argmin(d))


class Fleet:
    """An airspace, its flights, and the zones announced on it."""

    def __init__(self) -> None:
        self.air = CompiledAirspace(GRID)
        self.flights: dict[str, Flight] = {}
        self.zones: list = []

    def fly(self, op: str, a: int, b: int, t: int = 0, **kw) -> Plan | None:
        req = GroupRequest(((a,), (b,)), t, operation_id=op)
        plan = fast_plan(self.air, req, allocate=True, **kw)
        if not isinstance(plan, Plan):
            return None
        history = History.approved(op, plan.trajectory, plan.visits)
        self.flights[op] = Flight(req, history)
        return plan

    def announce(self, zones: list, at: int, lead: int, **kw):
        self.air.advance(at)
        ids = []
        for z in zones:
            known = dataclasses.replace(z, start=max(at, z.start or at), announce=at)
            self.air.add_zone(known)
            self.zones.append(known)
            ids.append(known.id)
        out = reroute(self.air, self.flights, ids, at, lead=lead, **kw)
        for op, h in out.histories.items():
            self.flights[op] = dataclasses.replace(self.flights[op], history=h)
        return out

    def flown(self) -> dict:
        out = {}
        for f in self.flights.values():
            out.update(f.history.flown_trajectories())
        return out

    def check(self, lead: int) -> None:
        table = schedule_table(GRID, self.flown())
        assert check_separation(table).violations == 0
        assert check_kinematics(table, unit=GRID, d=GRID.d).ok
        report = zone_incursions(table, self.zones, crs=LOCAL, lead=lead)
        assert report.zone_incursions == 0, report.examples


WEST, EAST = vertex_at(0, 20), vertex_at(40, 20)


def test_earliest_incursion_first_then_by_id() -> None:
    fleet = Fleet()
    fleet.fly("b", WEST, EAST)  # y = 20, into (20, 20) at step 2
    fleet.fly("a", vertex_at(0, 10), vertex_at(40, 10))  # y = 10, at (20, 10) at step 2
    fleet.fly("c", vertex_at(20, 40), vertex_at(20, 0), 3)  # down x = 20, later
    zone = square("mid", 15, 5, 25, 25)
    out = fleet.announce([zone], 0, 1)
    assert out.order[0] in ("a", "b")
    assert list(out.order) == sorted(out.order, key=lambda o: (out.first_incursion[o], o))
    assert set(out.order) == {"a", "b", "c"}
    assert sum(out.counts().values()) == 3
    fleet.check(1)


def test_the_highest_priority_first_then_the_earliest_incursion() -> None:
    fleet = Fleet()
    fleet.fly("b", WEST, EAST)
    fleet.fly("a", vertex_at(0, 10), vertex_at(40, 10))
    fleet.fly("c", vertex_at(20, 40), vertex_at(20, 0), 3)  # the latest incursion
    zone = square("mid", 15, 5, 25, 25)
    out = fleet.announce([zone], 0, 1, priorities={"c": 9, "b": 2})
    assert list(out.order) == ["c", "b", "a"]
    fleet.check(1)


def test_two_zones_announced_at_the_same_step() -> None:
    fleet = Fleet()
    fleet.fly("a", WEST, EAST)
    fleet.fly("b", vertex_at(20, 0), vertex_at(20, 40))
    z1, z2 = square("one", 5, 15, 15, 25), square("two", 15, 25, 25, 35)
    out = fleet.announce([z1, z2], 0, 1)
    assert set(out.order) == {"a", "b"}
    assert all(a.outcome in ("rerouted", "diverted") for a in out.answers.values())
    fleet.check(1)
    # "a" is inside zone "one" at step 1 and leaves it in one step: nothing else is left
    assert out.inside == ("a",)
    assert affected_operations(fleet.air, ["one", "two"], 1) == {"a": 1}
    assert affected_operations(fleet.air, ["one", "two"], 2) == {}


def test_a_zone_over_the_landing_site_diverts_home() -> None:
    fleet = Fleet()
    fleet.fly("a", WEST, EAST)
    out = fleet.announce([square("pad", 35, 15, 45, 25)], 0, 1)
    answer = out.answers["a"]
    assert answer.outcome == "diverted"
    assert answer.landing == WEST
    fleet.check(1)


def test_a_zone_over_both_ends_holds_then_reroutes_once_lifted() -> None:
    fleet = Fleet()
    fleet.fly("a", WEST, EAST)
    ends = [square("pad", 35, 15, 45, 25), square("home", -5, 15, 5, 25)]
    out = fleet.announce(ends, 0, 1, hold=10)
    assert out.answers["a"].outcome == "holding"
    for now in range(1, 12):
        fleet.air.advance(now)
        if now == 5:  # lifted
            for z in ("pad", "home"):
                fleet.air.remove_zone(z)
            fleet.zones = [dataclasses.replace(z, end=5) for z in fleet.zones]
        again = retry_holding(fleet.air, fleet.flights, now, lead=1, hold=10)
        for op, h in again.histories.items():
            fleet.flights[op] = dataclasses.replace(fleet.flights[op], history=h)
        if fleet.flights["a"].history.status != "holding":
            break
    history = fleet.flights["a"].history
    assert history.status == "planned"
    assert [v.outcome for v in history.versions][:2] == ["approved", "holding"]
    assert int(history.current.trajectory.vertices[-1]) == EAST
    assert history.current.since == 6
    fleet.check(1)


def test_a_drone_inside_the_zone_at_announce_plus_lead_leaves_it() -> None:
    fleet = Fleet()
    fleet.fly("a", WEST, EAST)  # at (20, 20) at step 2
    fleet.fly("b", vertex_at(0, 30), vertex_at(40, 30))
    out = fleet.announce([square("mid", 15, 15, 25, 25)], 1, 1)
    assert out.inside == ("a",)
    assert out.answers["a"].left_zones == ("mid",)
    fleet.check(1)


def test_operations_not_given_are_refused_and_nothing_changes() -> None:
    fleet = Fleet()
    fleet.fly("a", WEST, EAST)
    fleet.air.allocate("stranger", Trajectory(0, [vertex_at(20, 0)] * 4))  # hovers
    fleet.air.add_zone(square("z", 15, -5, 25, 25))
    before = dict(fleet.air.trajectories())
    with pytest.raises(InvalidRequestError):
        reroute(fleet.air, fleet.flights, ["z"], 0, lead=1)
    with pytest.raises(InvalidRequestError):
        reroute(fleet.air, fleet.flights, ["z"], 0, lead=0)
    assert fleet.air.trajectories() == before


@settings(
    max_examples=examples(30, 4),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    pairs=st.lists(
        st.tuples(st.integers(0, 24), st.integers(0, 24), st.integers(0, 6)),
        min_size=2,
        max_size=12,
    ),
    zones=st.lists(
        st.tuples(
            st.integers(0, 3),
            st.integers(0, 3),
            st.integers(1, 2),
            st.integers(1, 2),
            st.integers(0, 8),
        ),
        min_size=1,
        max_size=3,
    ),
    lead=st.integers(1, 4),
    semantics=st.sampled_from(["paper", "skylanes"]),
)
def test_random_zones_at_random_steps_over_random_traffic(pairs, zones, lead, semantics) -> None:
    fleet = Fleet()
    for i, (a, b, t) in enumerate(pairs):
        if a != b:
            fleet.fly(f"op{i}", a, b, t, semantics=semantics)
    steps = sorted({z[4] for z in zones})
    for k, at in enumerate(steps):
        here = [z for z in zones if z[4] == at]
        boxes = [
            square(f"z{k}-{n}", 10 * x + 2, 10 * y + 2, 10 * (x + w) - 2, 10 * (y + h) - 2)
            for n, (x, y, w, h, _) in enumerate(here)
        ]
        fleet.announce(boxes, at, lead, semantics=semantics)
        for op in list(fleet.flights):
            if fleet.flights[op].history.status == "cancelled":
                del fleet.flights[op]
    fleet.check(lead)


def _answer_key(a) -> tuple:
    tr = a.trajectory
    return (
        a.outcome,
        tr.t0,
        tr.vertices.tolist(),
        tr.ground_flags.tolist(),
        a.version,
        a.visits,
        a.since,
        a.landing,
        a.reason,
        a.left_zones,
    )


@settings(
    max_examples=examples(40, 4),
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    pairs=st.lists(
        st.tuples(st.integers(0, 24), st.integers(0, 24), st.integers(0, 4)),
        min_size=12,
        max_size=30,
    ),
    box=st.tuples(st.integers(0, 2), st.integers(0, 2), st.integers(1, 3), st.integers(1, 3)),
    at=st.integers(0, 5),
    lead=st.integers(1, 3),
    semantics=st.sampled_from(["paper", "skylanes"]),
)
def test_the_batch_answers_as_replans_one_by_one_on_copies(pairs, box, at, lead, semantics):
    """The batch plans on one copy kept in step; each replan alone plans on its own copy.

    Same order, same answers (outcomes, trajectories, visits), the same airspace after.
    """
    fleet = Fleet()
    for i, (a, b, t) in enumerate(pairs):
        if a != b:
            fleet.fly(f"op{i}", a, b, t, semantics=semantics)
    x, y, w, h = box
    zone = square("z", 10 * x + 2, 10 * y + 2, 10 * (x + w) - 2, 10 * (y + h) - 2)
    alone, approved = fleet.air.copy(), dict(fleet.flights)
    assert isinstance(alone, CompiledAirspace)
    alone.advance(at)
    alone.add_zone(dataclasses.replace(zone, start=at, announce=at))
    out = fleet.announce([zone], at, lead, semantics=semantics)
    first = affected_operations(alone, ["z"], at + lead)
    assert out.order == tuple(sorted(first, key=lambda op: (first[op], op)))
    held = alone.trajectories()
    for op in out.order:
        f = approved[op]
        answer = replan(
            alone,
            f.request,
            held[op],
            at,
            lead=lead,
            semantics=semantics,
            **f.history.replan_args(),
        )
        assert _answer_key(answer) == _answer_key(out.answers[op]), op
    paths = {op: tr.path() for op, tr in fleet.air.trajectories().items()}
    assert {op: tr.path() for op, tr in alone.trajectories().items()} == paths
    horizon = max([at + 2, *(tr.t_end + 1 for tr in alone.trajectories().values())])
    for t in range(at, horizon):
        for r in range(GRID.n_resources):
            assert fleet.air.block_count(r, t) == alone.block_count(r, t), (r, t)
    fleet.check(lead)
