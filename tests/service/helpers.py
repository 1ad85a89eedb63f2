"""Small helpers shared by the service tests."""

from __future__ import annotations

from collections import deque
from typing import TYPE_CHECKING, Any

from skylanes.schedule import schedule_table
from skylanes.trajectory import Trajectory
from skylanes.verify import check_separation

if TYPE_CHECKING:
    import pandas as pd


def unit_path(unit: Any, a: int, b: int) -> list[int]:
    """A shortest unit-edge path from ``a`` to ``b`` (BFS)."""
    prev = {a: a}
    queue = deque([a])
    while queue:
        u = queue.popleft()
        if u == b:
            break
        for e in unit.out_edge[unit.out_ptr[u] : unit.out_ptr[u + 1]].tolist():
            v = int(unit.edge_dst[e])
            if v not in prev:
                prev[v] = u
                queue.append(v)
    path = [b]
    while path[-1] != a:
        path.append(prev[path[-1]])
    return path[::-1]


def trajectories_of(ops: list[dict[str, Any]]) -> dict[str, Trajectory]:
    """Trajectories of operations as the API returns them."""
    return {
        o["id"]: Trajectory(
            o["trajectory"]["departure"]["step"],
            o["trajectory"]["vertices"],
            o["trajectory"]["ground"],
        )
        for o in ops
    }


def separation_violations(unit: Any, trajectories: dict[str, Trajectory]) -> int:
    """Every violation of the independent separation check, hovering or not."""
    if not trajectories:
        return 0
    table: pd.DataFrame = schedule_table(unit, trajectories)
    return int(check_separation(table, d=unit.d).violations)
