"""Random traffic, zones posted at random steps, deviations, silences and replans in the
service: the trajectories stored (every version, as flown) stay separated and enter no
zone after its announcement plus the lead, by the independent checks of
``skylanes.verify``, and the airspace rebuilt on restart holds what the server held."""

from __future__ import annotations

import dataclasses
from typing import Any

import numpy as np
import pytest
from sqlalchemy import select

from skylanes.plans import Visit
from skylanes.schedule import schedule_table
from skylanes.service._inflight import history_of
from skylanes.service.db import OperationRow, VersionRow, make_engine, make_sessionmaker
from skylanes.trajectory import Trajectory
from skylanes.verify import zone_incursions
from skylanes.versions import History
from tests.zones.helpers import LOCAL, square

from .helpers import separation_violations
from .test_inflight import UNIT, Uss, _lonlat, _uses

LEAD = 3


def _flown(url: str) -> dict[str, Trajectory]:
    """What every stored operation flies (each version's part), by independent reading."""
    engine = make_engine(url)
    try:
        with make_sessionmaker(engine)() as s:
            rows = list(s.scalars(select(OperationRow)))
            versions: dict[str, list[Any]] = {}
            for v in s.scalars(select(VersionRow).order_by(VersionRow.version)):
                versions.setdefault(v.operation_id, []).append(v)
    finally:
        engine.dispose()
    out: dict[str, Trajectory] = {}
    for r in rows:
        if r.state == "ended" and r.end_reason == "cancelled":
            continue  # (it held nothing)
        if r.id in versions:
            history = history_of(r.id, versions[r.id])
        else:
            visits = tuple(
                Visit(v["group"], v["vertex"], v["arrival"], v["departure"]) for v in r.visits
            )
            history = History.approved(r.id, Trajectory(r.t0, r.vertices, r.ground), visits)
        out.update(history.flown_trajectories())
    return out


@pytest.mark.parametrize("seed", range(5))
def test_random_zones_deviations_and_silences_keep_separation_and_zones(tmp_path, seed):
    rng = np.random.default_rng(seed)
    uss = Uss(f"sqlite:///{tmp_path / 'uss.db'}", monitor_seconds=0)
    corners = [0, 3, 12, 15, 1, 2, 4, 8, 7, 11, 13, 14]
    zones = []
    with uss.client() as c:
        core = c.app.state.uss  # type: ignore[attr-defined]
        ops: list[str] = []
        owner: dict[str, str] = {}
        for i in range(14):
            a, b = rng.choice(corners, size=2, replace=False).tolist()
            body = {
                "waypoint_groups": [[a], [b]],
                "earliest_departure": int(uss.clock.step) + 2 + int(rng.integers(0, 25)),
            }
            who = "alice" if i % 2 else "bob"
            r = c.post("/v1/operations", json=body, headers=uss.as_(who))
            if r.status_code == 201:
                ops.append(r.json()["id"])
                owner[ops[-1]] = who
                c.patch(
                    f"/v1/operations/{ops[-1]}", json={"state": "activated"}, headers=uss.as_(who)
                )
        assert ops
        for k in range(14):
            uss.clock.step += int(rng.integers(1, 4))
            now = int(uss.clock.step)
            action = rng.integers(0, 4)
            if action == 0:  # a zone, starting now or a little later
                x, y = UNIT.xyz[int(rng.choice(corners)), :2] + rng.uniform(-20, 20, 2)
                half = float(rng.uniform(10, 30))
                start = now + int(rng.integers(0, 6))
                zone = square(
                    f"z{k}",
                    x - half,
                    y - half,
                    x + half,
                    y + half,
                    start=start,
                    end=start + int(rng.integers(20, 200)),
                )
                r = c.post("/v1/zones", json=zone.to_geojson(), headers=uss.as_("fire"))
                assert r.status_code == 201, r.text
                zones.append(dataclasses.replace(zone, announce=now))
            elif action == 1:  # a drone off its plan reports where it is
                op = str(rng.choice(ops))
                who = owner[op]
                row = c.get(f"/v1/operations/{op}", headers=uss.as_(who)).json()
                t0, verts = row["trajectory"]["departure"]["step"], row["trajectory"]["vertices"]
                if row["state"] != "ended" and t0 <= now < t0 + len(verts) - 1:
                    xy = UNIT.xyz[verts[now - t0], :2] + rng.uniform(-8, 8, 2)
                    lon, lat = _lonlat(float(xy[0]), float(xy[1]))
                    at = uss.clock().isoformat()
                    body = {"positions": [{"time": at, "lon": lon, "lat": lat, "altitude_m": 0.0}]}
                    r = c.post(f"/v1/operations/{op}/telemetry", json=body, headers=uss.as_(who))
                    assert r.status_code in (202, 409), r.text
            elif action == 2:  # silences past comm_loss_s; holding ones tried again
                core.inflight.tick()
            else:  # an operator asks for a replan
                op = str(rng.choice(ops))
                r = c.post(f"/v1/operations/{op}/replan", headers=uss.as_(owner[op]))
                assert r.status_code in (200, 409), r.text
        flown = _flown(uss.url)
        assert separation_violations(UNIT, flown) == 0
        if zones and flown:
            report = zone_incursions(schedule_table(UNIT, flown), zones, crs=LOCAL, lead=LEAD)
            assert report.zone_incursions == 0, report.examples
        now = core.now_step()
        held = _uses(c, now)
    with uss.client() as c:  # the restart holds the same
        assert _uses(c, now) == held
