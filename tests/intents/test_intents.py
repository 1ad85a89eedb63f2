"""Operational intents: containment checked by an independent oracle, F3548's types and limits."""

from __future__ import annotations

import datetime as dt
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from skylanes.errors import EndedIntentError, MapFormatError, ParameterError
from skylanes.graph import build_unit_graph, load_map
from skylanes.intents import (
    MAX_VERTICES,
    IntentConfig,
    IntentState,
    entity_id,
    envelope,
    intent_from_envelope,
    intent_status,
    operational_intent,
    schedule_intents,
)
from skylanes.plans import Plan
from skylanes.trajectory import Trajectory
from tests.intents import _oracle

EPOCH = dt.datetime(2026, 3, 1, 12, 0, tzinfo=dt.UTC)
UTM = "EPSG:32617"  # Miami's zone
ORIGIN = np.array([580_000.0, 2_850_000.0, 0.0])


def _check(intent, xyz, t0, *, d, crs, config, per_step=13, rng=None, which="volumes"):
    """The oracle's verdict on one intent: every sample held, within the vertex limit."""
    parsed = _oracle.parse(intent)
    vols = _oracle.volumes(parsed, crs, config.epoch, which=which)
    assert sum(v.vertices for v in vols) <= config.max_vertices <= MAX_VERTICES
    tau, pos = _oracle.samples(np.asarray(xyz, dtype=float), t0, per_step, rng)
    missed = _oracle.uncovered(
        vols,
        tau,
        pos,
        margin=d / 2,
        step_s=config.step_s,
        offset=config.altitude_offset_m,
    )
    assert missed.size == 0, f"{missed.size} samples outside, first at step {tau[missed[0]]}"
    ref = parsed.reference
    first = min(v.start_s for v in vols)
    last = max(v.end_s for v in vols)
    assert (ref.time_start.value.datetime - config.epoch).total_seconds() == first
    assert (ref.time_end.value.datetime - config.epoch).total_seconds() == last
    return parsed, vols


# -- random trajectories, as positions -------------------------------------------------
@st.composite
def walks(draw, max_steps=60, d=10.0):
    """A start and steps of at most ``d``: hovers, moves in any direction, climbs."""
    n = draw(st.integers(0, max_steps))
    z0 = draw(st.sampled_from([0.0, 30.0, 60.0]))
    start = ORIGIN + np.array([draw(st.floats(-500, 500)), draw(st.floats(-500, 500)), z0])
    pos = [start]
    for _ in range(n):
        kind = draw(st.sampled_from(["hover", "move", "move", "move", "climb"]))
        if kind == "hover":
            pos.append(pos[-1].copy())
            continue
        length = draw(st.floats(0.1, d))
        if kind == "climb":
            pos.append(pos[-1] + [0, 0, draw(st.sampled_from([-length, length]))])
            continue
        ang = draw(st.floats(0, 2 * math.pi))
        dz = draw(st.sampled_from([0.0, 0.0, 1.0, -1.0])) * draw(st.floats(0, 1)) * length
        horiz = math.sqrt(max(length**2 - dz**2, 0.0))
        pos.append(pos[-1] + [horiz * math.cos(ang), horiz * math.sin(ang), dz])
    return np.array(pos)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    xyz=walks(),
    t0=st.integers(0, 5000),
    d=st.sampled_from([5.0, 10.0, 20.0]),
    step_s=st.sampled_from([1.0, 0.5, 0.3, 2.0]),
    offset=st.floats(-40, 40),
    substeps=st.integers(1, 8),
    seed=st.integers(0, 2**32 - 1),
)
def test_random_trajectories_are_contained(xyz, t0, d, step_s, offset, substeps, seed):
    config = IntentConfig(
        EPOCH, step_s=step_s, altitude_offset_m=offset, max_substeps=substeps, crs=UTM
    )
    env = envelope(xyz, t0, d / 2, max_substeps=substeps)
    intent = intent_from_envelope("op", env, crs=UTM, config=config)
    rng = np.random.default_rng(seed)
    _check(intent, xyz, t0, d=d, crs=UTM, config=config, rng=rng)
    assert env.ratio >= 1.0  # nothing holds the drone's disk tighter than the disk


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    xyz=walks(max_steps=120),
    budget=st.integers(100, 400),
    seed=st.integers(0, 2**32 - 1),
)
def test_random_trajectories_within_a_small_budget_are_contained(xyz, budget, seed):
    """A budget that forces several steps per volume (the coarse cut) still contains."""
    config = IntentConfig(EPOCH, max_vertices=budget, crs=UTM)
    try:
        env = envelope(xyz, 7, 5.0, max_vertices=budget)
    except ParameterError:  # not even one volume per run fits: refused, never overspent
        assume(False)
    assert env.n_vertices <= budget
    intent = intent_from_envelope("op", env, crs=UTM, config=config)
    _check(intent, xyz, 7, d=10.0, crs=UTM, config=config, rng=np.random.default_rng(seed))


# -- random walks on a flight graph, through operational_intent ------------------------
@st.composite
def graph_walks(draw, unit, max_steps=80):
    v = draw(st.integers(0, unit.n_vertices - 1))
    verts, ground = [v], []
    for _ in range(draw(st.integers(0, max_steps))):
        out = unit.out_edge[unit.out_ptr[v] : unit.out_ptr[v + 1]]
        kind = draw(st.sampled_from(["move", "move", "move", "hover", "ground"]))
        if kind == "move" and out.size:
            v = int(unit.edge_dst[draw(st.sampled_from(out.tolist()))])
        ground.append(kind == "ground")
        verts.append(v)
    moving = np.array(verts[:-1]) != np.array(verts[1:])
    ground = (np.array(ground, dtype=bool) & ~moving).tolist()
    return Trajectory(draw(st.integers(0, 3000)), verts, ground)


def test_walks_on_the_flight_graph_are_contained(small_unit):
    @settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow])
    @given(tr=graph_walks(small_unit), seed=st.integers(0, 2**32 - 1))
    def inner(tr, seed):
        config = IntentConfig(EPOCH, altitude_offset_m=-25.0)
        intent = operational_intent(Plan("walk", tr), small_unit, config)
        xyz = small_unit.xyz[tr.vertices]
        rng = np.random.default_rng(seed)
        _check(intent, xyz, tr.t0, d=small_unit.d, crs=small_unit.crs, config=config, rng=rng)

    inner()


def test_the_oracle_sees_a_volume_that_misses_the_drone(small_unit):
    """The oracle fails when the volumes are made for the margin minus 2 cm, or shifted."""
    tr = Trajectory(0, [0, *small_unit.edge_dst[small_unit.out_edge[:1]].tolist()])
    xyz = small_unit.xyz[tr.vertices]
    config = IntentConfig(EPOCH)
    crs = small_unit.crs
    tight = envelope(xyz, 0, small_unit.d / 2 - 0.02)
    with pytest.raises(AssertionError, match="samples outside"):
        _check(
            intent_from_envelope("x", tight, crs=crs, config=config),
            xyz,
            0,
            d=10,
            crs=crs,
            config=config,
        )
    later = IntentConfig(EPOCH + dt.timedelta(seconds=0.1))
    env = envelope(xyz, 0, small_unit.d / 2)
    with pytest.raises(AssertionError, match="samples outside"):
        _check(
            intent_from_envelope("x", env, crs=crs, config=later),
            xyz,
            0,
            d=10,
            crs=crs,
            config=config,
        )
    high = IntentConfig(EPOCH, altitude_offset_m=0.5)
    with pytest.raises(AssertionError, match="samples outside"):
        _check(
            intent_from_envelope("x", env, crs=crs, config=high),
            xyz,
            0,
            d=10,
            crs=crs,
            config=config,
        )


# -- the vertex limit on a long trajectory ---------------------------------------------
def test_a_long_trajectory_keeps_to_the_vertex_limit(small_unit):
    rng = np.random.default_rng(7)
    v, verts = 0, [0]
    for _ in range(4000):
        out = small_unit.out_edge[small_unit.out_ptr[v] : small_unit.out_ptr[v + 1]]
        v = int(small_unit.edge_dst[rng.choice(out)]) if rng.random() < 0.9 else v
        verts.append(v)
    tr = Trajectory(100, verts)
    config = IntentConfig(EPOCH)
    intent = operational_intent(Plan("long", tr), small_unit, config)
    _, vols = _check(
        intent,
        small_unit.xyz[tr.vertices],
        100,
        d=10,
        crs=small_unit.crs,
        config=config,
        per_step=3,
    )
    total = sum(v.vertices for v in vols)
    assert 0.5 * MAX_VERTICES < total <= MAX_VERTICES  # the budget is used, not overspent
    # more steps than one volume per step allows: several steps per volume
    assert len(vols) < tr.n_steps


def test_a_short_flight_uses_the_finest_cut():
    xyz = ORIGIN + np.array([[0, 0, 0], [10, 0, 0], [20, 0, 0], [20, 0, 0], [20, 10, 0]])
    env = envelope(xyz, 0, 5.0)
    assert env.pieces_per_step == 8
    assert env.n_vertices <= MAX_VERTICES
    # finer cuts are tighter
    ratios = [envelope(xyz, 0, 5.0, max_substeps=k).ratio for k in (1, 2, 4, 8)]
    assert ratios == sorted(ratios, reverse=True)
    assert 1.0 < ratios[-1] < 1.3 < 1.9 < ratios[0]


# -- states, versions, OVNs -------------------------------------------------------------
@pytest.mark.parametrize(
    ("state", "api", "nominal", "off_nominal"),
    [
        ("accepted", "Accepted", True, False),
        ("activated", "Activated", True, False),
        ("nonconforming", "Nonconforming", True, True),
        ("contingent", "Contingent", False, True),
    ],
)
def test_states_fill_the_volumes_as_f3548_asks(small_unit, state, api, nominal, off_nominal):
    tr = Trajectory(0, [0, *small_unit.edge_dst[small_unit.out_edge[:1]].tolist()])
    config = IntentConfig(EPOCH)
    eid = entity_id("op", config.manager)
    status = intent_status(eid, 3, state)
    intent = _oracle.parse(
        operational_intent(Plan("op", tr), small_unit, config, status=status, priority=7)
    )
    assert intent.reference.state.value == api
    assert intent.reference.version == 4
    assert intent.reference.ovn == status.ovn
    assert intent.reference.id == eid
    assert intent.details.priority == 7
    assert bool(intent.details.volumes) is nominal
    assert bool(intent.details.off_nominal_volumes) is off_nominal
    which = "volumes" if nominal else "off_nominal_volumes"
    _check(
        intent,
        small_unit.xyz[tr.vertices],
        0,
        d=10,
        crs=small_unit.crs,
        config=config,
        which=which,
    )


def test_an_ended_operation_has_no_intent(small_unit):
    tr = Trajectory(0, [0, 0])
    config = IntentConfig(EPOCH)
    status = intent_status(entity_id("op", "skylanes"), 5, "ended")
    assert status.state is IntentState.ENDED
    assert status.api_state is None
    with pytest.raises(EndedIntentError, match="has ended"):
        operational_intent(Plan("op", tr), small_unit, config, status=status)


def test_ovn_changes_with_version_and_state_and_ids_are_stable():
    eid = entity_id("op", "skylanes")
    ovns = {intent_status(eid, v, s).ovn for v in range(4) for s in ("accepted", "activated")}
    assert len(ovns) == 8
    assert all(16 <= len(o) <= 128 for o in ovns)
    assert intent_status(eid, 2, "Activated") == intent_status(eid, 2, IntentState.ACTIVATED)
    assert intent_status(eid, 0, "accepted", ovn="x" * 20).ovn == "x" * 20
    assert entity_id("op", "skylanes") == eid != entity_id("op2", "skylanes")
    assert eid[14] == "4" and eid[19] in "89ab"


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"version": -1}, "non-negative"),
        ({"version": True}, "non-negative"),
        ({"state": "flying"}, "unknown operation state"),
        ({"ovn": "short"}, "16 to 128"),
    ],
)
def test_intent_status_refuses(kwargs, match):
    args = {"version": 0, "state": "accepted"} | kwargs
    ovn = args.pop("ovn", None)
    with pytest.raises(ParameterError, match=match):
        intent_status("e", args["version"], args["state"], ovn=ovn)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"epoch": "yesterday"}, "ISO 8601"),
        ({"epoch": 5}, "datetime or an ISO 8601"),
        ({"step_s": 0.0}, "positive"),
        ({"step_s": math.nan}, "positive"),
        ({"altitude_offset_m": math.inf}, "finite"),
        ({"manager": ""}, "manager"),
        ({"uss_base_url": "ftp://x"}, "base URL"),
        ({"uss_base_url": "https://uss.example/"}, "trailing"),
        ({"max_vertices": 10_001}, "F3548"),
        ({"max_vertices": 8}, "between 16"),
        ({"max_substeps": 0}, "at least 1"),
    ],
)
def test_intent_config_refuses(kwargs, match):
    args = {"epoch": EPOCH} | kwargs
    with pytest.raises(ParameterError, match=match):
        IntentConfig(**args)


def test_a_graph_without_crs_needs_one():
    unit = build_unit_graph(load_map("grid:2x2:20"), d=10)
    with pytest.raises(MapFormatError, match="CRS"):
        operational_intent(Plan("a", Trajectory(0, [0, 1])), unit, IntentConfig(EPOCH))


def test_the_altitude_offset_shifts_every_bound(small_unit):
    tr = Trajectory(0, [0, 0, 0])
    low = operational_intent(Plan("a", tr), small_unit, IntentConfig(EPOCH))
    high = operational_intent(
        Plan("a", tr), small_unit, IntentConfig(EPOCH, altitude_offset_m=42.5)
    )
    for a, b in zip(low.details.volumes, high.details.volumes, strict=True):
        assert b.volume.altitude_lower.value - a.volume.altitude_lower.value == pytest.approx(42.5)
        assert b.volume.altitude_upper.value - a.volume.altitude_upper.value == pytest.approx(42.5)
    # the graph is 2D: z = 0, so the bounds are the offset minus and plus d / 2
    first = high.details.volumes[0].volume
    assert first.altitude_lower.value == pytest.approx(42.5 - 5.01)
    assert first.altitude_upper.value == pytest.approx(42.5 + 5.01)


def test_envelope_refuses_bad_input():
    with pytest.raises(ParameterError, match="shape"):
        envelope([[0, 0]], 0, 5.0)
    with pytest.raises(ParameterError, match="finite"):
        envelope([[0, 0, math.nan]], 0, 5.0)
    with pytest.raises(ParameterError, match="margin"):
        envelope([[0, 0, 0]], 0, 0.0)
    with pytest.raises(ParameterError, match="max_vertices"):
        envelope([[0, 0, 0]], 0, 5.0, max_vertices=10)
    # alternate hovers and moves: more runs than 16 vertices can hold
    xyz = np.repeat(np.arange(10.0)[:, None] * [10, 0, 0], 2, axis=0)
    with pytest.raises(ParameterError, match="cannot be enclosed"):
        envelope(xyz, 0, 5.0, max_vertices=16)


def test_a_single_position_gets_one_step():
    env = envelope([[1.0, 2.0, 3.0]], 4, 5.0)
    assert (env.t_start, env.t_end, len(env.volumes)) == (4.0, 5.0, 1)


# -- a simulation's schedule -------------------------------------------------------------
def test_a_simulation_schedule_is_contained(small_unit, small_simulation):
    from skylanes.schedule import schedule_table

    res = small_simulation
    assert len(res.trajectories) >= 5
    table = schedule_table(small_unit, res.trajectories)
    config = IntentConfig(EPOCH, altitude_offset_m=30.0)
    found = schedule_intents(table, d=small_unit.d, crs=small_unit.crs, config=config)
    assert [f.operation_id for f in found] == sorted(res.trajectories)
    for f in found:
        tr = res.trajectories[f.operation_id]
        body = f.to_dict()
        assert set(body) == {"operation_id", "operational_intent"}
        assert set(body["operational_intent"]) == {"reference", "details"}
        _check(
            body["operational_intent"],
            small_unit.xyz[tr.vertices],
            tr.t0,
            d=10,
            crs=small_unit.crs,
            config=config,
            per_step=7,
        )
        # the same as the library's answer for the operation
        direct = operational_intent(Plan(f.operation_id, tr), small_unit, config)
        assert _oracle.parse(direct) == _oracle.parse(body["operational_intent"])


def test_what_the_budget_leaves_refines_steps_spread_over_the_flight():
    ang = np.repeat(np.random.default_rng(1).uniform(0, 2 * math.pi, 30), 10)
    steps = np.column_stack([10 * np.cos(ang), 10 * np.sin(ang), np.zeros(300)])
    xyz = ORIGIN + np.vstack([[0.0, 0.0, 0.0], np.cumsum(steps, axis=0)])
    env = envelope(xyz, 0, 5.0)
    assert MAX_VERTICES - (4 * env.quad_segs + 2) < env.n_vertices <= MAX_VERTICES
    m = math.floor(env.pieces_per_step)
    assert m < env.pieces_per_step < m + 1
    starts = np.array([math.floor(v.t_start) for v in env.volumes])
    counts = np.bincount(starts, minlength=300)
    assert set(counts.tolist()) == {m, m + 1}
    assert all((part == m + 1).any() for part in np.array_split(counts, 10))
    config = IntentConfig(EPOCH, crs=UTM)
    intent = intent_from_envelope("op", env, crs=UTM, config=config)
    _check(intent, xyz, 0, d=10.0, crs=UTM, config=config, per_step=5)
