"""The screen of new trajectories against the changes of other servers, against the airspace."""

from __future__ import annotations

import numpy as np
import pytest

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.graph import build_unit_graph, load_map
from skylanes.service._replica import blocked_claims
from skylanes.trajectory import Trajectory

UNIT = build_unit_graph(load_map("grid:3x3:20"), d=10.0)


def _walk(rng: np.random.Generator, t0: int, steps: int) -> Trajectory:
    """A random trajectory: each step a unit edge out of the vertex, or a hover."""
    u = int(rng.integers(UNIT.n_vertices))
    verts = [u]
    for _ in range(steps):
        out = UNIT.out_edge[UNIT.out_ptr[u] : UNIT.out_ptr[u + 1]]
        if rng.random() < 0.2 or out.size == 0:
            verts.append(u)  # (a hover)
            continue
        u = int(UNIT.edge_dst[int(rng.choice(out))])
        verts.append(u)
    return Trajectory(t0, verts)


@pytest.mark.parametrize("hover", ["reserved", "free"])
def test_the_screen_flags_exactly_the_claims_the_airspace_refuses(hover):
    rng = np.random.default_rng(7)
    air = CompiledAirspace(UNIT, hover=hover)
    flagged = refused = 0
    for _ in range(300):
        held = []
        scratch = Airspace(UNIT, hover=hover, now=0)
        for i in range(int(rng.integers(1, 4))):
            tr = _walk(rng, int(rng.integers(0, 6)), int(rng.integers(1, 8)))
            if scratch.try_allocate(f"h{i}", tr):  # (held ones never conflict)
                held.append((f"h{i}", tr))
        claims = [(f"c{j}", _walk(rng, int(rng.integers(0, 6)), 6)) for j in range(3)]
        screened = {op for op, _ in blocked_claims(air, held, claims)}
        truth = {op for op, tr in claims if scratch.first_conflict(tr) is not None}
        assert screened == truth
        flagged += len(screened)
        refused += len(claims) - len(truth)
    assert flagged and refused  # (both outcomes drawn)
