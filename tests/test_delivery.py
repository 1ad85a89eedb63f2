"""UAS-ECDS deliveries: the four cases, chargers, battery accounting (paper Section IV-D)."""

from __future__ import annotations

import dataclasses
import json

import pytest

from skylanes.airspace import Airspace, CompiledAirspace
from skylanes.delivery import (
    DeliveryRequest,
    delivery_cases,
    place_chargers,
    plan_delivery,
    sample_warehouses,
)
from skylanes.errors import InvalidRequestError, ParameterError
from skylanes.graph import build_unit_graph, load_map, spatial_graph_from_segments
from skylanes.planners import utm_compute_path
from skylanes.planners.fast import fast_plan
from skylanes.schedule import schedule_table
from skylanes.verify import check_plan, check_separation

H, CHARGE = 15, 2


def line(n: int):
    """Unit vertices 0..n every 10 m on a straight street: vertex i is i steps from 0."""
    pts = [(10.0 * i, 0.0) for i in range(n + 1)]
    return build_unit_graph(spatial_graph_from_segments(pts, [(i, i + 1) for i in range(n)]), 10)


def fast(air, req):
    return fast_plan(air, req, semantics="skylanes")


def delivery(client, ws, wf, chargers=(), t_s=0, op="d"):
    return DeliveryRequest(client, ws, wf, chargers, t_s, 200, 400, H, CHARGE, op)


@pytest.mark.parametrize(
    ("n", "req", "case"),
    [
        (10, delivery(5, (0,), (0,)), 1),  # 10 steps round trip: no charger needed
        (10, delivery(8, (0,), (0,), (10,)), 2),  # 0 -> 8 -> charge at 10 -> 0
        (18, delivery(12, (0,), (0, 18), (6,)), 3),  # 0 -> charge at 6 -> 12 -> 18
        (28, delivery(14, (0,), (0, 28), (7, 21)), 4),  # 0 -> 7 -> 14 -> 21 -> 28
    ],
)
@pytest.mark.parametrize("planner", ["fast", "paper"])
def test_each_case_is_the_first_feasible(n, req, case, planner):
    unit = line(n)
    air = CompiledAirspace(unit) if planner == "fast" else Airspace(unit)
    plan = fast if planner == "fast" else utm_compute_path
    if planner == "paper":
        # paper semantics measure battery between arrivals: the charge itself would count
        # against the next leg (case 4 then needs 16 > 15 steps), so charge instantly
        req = dataclasses.replace(req, charge_time=0)
    result = plan_delivery(air, req, plan, allocate=True)
    assert result.approved
    assert result.case == case
    assert result.tried[-1] == case
    assert (1 in result.tried) == (case == 1 or (n == 10 and req.client == 5))
    group_request = dict(delivery_cases(req))[case]
    semantics = "skylanes" if planner == "fast" else "paper"
    assert check_plan(group_request, result.answer, semantics=semantics) == []


def test_a_charger_makes_an_infeasible_delivery_feasible():
    unit = line(10)
    without = plan_delivery(CompiledAirspace(unit), delivery(8, (0,), (0,)), fast, allocate=True)
    assert not without.approved
    assert without.case is None
    assert "no case applies" in without.answer.message
    with_charger = plan_delivery(
        CompiledAirspace(unit), delivery(8, (0,), (0,), (10,)), fast, allocate=True
    )
    assert with_charger.case == 2


def test_battery_accounting_at_the_charger():
    unit = line(10)
    result = plan_delivery(
        CompiledAirspace(unit), delivery(8, (0,), (0,), (10,)), fast, allocate=True
    )
    start, _client, charger, end = result.answer.visits
    assert charger.vertex == 10
    assert charger.departure - charger.arrival == CHARGE  # charging on the ground
    tr = result.answer.trajectory
    i = charger.arrival - tr.t0
    assert tr.ground_flags[i : i + CHARGE].all()
    assert charger.arrival - start.departure <= H  # battery before the charge
    assert end.arrival - charger.departure <= H  # a full battery after it
    assert end.arrival - start.departure > H  # the whole trip needs the charge


def test_deliveries_keep_separation():
    unit = build_unit_graph(load_map("grid:4x4:30"), 10)
    air = CompiledAirspace(unit)
    chargers = place_chargers(unit, 3, seed=1)
    houses = sample_warehouses(unit, 3, seed=2)
    approved = {}
    for k in range(40):
        req = DeliveryRequest(
            (k * 7) % unit.n_vertices, houses, houses, chargers, k, 120, 300, 40, 3, f"d{k}"
        )
        result = plan_delivery(air, req, fast, allocate=True)
        if result.approved:
            approved[f"d{k}"] = result.answer.trajectory
    assert len(approved) > 10
    assert check_separation(schedule_table(unit, approved), d=10).violations == 0


def test_bad_delivery_requests():
    unit = line(10)
    with pytest.raises(InvalidRequestError, match="start warehouse"):
        delivery(5, (), (0,))
    with pytest.raises(InvalidRequestError, match="final warehouse"):
        delivery(5, (0,), ())
    with pytest.raises(InvalidRequestError, match="subset"):
        delivery(5, (0, 1), (0,))
    with pytest.raises(InvalidRequestError, match="deadlines"):
        DeliveryRequest(5, (0,), (0,), (), 0, 0, 100, H)
    with pytest.raises(InvalidRequestError, match="battery"):
        DeliveryRequest(5, (0,), (0,), (), 0, 10, 100, 0)
    with pytest.raises(InvalidRequestError, match="not a unit vertex"):
        plan_delivery(CompiledAirspace(unit), delivery(99, (0,), (0,)), fast, allocate=True)


def test_chargers_and_warehouses():
    unit = build_unit_graph(load_map("grid:10x10:20"), 10)
    a = place_chargers(unit, 4, seed=3)
    assert a == place_chargers(unit, 4, seed=3)
    assert len(set(a)) == 4
    xy = unit.xyz[list(a), :2]
    quadrants = {(x > 90, y > 90) for x, y in xy}
    assert len(quadrants) == 4  # k-means spreads them over the map
    assert place_chargers(unit, 0) == ()
    w = sample_warehouses(unit, 5, seed=1)
    assert len(set(w)) == 5 and w == sample_warehouses(unit, 5, seed=1)
    with pytest.raises(ParameterError):
        place_chargers(unit, -1)
    with pytest.raises(ParameterError):
        sample_warehouses(unit, 0)


def test_delivery_simulation_cli_and_replay(tmp_path, capsys):
    from skylanes.cli import main

    common = [
        "--workload",
        "delivery",
        "--warehouses",
        "2",
        "--chargers",
        "3",
        "--battery",
        "40",
        "--client-deadline",
        "60",
        "--return-deadline",
        "200",
        "--charge-time",
        "3",
        "--rate",
        "0.5",
        "--duration",
        "200",
        "--seed",
        "2",
        "--semantics",
        "skylanes",
    ]
    summaries = {}
    for algorithm in ("groups", "baseline"):
        out = tmp_path / algorithm
        code = main(
            [
                "simulate",
                "grid:8x8:30",
                *common,
                "--algorithm",
                algorithm,
                "--out",
                str(out),
                "--json",
            ]
        )
        summaries[algorithm] = json.loads(capsys.readouterr().out)
        assert code == 0
    for s in summaries.values():
        assert s["requests"] > 50
        assert s["violations"] == 0
        assert "mean_delay_to_client_s" in s
        assert sum(s["cases"].values()) == s["admitted"]
    assert summaries["groups"]["admitted"] >= summaries["baseline"]["admitted"]
    assert set(summaries["groups"]["cases"]) >= {"case_1"}
    # the saved delivery stream replays to the same requests
    from skylanes.sim import read_requests

    stream = read_requests(tmp_path / "groups" / "requests.parquet")
    assert len(stream) == summaries["groups"]["requests"]
    assert isinstance(stream[0].request, DeliveryRequest)


def test_delay_to_client_uses_the_client_visit_even_when_the_client_is_a_charger(tmp_path):
    from skylanes.sim import PlannerOptions, StreamRequest, read_requests, simulate, write_requests

    unit = line(28)
    # the client's vertex (14) is also a charger: the delay to the client must be measured
    # at the client's own visit, not at the first visit of that vertex
    req = DeliveryRequest(14, (0,), (0, 28), (7, 14, 21), 0, 200, 400, H, CHARGE, "d")
    res = simulate(
        unit, [StreamRequest(0, 0.0, req)], PlannerOptions(planner="fast", semantics="skylanes")
    )
    row = res.records.iloc[0]
    assert row["admitted"]
    visits = res.visits["d"]
    client_visit = visits[1 if row["case"] in (1, 2) else 2]
    assert client_visit.vertex == 14
    assert row["delay_to_client_s"] == client_visit.arrival - 0.0
    # replay keeps require_subset
    loose = DeliveryRequest(5, (0, 1), (0,), (), 0, 50, 100, H, 0, "x", require_subset=False)
    for suffix in (".jsonl", ".parquet"):
        path = write_requests([StreamRequest(0, 0.0, loose)], tmp_path / f"s{suffix}")
        assert read_requests(path)[0].request == loose
