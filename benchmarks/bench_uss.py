"""Benchmark: how fast the USS answers a peer's ``GET /uss/v1/operational_intents/{id}``.

ASTM F3548's SCD0075 asks a USS to answer a peer's request for an intent's details
within 1 s at the 95th percentile. A seeded stream of waypoint-group requests
(``--rate`` per second over ``--duration`` simulated seconds, 3 groups of 2, seed 0) is
planned on the cropped downtown Miami graph (d = 10) by ``skylanes.sim.simulate`` (fast
planner, hover ``reserved``); every trajectory is then approved by a USS (in memory,
SQLite, started in this process) as a proposed path, ten steps later. A peer then asks
for every intent's details twice, with an RS256 token made here: the first answer of a
version builds the intent (envelope at the default cut, ``uas-standards`` objects, JSON),
the second is the one kept. The table gives the latency of each (median, 95th
percentile, largest) through the whole ASGI stack (FastAPI's test client: no network),
and the size of the answers.

Run with ``.venv/bin/python benchmarks/bench_uss.py [--duration S] [--json]``.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._zonesets import MIAMI, miami_unit

EPOCH = dt.datetime(2026, 3, 1, 12, tzinfo=dt.UTC)
SHIFT = 10  # steps: every approved path departs after the present step


def _quantiles(values: list[float]) -> dict[str, float]:
    a = np.array(values) * 1000.0
    return {
        "p50_ms": round(float(np.percentile(a, 50)), 1),
        "p95_ms": round(float(np.percentile(a, 95)), 1),
        "max_ms": round(float(a.max()), 1),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rate", type=float, default=0.5)
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if not MIAMI.is_file():
        sys.exit(f"the Miami extract is not at {MIAMI}")
    import jwt
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric import rsa
    from fastapi.testclient import TestClient

    from skylanes.intents import entity_id
    from skylanes.service import ServiceSettings, create_app, crud
    from skylanes.service.db import make_engine, make_sessionmaker
    from skylanes.sim import PlannerOptions, WorkloadConfig, generate_requests, simulate

    unit = miami_unit()
    stream = generate_requests(
        unit, WorkloadConfig(rate=args.rate, duration=args.duration, groups=3, group_size=2)
    )
    res = simulate(unit, stream, PlannerOptions(planner="fast", hover="reserved"))

    key = rsa.generate_private_key(public_exponent=65537, key_size=2048)
    pem = key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo
    )
    with tempfile.TemporaryDirectory() as tmp:
        (Path(tmp) / "auth.pem").write_bytes(pem)
        db = f"sqlite:///{Path(tmp) / 'uss.db'}"
        engine = make_engine(db)
        settings = ServiceSettings(
            map=str(MIAMI),
            db_url=db,
            uss_public_key=str(Path(tmp) / "auth.pem"),
            uss_base_url="https://uss1.example",
            monitor_seconds=0,
            max_live_operations_per_operator=100_000,
        )
        app = create_app(settings, unit=unit, clock=lambda: EPOCH + dt.timedelta(seconds=0.5))
        with make_sessionmaker(engine)() as s:
            _, api_key = crud.create_operator(s, name="bench", role="operator")
        engine.dispose()
        claims = {"sub": "peer", "aud": "uss1.example", "scope": "utm.strategic_coordination"}
        claims["exp"] = int(time.time()) + 3600
        bearer = {"Authorization": f"Bearer {jwt.encode(claims, key, algorithm='RS256')}"}
        operator = {"Authorization": f"Bearer {api_key}"}
        with TestClient(app) as client:
            entities = []
            for tr in res.trajectories.values():
                path = {
                    "departure": tr.t0 + SHIFT,
                    "vertices": tr.vertices.tolist(),
                    "ground": tr.ground_flags.tolist(),
                }
                r = client.post("/v1/operations", json={"path": path}, headers=operator)
                if r.status_code == 201:
                    entities.append(entity_id(r.json()["id"], settings.uss_manager))
            cold, warm, sizes = [], [], []
            for eid in entities:
                for times in (cold, warm):
                    t0 = time.perf_counter()
                    r = client.get(f"/uss/v1/operational_intents/{eid}", headers=bearer)
                    times.append(time.perf_counter() - t0)
                    assert r.status_code == 200, r.text[:200]
                sizes.append(len(r.content))
    out = {
        "operations": len(res.trajectories),
        "approved": len(entities),
        "first": _quantiles(cold),
        "kept": _quantiles(warm),
        "json_kb_mean": round(statistics.fmean(sizes) / 1024, 1),
        "json_kb_max": round(max(sizes) / 1024, 1),
    }
    if args.json:
        print(json.dumps(out))
        return
    print(f"{out['approved']} of {out['operations']} operations approved on Miami (d = 10 m)")
    for name in ("first", "kept"):
        q = out[name]
        print(f"{name}: median {q['p50_ms']} ms, p95 {q['p95_ms']} ms, largest {q['max_ms']} ms")
    print(f"answers: {out['json_kb_mean']} KB on average, {out['json_kb_max']} KB the largest")


if __name__ == "__main__":
    main()
