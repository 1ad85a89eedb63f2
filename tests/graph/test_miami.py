"""The flight graph of the shared downtown Miami extract (skipped without ../shared)."""

from __future__ import annotations

import numpy as np

from skylanes.graph import _reference, build_unit_graph, load_map
from tests.conftest import MIAMI_BZ2, needs_shared
from tests.graph.test_conflicts_property import csr_pairs

pytestmark = needs_shared


def test_miami_patch_conflicts_equal_brute_force():
    # a ~250 m x 250 m patch around Flagler Street and a motorway ramp
    spatial = load_map(MIAMI_BZ2, bbox=(-80.1960, 25.7720, -80.1935, 25.7742))
    unit = build_unit_graph(spatial, 10)
    assert unit.n_edges > 100
    assert csr_pairs(unit) == _reference.brute_force_conflicts(unit)


def test_miami_invariants():
    unit = build_unit_graph(load_map(MIAMI_BZ2, crop_to_bounds=True), 10)
    assert (unit.edge_length <= 10 + 1e-6).all()
    assert (unit.edge_length > 1e-6).all()
    # every street segment of arc length L gives ceil(L / d) pieces (d along the polyline,
    # one shorter remainder); chords across polyline bends are shorter than d
    spatial = load_map(MIAMI_BZ2, crop_to_bounds=True)
    pieces = np.bincount(unit.edge_spatial[0::2], minlength=spatial.n_edges)
    assert np.array_equal(pieces, np.ceil((spatial.edge_lengths() - 1e-6) / 10).astype(int))
    # symmetric CSR
    rows = np.repeat(np.arange(unit.n_resources), np.diff(unit.conflict_ptr))
    fwd = rows * unit.n_resources + unit.conflict_idx
    bwd = unit.conflict_idx.astype(np.int64) * unit.n_resources + rows
    assert np.array_equal(np.sort(fwd), np.sort(bwd))
    # most consecutive straight pieces are exempt: an edge conflicts with few others
    assert np.diff(unit.conflict_ptr[: unit.n_edges + 1]).mean() < 15


def test_random_traffic_on_a_miami_patch_keeps_separation():
    from skylanes.airspace import Airspace
    from skylanes.planners import validate_path
    from skylanes.schedule import schedule_table
    from skylanes.verify import check_separation
    from tests.airspace.test_airspace import random_walk

    unit = build_unit_graph(load_map(MIAMI_BZ2, bbox=(-80.1960, 25.7720, -80.1935, 25.7742)), 10)
    rng = np.random.default_rng(7)
    for hover in ("reserved", "free"):
        air = Airspace(unit, hover=hover)
        approved = {}
        for k in range(400):
            tr = random_walk(unit, rng, int(rng.integers(0, 20)), int(rng.integers(3, 30)))
            if validate_path(air, f"op{k}", tr, allocate=True).approved:
                approved[f"op{k}"] = tr
        assert len(approved) > 50
        report = check_separation(schedule_table(unit, approved), d=10)
        if hover == "reserved":
            assert report.violations == 0, report.examples
        else:
            assert report.violations == report.violations_with_hover
