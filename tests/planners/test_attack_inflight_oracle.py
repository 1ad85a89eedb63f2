"""In-flight replanning against an oracle of its own, written from docs/model.md.

Nothing here asks the planners whether they did right: a :class:`Flown` book keeps what
every drone flies (each version from the step it took over), built only from the answers'
``since`` and trajectories, and after every action it checks

* separation: no two drones use conflicting resources at one step (the unit graph's
  conflict sets, brute force over every pair);
* reservation: every step a drone flies from ``now`` on is held for it in the airspace,
  and the airspace holds nothing it does not fly;
* the kept prefix: a new version's steps before ``since`` are the old version's, and
  ``since >= now + lead``;
* zones: from ``announce + lead`` on, no flown step's chord meets an active zone's
  polygon (shapely), but the way out of a drone inside it then;
* one version: the airspace holds exactly the trajectory of each history's last version.
"""

from __future__ import annotations

from collections import defaultdict
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from shapely.geometry import LineString, Point, box

from skylanes.airspace import CompiledAirspace
from skylanes.errors import InvalidRequestError
from skylanes.planners import fast_plan
from skylanes.planners.replan import REACH_TOLERANCE_M, hold_at, replan
from skylanes.planners.reroute import Flight, reroute, retry_holding
from skylanes.plans import Plan
from skylanes.requests import GroupRequest
from skylanes.versions import History
from skylanes.zones import blocked_resources
from tests.zones.helpers import grid, square

if TYPE_CHECKING:
    from skylanes.trajectory import Trajectory

UNIT = grid("grid:4x4:20", d=10.0)
XY = np.asarray(UNIT.xyz, dtype=float)[:, :2]
N_E = UNIT.n_edges
CONF = [
    set(UNIT.conflict_idx[UNIT.conflict_ptr[r] : UNIT.conflict_ptr[r + 1]].tolist())
    for r in range(N_E + UNIT.n_vertices)
]
EDGE = {
    (int(u), int(v)): e for e, (u, v) in enumerate(zip(UNIT.edge_src, UNIT.edge_dst, strict=True))
}


def node(x: float, y: float) -> int:
    """The unit vertex nearest to ``(x, y)``."""
    return int(np.argmin(np.linalg.norm(XY - np.array([x, y]), axis=1)))


A, B, C, D, M = node(0, 0), node(60, 60), node(60, 0), node(0, 60), node(30, 0)


def _uses(tr: Trajectory) -> dict[int, int]:
    """``step -> resource`` of the airborne steps of ``tr`` (a hover is its hover point)."""
    verts, ground = tr.vertices.tolist(), tr.ground_flags.tolist()
    out = {}
    for i in range(len(verts) - 1):
        if not ground[i]:
            u, v = verts[i], verts[i + 1]
            out[tr.t0 + i] = N_E + u if u == v else EDGE[u, v]
    return out


def _positions(tr: Trajectory) -> dict[int, int]:
    return {tr.t0 + i: int(v) for i, v in enumerate(tr.vertices.tolist())}


class Flown:
    """The oracle's book: what each drone flies, and the zones it must keep out of."""

    def __init__(self) -> None:
        self.air = CompiledAirspace(UNIT)
        self.now = 0
        self.requests: dict[str, GroupRequest] = {}
        self.histories: dict[str, History] = {}
        self.steps: dict[str, dict[int, int]] = {}  # op -> step -> resource
        self.where: dict[str, dict[int, int]] = {}  # op -> step -> vertex
        # zone id -> (polygon, first step checked, end (exclusive) or None)
        self.zones: dict[str, list[Any]] = {}
        self.exempt: set[tuple[str, str, int]] = set()  # (op, zone, step) on a way out
        self.off_graph: set[tuple[str, int]] = set()  # (op, step) flown off the graph
        self.hovers: dict[str, tuple[set[int], int]] = {}  # zone -> hover points, start
        self.serial = 0

    # ----------------------------------------------------------------- actions
    def plan(self, a: int, b: int, delay: int) -> None:
        if a == b:
            return
        op = f"op{self.serial}"
        self.serial += 1
        request = GroupRequest(((a,), (b,)), self.now + delay, operation_id=op)
        answer = fast_plan(self.air, request, allocate=True, explain=False)
        if not isinstance(answer, Plan):
            return
        tr = answer.trajectory
        self.requests[op] = request
        self.histories[op] = History.approved(op, tr, answer.visits)
        self.steps[op] = _uses(tr)
        self.where[op] = _positions(tr)

    def flights(self) -> dict[str, Flight]:
        held = self.air.trajectories()
        return {op: Flight(self.requests[op], h) for op, h in self.histories.items() if op in held}

    def take(self, op: str, answer: Any, now: int, lead: int, old: Trajectory) -> None:
        """Book one answer: check its kept prefix, then what the drone flies from since."""
        if not answer.changed:
            return
        s = answer.since
        assert s >= now + lead, (op, s, now, lead)
        new = answer.trajectory
        if answer.outcome == "cancelled":
            assert not any(t < s for t in self.steps[op]), f"{op} flew before it was cancelled"
            self.steps[op], self.where[op] = {}, {}
        elif answer.rejoined:
            assert new.t0 == s
            self._cut(op, s)
            # until since it flies off the graph, to the vertex it rejoins at
            self.off_graph.update((op, t) for t in range(now, s))
        elif s == old.t0:  # planned again from its take-off: nothing kept, it may go later
            assert new.t0 >= old.t0, (op, new.t0, old.t0)
            self._cut(op, s)
        else:
            n = s - old.t0
            assert new.t0 == old.t0, (op, new.t0, old.t0)
            assert np.array_equal(new.vertices[: n + 1], old.vertices[: n + 1]), (op, s)
            assert np.array_equal(new.ground_flags[:n], old.ground_flags[:n]), (op, s)
            self._cut(op, s)
        if answer.outcome != "cancelled":
            self.steps[op].update({t: r for t, r in _uses(new).items() if t >= s})
            self.where[op].update({t: v for t, v in _positions(new).items() if t >= s})
            for zid in answer.left_zones:
                hold = self.air.zone(zid)
                inside = set((hold.resources[hold.resources >= N_E] - N_E).tolist())
                t = s
                while self.where[op].get(t) in inside:
                    self.exempt.add((op, zid, t))
                    t += 1
        self.histories[op] = self.histories[op].record(answer)

    def _cut(self, op: str, s: int) -> None:
        self.steps[op] = {t: r for t, r in self.steps[op].items() if t < s}
        self.where[op] = {t: v for t, v in self.where[op].items() if t < s}

    def replan_one(self, k: int, lead: int, offset: float | None, angle: float) -> None:
        held = self.air.trajectories()
        live = sorted(op for op in self.histories if op in held)
        if not live:
            return
        op = live[k % len(live)]
        old = held[op]
        position = None
        if offset is not None:
            # off its plan: a point `offset` reaches from a vertex of the graph
            since = max(self.now + lead, old.t0)
            reach = (since - self.now) * float(UNIT.d)
            base = np.asarray(UNIT.xyz[int(old.vertices[min(since, old.t_end) - old.t0])])
            position = base + reach * offset * np.array([np.cos(angle), np.sin(angle), 0.0])
        before = self.air.trajectories()
        try:
            answer = replan(
                self.air,
                self.requests[op],
                old,
                self.now,
                lead=lead,
                position=position,
                **self.histories[op].replan_args(),
            )
        except InvalidRequestError:
            assert position is not None
            since = max(self.now + lead, old.t0)
            dist = np.linalg.norm(np.asarray(UNIT.xyz) - position, axis=1)
            reach = (since - self.now) * float(UNIT.d) + REACH_TOLERANCE_M
            assert since > old.t_end or dist.min() > reach, ("refused", dist.min(), reach)
            assert _same_held(before, self.air.trajectories())
            return
        if answer.rejoined:
            assert position is not None
            dist = np.linalg.norm(np.asarray(UNIT.xyz) - position, axis=1)
            at = int(answer.trajectory.vertices[0])
            reach = (answer.since - self.now) * float(UNIT.d) + REACH_TOLERANCE_M
            near = [v for v in range(UNIT.n_vertices) if dist[v] <= reach]
            free = [v for v in near if not self.zoned(v, answer.since)] or near
            assert dist[at] <= min(dist[v] for v in free) + 1e-9, (at, free)
            assert free == near or at in free, "rejoined inside a zone with a way around"
            assert dist[at] <= (answer.since - self.now) * float(UNIT.d) + REACH_TOLERANCE_M
        self.take(op, answer, self.now, lead, old)

    def announce(
        self, box_: tuple[float, float, float, float], lead: int, end: int | None
    ) -> None:
        zid = f"z{self.serial}"
        self.serial += 1
        x0, y0, x1, y1 = box_
        zone = square(zid, x0, y0, x1, y1, start=self.now, end=end)
        blocked = blocked_resources(UNIT, zone)
        self.air.add_zone(blocked, start=self.now, end=end)
        self.zones[zid] = [box(x0, y0, x1, y1), self.now + lead, end]
        self.hovers[zid] = (set(blocked.vertices.tolist()), self.now)
        self.batch([zid], lead)

    def batch(self, zids: list[str], lead: int) -> None:
        held = self.air.trajectories()
        done = reroute(self.air, self.flights(), zids, self.now, lead=lead)
        for op in done.order:
            self.take(op, done.answers[op], self.now, lead, held[op])

    def zoned(self, v: int, t: int) -> bool:
        """Whether a zone active at step ``t`` blocks the hover point of ``v``."""
        for zid, (verts, start) in self.hovers.items():
            end = self.zones[zid][2]
            if v in verts and start <= t and (end is None or t < end):
                return True
        return False

    def lift(self, k: int) -> None:
        live = sorted(h.zone_id for h in self.air.zones)
        if not live:
            return
        zid = live[k % len(live)]
        self.air.remove_zone(zid)
        end = self.zones[zid][2]
        self.zones[zid][2] = self.now if end is None else min(end, self.now)

    def lose_link(self, k: int) -> None:
        held = self.air.trajectories()
        live = sorted(op for op in self.histories if op in held)
        if not live:
            return
        op = live[k % len(live)]
        old = held[op]
        args = self.histories[op].replan_args()
        answer = hold_at(
            self.air, self.requests[op], old, self.now, visits=args["visits"],
            version=args["version"],
        )  # fmt: skip
        if answer.changed:
            s = answer.since
            if answer.outcome != "cancelled":
                n = s - old.t0
                assert np.array_equal(answer.trajectory.vertices[: n + 1], old.vertices[: n + 1])
            self.take(op, answer, self.now, 0, old)

    def advance(self, k: int, lead: int) -> None:
        self.now += k
        self.air.advance(self.now)
        held = self.air.trajectories()
        for op in [op for op in self.histories if op not in held]:
            assert all(t < self.now for t in self.steps[op]), f"{op} forgotten while flying"
        before = self.air.trajectories()
        done = retry_holding(self.air, self.flights(), self.now, lead=lead)
        for op in done.order:
            self.take(op, done.answers[op], self.now, lead, before[op])

    # ------------------------------------------------------------------ checks
    def check(self) -> None:
        held = self.air.trajectories()
        for op, h in self.histories.items():
            if op in held:
                assert _same(held[op], h.current.trajectory), f"{op}: not its current version"
            else:
                assert h.status == "cancelled" or all(t < self.now for t in self.steps[op]), op
        at: dict[int, list[tuple[str, int]]] = defaultdict(list)
        for op, steps in self.steps.items():
            for t, r in steps.items():
                if t >= self.now:
                    at[t].append((op, r))
        for t, uses in at.items():
            for i, (a, ra) in enumerate(uses):
                for b, rb in uses[i + 1 :]:
                    assert rb not in CONF[ra], f"{a} and {b} conflict at step {t}"
            used = self.air.in_use(t)
            flown = {r: op for op, r in uses}
            assert {r: o.split("@")[0] for r, o in used.items()} == flown, (t, used, flown)
        for zid, (poly, first, end) in self.zones.items():
            for op, where in self.where.items():
                for t, v in where.items():
                    if t < max(first, self.now) or (end is not None and t >= end):
                        continue
                    nxt = where.get(t + 1)
                    if t not in self.steps[op] or (op, zid, t) in self.exempt:
                        continue
                    if (op, t) in self.off_graph:
                        continue
                    chord = Point(XY[v]) if nxt in (None, v) else LineString([XY[v], XY[nxt]])
                    assert not chord.intersects(poly), f"{op} enters {zid} at step {t}"


def _same(a: Trajectory, b: Trajectory) -> bool:
    return (
        a.t0 == b.t0
        and np.array_equal(a.vertices, b.vertices)
        and np.array_equal(a.ground_flags, b.ground_flags)
    )


def _same_held(a: dict[str, Trajectory], b: dict[str, Trajectory]) -> bool:
    return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)


_V = st.integers(0, UNIT.n_vertices - 1)
_SPAN = 60.0
_box = st.tuples(
    st.floats(-5, _SPAN), st.floats(-5, _SPAN), st.floats(3, 35), st.floats(3, 35)
).map(lambda b: (b[0], b[1], b[0] + b[2], b[1] + b[3]))
_lead = st.sampled_from([1, 2, 3, 10])
_action = st.one_of(
    st.tuples(st.just("plan"), _V, _V, st.integers(0, 4)),
    st.tuples(st.just("zone"), _box, _lead, st.one_of(st.none(), st.integers(5, 40))),
    st.tuples(st.just("lift"), st.integers(0, 9)),
    st.tuples(
        st.just("replan"),
        st.integers(0, 20),
        _lead,
        st.one_of(st.none(), st.sampled_from([0.3, 0.999999, 1.0, 1.5])),
        st.floats(0, 6.3),
    ),
    st.tuples(st.just("lose"), st.integers(0, 20)),
    st.tuples(st.just("advance"), st.integers(1, 4), _lead),
)


def run(actions: list[tuple[Any, ...]]) -> Flown:
    book = Flown()
    for action in actions:
        kind, *args = action
        if kind == "plan":
            book.plan(*args)
        elif kind == "zone":
            b, lead, end = args
            book.announce(b, lead, None if end is None else book.now + end)
        elif kind == "lift":
            book.lift(*args)
        elif kind == "replan":
            book.replan_one(*args)
        elif kind == "lose":
            book.lose_link(*args)
        else:
            book.advance(*args)
        book.check()
    return book


@settings(
    max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow], derandomize=True
)
@given(st.lists(_action, min_size=4, max_size=25))
def test_random_sequences_keep_every_promise_by_the_oracle(actions: list[tuple[Any, ...]]) -> None:
    run([("plan", A, B, 0), ("plan", C, D, 1), ("plan", D, C, 0), *actions])


def test_two_overlapping_zones_at_one_step_and_one_over_every_landing_site() -> None:
    book = run([("plan", a, b, 0) for a, b in [(A, B), (C, D), (D, C), (B, A), (M, node(30, 60))]])
    book.advance(2, 3)
    for b in [(15.0, 15.0, 45.0, 45.0), (25.0, 25.0, 55.0, 55.0)]:
        zid = f"z{book.serial}"
        book.serial += 1
        zone = square(zid, *b, start=book.now)
        book.air.add_zone(blocked_resources(UNIT, zone), start=book.now)
        book.zones[zid] = [box(*b), book.now + 3, None]
    book.batch(list(book.zones), 3)
    book.check()
    # then a zone over all four corners (every landing site of every flight)
    for b in [(-5.0, -5.0, 5.0, 5.0), (55.0, -5.0, 65.0, 5.0), (-5, 55, 5, 65), (55, 55, 65, 65)]:
        book.announce(b, 2, None)  # type: ignore[arg-type]
        book.check()
    for _ in range(6):
        book.advance(1, 2)
        book.check()


def test_a_zone_over_the_drone_and_every_neighbour_makes_it_leave_or_land() -> None:
    book = run([("plan", A, B, 0), ("plan", D, C, 0)])
    book.advance(3, 1)
    tr = book.air.trajectories()["op0"]
    v = int(tr.vertices[book.now + 1 - tr.t0])
    x, y = XY[v]
    book.announce((x - 11, y - 11, x + 11, y + 11), 1, None)
    book.check()
    assert book.histories["op0"].status != "planned" or book.histories["op0"].number == 1


@pytest.mark.parametrize("lead", [0, 11, True])
def test_a_lead_outside_one_to_ten_is_refused(lead: Any) -> None:
    book = run([("plan", A, B, 0)])
    tr = book.air.trajectories()["op0"]
    with pytest.raises(InvalidRequestError):
        replan(book.air, book.requests["op0"], tr, 0, lead=lead)
    with pytest.raises(InvalidRequestError):
        reroute(book.air, book.flights(), [], 0, lead=lead)


def test_replan_at_the_last_step_after_landing_and_twice_at_one_step() -> None:
    book = run([("plan", A, M, 0)])
    tr = book.air.trajectories()["op0"]
    book.now = tr.t_end - 1
    book.air.advance(book.now)
    for _ in range(2):
        book.replan_one(0, 1, None, 0.0)
        book.check()
    book.replan_one(0, 1, 0.3, 0.0)  # off its plan as it lands: refused or rejoined
    book.check()


def _rejoined(lead: int) -> tuple[Flown, str]:
    """op0 off its plan at step 0, rejoined at ``lead`` (its new version starts there)."""
    book = run([("plan", A, B, 0)])
    book.replan_one(0, lead, 1.0, 0.0)
    assert book.histories["op0"].current.trajectory.t0 == lead
    book.check()
    return book, "op0"


def test_a_rejoined_drone_replanned_again_at_the_same_step_is_still_in_the_air() -> None:
    book, op = _rejoined(2)
    # a closure over its destination at the same step: its groups cannot be reached
    x, y = XY[B]
    book.announce((x - 5, y - 5, x + 5, y + 5), 2, None)
    book.check()
    assert book.histories[op].status != "cancelled"
    assert book.air.in_use(0), "the step the drone is flying was released"


def test_a_rejoined_drone_that_loses_its_link_is_not_cancelled_in_the_air() -> None:
    book, op = _rejoined(2)
    book.lose_link(0)
    book.check()
    assert book.histories[op].status != "cancelled"


def test_a_drone_off_its_plan_rejoins_outside_an_active_zone_when_it_can() -> None:
    book = run([("plan", A, B, 0), ("plan", C, D, 1), ("plan", D, C, 0), ("advance", 1, 1)])
    book.announce((5.0, 0.0, 40.0, 20.0), 1, None)
    book.check()
    hold = book.air.zones[0]
    inside = set((hold.resources[hold.resources >= N_E] - N_E).tolist())
    # op1 reported 2.83 m from vertex (40, 20), on the zone's edge; (40, 30) is 7.2 m away
    position = np.array([40.2, 22.82, 0.0])
    old = book.air.trajectories()["op1"]
    answer = replan(
        book.air, book.requests["op1"], old, 1, lead=2, position=position,
        **book.histories["op1"].replan_args(),
    )  # fmt: skip
    book.take("op1", answer, 1, 2, old)
    book.check()
    dist = np.linalg.norm(np.asarray(UNIT.xyz) - position, axis=1)
    free = [v for v in range(UNIT.n_vertices) if v not in inside and dist[v] <= 20.0]
    assert free, "the case needs a vertex outside the zone within reach"
    assert answer.rejoined
    assert int(answer.trajectory.vertices[0]) not in inside, "sent into the zone to rejoin"
