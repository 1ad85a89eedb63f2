"""A peer's priority, read from its intent's details: what a request may plan through.

A request of priority ``p`` may be planned through a peer's Accepted intent of a priority
below ``p`` (F3548 lets a higher priority conflict with lower ones; skylanes' own rule
for its operations is the same), never through one of ``p`` or more, nor through an
Activated one, whatever its priority.
"""

from __future__ import annotations

from typing import Any

import pytest
from sqlalchemy import select

from skylanes.service.db import OperatorRow, make_engine, make_sessionmaker
from skylanes.trajectory import Trajectory
from tests.service.helpers import separation_violations

from .conftest import ROUTE, UNIT, node, notify, peer_intent

T0 = 30


def _allow(db_url: str, name: str, max_priority: int) -> None:
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            row = s.scalars(select(OperatorRow).where(OperatorRow.name == name)).one()
            row.max_priority = max_priority
            s.commit()
    finally:
        engine.dispose()


def _street(priority: int) -> dict[str, Any]:
    """West to east along y = 40 from step 30: the peer's route, at the peer's time."""
    return {
        "waypoint_groups": [[node(0, 40)], [node(120, 40)]],
        "earliest_departure": T0,
        "priority": priority,
    }


def _flown(body: dict[str, Any]) -> Trajectory:
    tr = body["trajectory"]
    return Trajectory(tr["departure"]["step"], tr["vertices"], tr["ground"])


@pytest.mark.parametrize(
    ("peer_priority", "peer_state", "ours", "through"),
    [
        (10, "accepted", 50, True),  # a lower, accepted intent: planned through
        (0, "accepted", 1, True),
        (50, "accepted", 50, False),  # equal: blocks
        (60, "accepted", 50, False),  # higher: blocks
        (10, "activated", 50, False),  # a drone of the peer in the air: blocks
        (10, "accepted", 0, False),  # priority 0 never plans through anything
    ],
)
def test_a_request_plans_through_a_peer_only_below_its_priority(
    uss, db_url, peer_priority, peer_state, ours, through
):
    _allow(db_url, "alice", 100)
    _, body = peer_intent("p1", T0, ROUTE, priority=peer_priority, state=peer_state)
    assert notify(uss, body).status_code == 204
    r = uss.client.post("/v1/operations", json=_street(ours), headers=uss.as_("alice"))
    assert r.status_code == 201, r.text
    flown = _flown(r.json())
    peer = Trajectory(T0, ROUTE)
    same = (flown.t0, flown.vertices.tolist()) == (peer.t0, peer.vertices.tolist())
    assert same is through
    assert (separation_violations(UNIT, {"ours": flown, "peer": peer}) > 0) is through


def test_a_peer_intent_whose_priority_rises_blocks_again(uss, db_url):
    _allow(db_url, "alice", 100)
    _, low = peer_intent("p1", T0, ROUTE, priority=10)
    assert notify(uss, low).status_code == 204
    _, high = peer_intent("p1", T0, ROUTE, priority=90, version=1)
    assert notify(uss, high).status_code == 204
    r = uss.client.post("/v1/operations", json=_street(50), headers=uss.as_("alice"))
    assert r.status_code == 201, r.text
    peer = Trajectory(T0, ROUTE)
    assert separation_violations(UNIT, {"ours": _flown(r.json()), "peer": peer}) == 0
