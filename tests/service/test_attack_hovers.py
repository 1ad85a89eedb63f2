"""A service under long hovers: decided while a search runs, then checked from outside.

Alice hovers thousands of steps on one vertex; while a search holds the airspace, Bob
asks for a waypoint-group flight with a long hovering dwell next to her, then one far
ahead on her very vertex. Every trajectory answered 201 must then be refused to anyone
else, no two live operations may use conflicting resources at one step (read off the
unit graph's conflict sets), and a restart must rebuild exactly what is stored.
"""

from __future__ import annotations

from typing import Any

from skylanes.airspace import _blockstore
from skylanes.trajectory import Trajectory
from tests.airspace.test_attack_holds import resources_of, separated

from .test_faults import Uss, _live, _path, _promise_holds, started  # noqa: F401

HOVER = 3000


def _dwell(vertex: int, after: int, steps: int) -> dict[str, Any]:
    return {
        "waypoint_groups": [[1], [vertex], [15]],
        "earliest_departure": after,
        "constraints": [{"type": "dwell", "group": 1, "steps": steps, "ground": False}],
        "horizon_steps": HOVER + steps + 200,
    }


def test_hovers_decided_during_a_search_are_never_given_twice(
    started: tuple[Uss, Any],  # noqa: F811
    db_url: str,
    grid_unit: Any,
    monkeypatch,
):
    uss, clock = started
    monkeypatch.setattr(_blockstore, "_RESERVE_MAX", 1 << 22)
    hover = {"path": {"departure": 15, "vertices": [0] * (HOVER + 1)}}
    r = uss.post("alice", hover)
    assert r.status_code == 201, r.text
    alice = r.json()
    with uss.state.lock.shared():  # a search runs meanwhile: both go into the overlay
        near = uss.post("bob", _dwell(1, 20, 500))
        far = uss.post("bob", _dwell(0, 15 + HOVER + 5, HOVER // 2))
        assert near.status_code == 201, near.text
        assert far.status_code == 201, far.text
    victims = [alice, near.json(), far.json()]
    for victim in victims:  # each exact trajectory is taken, before and after applying
        for _ in range(2):
            again = uss.post("carol", _path(victim))
            assert again.status_code == 409, again.text
    shifted = {"path": {"departure": 16, "vertices": [0] * 50}}  # inside Alice's hover
    assert uss.post("carol", shifted).status_code == 409
    rows = _live(db_url)
    held = {r.id: resources_of(grid_unit, Trajectory(r.t0, r.vertices, r.ground)) for r in rows}
    assert {v["id"] for v in victims} <= set(held)
    assert separated(grid_unit, held) > 0  # (pairs of operations at one step, compared)
    assert _promise_holds(db_url, grid_unit, clock, uss) == len(rows)
