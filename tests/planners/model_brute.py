"""A second brute force, written from MODEL.md alone, to check the project's oracle.

It shares nothing with :mod:`skylanes.planners.bruteforce` or the request helpers: the
constraints are read from ``request.constraints`` here, and the airspace is asked only
``available(resource, t)``; moves follow the unit graph's out-edges. Exhaustive over
``(step, layer, vertex, dwell left, on the ground, clocks)``, step by step: the first step
at which the last group can be claimed is the earliest arrival.

The model, as read here (MODEL.md sections 4 and 5):

* the trajectory starts at ``t0`` at a vertex of group 0: ``t0 = t_s`` under ``paper``
  semantics, any ``t0 >= t_s`` under ``skylanes`` (waiting on the ground before take-off
  is not part of the trajectory). Group 0 is reached at ``t0`` and left after its dwell
  (on the ground);
* each step is a move along a unit edge available at that step, a hover (the hover point
  available), or a step of a ground dwell (no resource);
* a group ``j + 1`` is claimed at a step where the drone stands on one of its vertices,
  its dwell at group ``j`` done; several groups may be claimed at one step;
* ``Deadline(j, d)``: group ``j`` reached by ``d`` (for group 0: the trajectory starts by
  ``d``); ``MaxFlight(i, j, T)``: the arrival at ``j`` minus the arrival at ``i``
  (``paper``) or the departure from ``i`` (``skylanes``) is at most ``T``;
* everything within ``t_s + horizon``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from skylanes.requests import Deadline, Dwell, MaxFlight

if TYPE_CHECKING:
    from skylanes.airspace import Airspace
    from skylanes.requests import GroupRequest


def model_arrival(
    airspace: Airspace, request: GroupRequest, semantics: str, horizon: int
) -> int | None:
    """The earliest arrival at the last group, or ``None`` when no trajectory exists."""
    unit = airspace.unit
    groups = [frozenset(g) for g in request.groups]
    k = len(groups)
    t_s = request.earliest_departure
    t_end = t_s + horizon
    if request.horizon is not None:
        t_end = min(t_end, t_s + request.horizon)
    flights = [c for c in request.constraints if isinstance(c, MaxFlight)]
    due = [10**9] * k
    stay = [0] * k
    on_ground = [True] * k
    for c in request.constraints:
        if isinstance(c, Deadline):
            due[c.group] = min(due[c.group], c.step)
        elif isinstance(c, Dwell):
            stay[c.group] += c.steps
            on_ground[c.group] = on_ground[c.group] and c.ground
    stay[k - 1] = 0
    hover_of = unit.n_edges
    paper = semantics == "paper"

    def clocks_after(clocks: tuple[int, ...], j: int, arrival: int) -> tuple[int, ...]:
        start = arrival if paper else arrival + stay[j]
        return tuple(start if c.start == j else clocks[i] for i, c in enumerate(flights))

    def may_claim(clocks: tuple[int, ...], j: int, t: int) -> bool:
        if t > due[j]:
            return False
        return all(not (c.end == j and t - clocks[i] > c.steps) for i, c in enumerate(flights))

    def dead(layer: int, clocks: tuple[int, ...], t: int) -> bool:
        """A constraint of a group not reached yet can no longer hold at ``t``."""
        if any(t > due[j] for j in range(layer + 1, k)):
            return True
        return any(
            c.start <= layer < c.end and t - clocks[i] > c.steps for i, c in enumerate(flights)
        )

    # state: (layer, vertex, dwell left, on the ground, clocks)
    State = tuple[int, int, int, bool, tuple[int, ...]]
    none = tuple(-(10**9) for _ in flights)
    current: set[State] = set()
    for t in range(t_s, t_end + 1):
        if (t == t_s or not paper) and t <= due[0]:  # start the trajectory now
            for v in groups[0]:
                current.add((0, v, stay[0], True, clocks_after(none, 0, t)))
        # claims within the step, to a fixed point
        todo = list(current)
        while todo:
            layer, v, left, _, clocks = todo.pop()
            j = layer + 1
            if left == 0 and j < k and v in groups[j] and may_claim(clocks, j, t):
                if j == k - 1:
                    return t
                new = (j, v, stay[j], on_ground[j], clocks_after(clocks, j, t))
                if new not in current:
                    current.add(new)
                    todo.append(new)
        if t == t_end:
            break
        nxt: set[State] = set()
        for layer, v, left, ground, clocks in current:
            if left > 0:
                if ground or airspace.available(hover_of + v, t):
                    nxt.add((layer, v, left - 1, ground, clocks))
                continue
            if dead(layer, clocks, t + 1):
                continue
            if airspace.available(hover_of + v, t):
                nxt.add((layer, v, 0, False, clocks))
            for e in unit.out_edges(v).tolist():
                if airspace.available(e, t):
                    nxt.add((layer, int(unit.edge_dst[e]), 0, False, clocks))
        current = nxt
    return None
