"""Random small planning instances drawn wide, for the exactness tests.

Consecutive groups may share vertices (the start group too); up to three overlapping
``MaxFlight`` constraints, dwells at any group that may have one (on the ground at group
0, on the ground or hovering elsewhere), up to two deadlines on any group, two to four
groups, and background traffic of up to 24 random walks of up to 12 steps plus drones
hovering in place. One generator serves hypothesis (``instances``) and plain seeded runs
(``draw_instance`` with a numpy generator), so a scratch comparison over thousands of
instances sees the distribution the suite tests.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import TYPE_CHECKING

import numpy as np
from hypothesis import strategies as st

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.graph import build_unit_graph, load_map
from skylanes.planners import validate_path
from skylanes.requests import Constraint, Deadline, Dwell, GroupRequest, MaxFlight
from skylanes.trajectory import Trajectory

if TYPE_CHECKING:
    from skylanes.graph.unit import UnitGraph

D = 10.0
H = 24  # search horizon of every instance

Pick = Callable[[int, int], int]  # an integer in [lo, hi]


@dataclass(frozen=True)
class Instance:
    """A graph, a hover policy and semantics, background traffic and one request."""

    spec: str
    hover: str
    semantics: str
    traffic: tuple[Trajectory, ...]
    request: GroupRequest

    @property
    def unit(self) -> UnitGraph:
        """The unit graph of ``spec``."""
        return unit_of(self.spec)

    def airspaces(self) -> tuple[Airspace, CompiledAirspace]:
        """A plain and a compiled airspace holding the same background traffic."""
        plain = Airspace(self.unit, hover=self.hover)  # type: ignore[arg-type]
        compiled = CompiledAirspace(self.unit, hover=self.hover)  # type: ignore[arg-type]
        for i, tr in enumerate(self.traffic):
            a = validate_path(plain, f"bg{i}", tr, allocate=True).approved
            assert a == validate_path(compiled, f"bg{i}", tr, allocate=True).approved
        return plain, compiled


@cache
def unit_of(spec: str) -> UnitGraph:
    """The unit graph of a map spec (built once)."""
    return build_unit_graph(load_map(spec), D)


def _walk(unit: UnitGraph, pick: Pick, t0: int, steps: int) -> Trajectory:
    v = pick(0, unit.n_vertices - 1)
    verts = [v]
    for _ in range(steps):
        out = unit.neighbors(v)
        if pick(0, 4) == 0 or out.size == 0:
            verts.append(v)  # hover
        else:
            v = int(out[pick(0, out.size - 1)])
            verts.append(v)
    return Trajectory(t0, verts)


def draw_instance(pick: Pick) -> Instance:
    """One instance, every choice made by ``pick``."""
    rows, cols = pick(1, 3), pick(2, 4)
    spacing = (10, 15, 20)[pick(0, 2)]
    spec = f"grid:{rows}x{cols}:{spacing}"
    unit = unit_of(spec)
    n = unit.n_vertices
    hover = ("free", "reserved")[pick(0, 1)]
    semantics = ("paper", "skylanes")[pick(0, 1)]
    k = pick(2, 4)
    groups: list[tuple[int, ...]] = []
    for _ in range(k):
        size = pick(1, 3)
        share = bool(groups) and pick(0, 2) == 0  # a vertex of the previous group
        g = [groups[-1][pick(0, len(groups[-1]) - 1)]] if share else []
        while len(g) < size:
            g.append(pick(0, n - 1))
        groups.append(tuple(dict.fromkeys(g)))
    t_s = pick(0, 4)
    constraints: list[Constraint] = []
    for _ in range(pick(0, 3)):
        a = pick(0, k - 2)
        constraints.append(MaxFlight(a, pick(a + 1, k - 1), pick(0, 14)))
    constraints.extend(Deadline(pick(0, k - 1), t_s + pick(0, 16)) for _ in range(pick(0, 2)))
    for g in range(k - 1):
        if pick(0, 2) == 0:
            ground = g == 0 or pick(0, 1) == 1
            constraints.append(Dwell(g, pick(1, 3), ground=ground))
    request = GroupRequest(tuple(groups), t_s, tuple(constraints), "x", H)
    traffic: list[Trajectory] = [
        _walk(unit, pick, pick(0, 12), pick(1, 12)) for _ in range(pick(0, 24))
    ]
    for _ in range(pick(0, 2)):  # a drone hovering in place
        v = pick(0, n - 1)
        traffic.append(Trajectory(pick(0, 8), [v] * pick(2, 8)))
    return Instance(spec, hover, semantics, tuple(traffic), request)


@st.composite
def drawn(draw: st.DrawFn) -> Instance:
    """Hypothesis strategy over :func:`draw_instance`, every choice a hypothesis draw."""
    return draw_instance(lambda lo, hi: draw(st.integers(lo, hi)))


def instances() -> st.SearchStrategy[Instance]:
    """Instances from seeds (the distribution of :func:`seeded`) and from hypothesis draws.

    Hypothesis draws lean to small values (few walks, few constraints), which is good for
    shrinking but rarely makes the crowded cases where planners go wrong; three examples
    in four come from numpy seeds instead, the distribution ``brute_compare.py`` counts.
    """
    seeds = st.integers(0, 2**32 - 1).map(seeded)
    return st.one_of(seeds, seeds, seeds, drawn())


def seeded(seed: int) -> Instance:
    """The instance of a numpy seed (for plain loops over thousands)."""
    rng = np.random.default_rng(seed)
    return draw_instance(lambda lo, hi: int(rng.integers(lo, hi + 1)))
