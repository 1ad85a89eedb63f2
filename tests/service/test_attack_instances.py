"""Hostile but valid traffic over several ``skylanes serve`` processes on one database.

The oracle is written from docs/model.md and shares no code with the service: the stored
rows are read straight from the database, checked with the independent separation check
of :mod:`skylanes.verify` and with a brute-force conflict relation over the unit graph's
geometry (:mod:`tests.service.attack_oracle`); every answer is checked against what is
stored (a 201's operation is stored, a 409's blocking resource is used, at that step,
by a stored operation, and conflicts with a resource of the request's path); and each
server's occupancy is compared with the occupancy of the stored trajectories alone.

Faults: a server killed with SIGKILL in the middle of the burst (its clients go on with
the others), database connections cut (``pg_terminate_backend``) while servers commit,
and the killed server restarted while the others keep writing.
"""

from __future__ import annotations

import logging
import random
import threading
import time
from collections import defaultdict
from typing import TYPE_CHECKING, Any

import httpx
import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.engine import make_url

from skylanes.graph.io import save_graph
from skylanes.schedule import schedule_table
from skylanes.service.db import (
    OperationRow,
    VersionRow,
    ZoneRow,
    make_engine,
    make_sessionmaker,
)
from skylanes.trajectory import Trajectory
from skylanes.verify import zone_incursions
from skylanes.zones import parse_zones
from tests.zones.helpers import LOCAL, square

from .attack_oracle import build_model, uses
from .conftest import add_operators, new_postgres_database
from .helpers import separation_violations, unit_path
from .server import Server, start_server
from .test_zones import UNIT

if TYPE_CHECKING:
    from pathlib import Path

logger = logging.getLogger(__name__)
MODEL = build_model(UNIT)
LIVE = ("accepted", "activated", "nonconforming", "contingent")
# through the centre of the grid, both ways, and along its middle streets
CROSS = [(1, 13), (13, 1), (4, 7), (7, 4), (5, 10), (10, 5), (6, 9), (9, 6), (2, 14), (8, 11)]


def _versions(db_url: str) -> dict[str, list[Trajectory]]:
    """Every stored trajectory each operation ever had (the replaced ones too)."""
    engine = make_engine(f"{db_url}?application_name=oracle")
    out: dict[str, list[Trajectory]] = defaultdict(list)
    try:
        with make_sessionmaker(engine)() as s:
            for v in s.scalars(select(VersionRow)):
                out[v.operation_id].append(Trajectory(v.t0, v.vertices, v.ground))
            for r in s.scalars(select(OperationRow)):
                out[r.id].append(Trajectory(r.t0, r.vertices, r.ground))
        return out
    finally:
        engine.dispose()


def _stored(db_url: str) -> tuple[dict[str, Any], set[str]]:
    # (named, so that the connection cutter spares the oracle's reads)
    engine = make_engine(f"{db_url}?application_name=oracle")
    try:
        with make_sessionmaker(engine)() as s:
            rows = {r.id: r for r in s.scalars(select(OperationRow))}
            zones = set(s.scalars(select(ZoneRow.id)))
            return rows, zones
    finally:
        engine.dispose()


def _live(rows: dict[str, Any]) -> dict[str, Trajectory]:
    return {
        op: Trajectory(r.t0, r.vertices, r.ground) for op, r in rows.items() if r.state in LIVE
    }


def _brute_force_conflicts(trajs: dict[str, Trajectory]) -> list[tuple[str, str, int]]:
    """Pairs of trajectories that use conflicting resources at one step (model 3-4)."""
    at: dict[int, list[tuple[int, str]]] = defaultdict(list)
    for op, tr in trajs.items():
        for t, r in uses(MODEL, tr.t0, tr.vertices.tolist(), tr.ground.tolist()):
            at[t].append((r, op))
    bad = []
    for t, used in at.items():
        for i, (r1, o1) in enumerate(used):
            for r2, o2 in used[i + 1 :]:
                if o1 != o2 and MODEL.conflict(r1, r2):
                    bad.append((o1, o2, t))
    return bad


def _check_separation(db_url: str) -> dict[str, Any]:
    rows, _ = _stored(db_url)
    live = _live(rows)
    assert separation_violations(UNIT, live) == 0
    assert _brute_force_conflicts(live) == []
    return rows


def _occupancy(url: str, key: str, start: int, stop: int) -> dict[int, list[int]]:
    out: dict[int, list[int]] = {}
    while start <= stop:
        r = httpx.get(
            f"{url}/v1/airspace/occupancy",
            params={"from": start, "to": stop, "view": "resources"},
            headers={"Authorization": f"Bearer {key}"},
            timeout=30,
        )
        r.raise_for_status()
        body = r.json()
        out.update({s["step"]: sorted(s["resources"]) for s in body["steps"]})
        if body["next"] is None:
            break
        start = body["next"]["step"]
    return out


def _expected_occupancy(live: dict[str, Trajectory], start: int, stop: int) -> dict[int, list]:
    """The resources in use per step, from the stored trajectories alone (hover reserved)."""
    at: dict[int, set[int]] = {t: set() for t in range(start, stop + 1)}
    for tr in live.values():
        for t, r in uses(MODEL, tr.t0, tr.vertices.tolist(), tr.ground.tolist()):
            if start <= t <= stop:
                at[t].add(r)
    return {t: sorted(v) for t, v in at.items()}


def _now(url: str, key: str) -> int:
    h = httpx.get(f"{url}/healthz", headers={"Authorization": f"Bearer {key}"}, timeout=30)
    return int(h.json()["now"]["step"])


def _quiet_and_equal(db_url: str, urls: list[str], key: str) -> None:
    """Once quiet, every server's occupancy equals the stored trajectories'."""
    rows, _ = _stored(db_url)
    live = _live(rows)
    start = _now(urls[0], key) + 1
    stop = max([start, *(t.t_end for t in live.values())])
    expected = _expected_occupancy(live, start, stop)
    for url in urls:
        deadline = time.monotonic() + 10
        while True:
            got = _occupancy(url, key, start, stop)
            if got == expected:
                break
            if time.monotonic() > deadline:  # (the listener had 10 s to apply the log)
                diff = [t for t in expected if got.get(t) != expected[t]]
                msg = f"{url}: occupancy differs from storage at steps {diff[:10]}"
                raise AssertionError(msg)
            time.sleep(0.2)


def _servers(db_url: str, n: int, map_: str) -> list[Server]:
    out: list[Any] = [None] * n

    def one(i: int) -> None:
        try:
            out[i] = start_server(
                db_url, map_=map_, step_seconds=60, env={"SKYLANES_SYNC_POLL_S": "0.2"}
            )
        except RuntimeError as exc:
            out[i] = exc

    threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    servers = [s for s in out if isinstance(s, Server)]
    if len(servers) < n:
        for s in servers:
            s.stop()
        raise next(e for e in out if isinstance(e, BaseException))
    return servers


class Log:
    """Every answer of the burst, and what could not be answered."""

    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.answers: list[dict[str, Any]] = []
        self.unanswered = 0
        self.cancelled: set[str] = set()

    def add(self, **entry: Any) -> None:
        with self.lock:
            self.answers.append(entry)


def _send(
    urls: list[str], turn: int, method: str, path: str, key: str, body: Any, log: Log
) -> httpx.Response | None:
    """Send to ``urls[turn]``; on no answer (a server gone), to the next, and so on."""
    for k in range(len(urls)):
        url = urls[(turn + k) % len(urls)]
        try:
            r = httpx.request(
                method,
                f"{url}{path}",
                json=body,
                headers={"Authorization": f"Bearer {key}"},
                timeout=20,
            )
        except httpx.TransportError:
            with log.lock:
                log.unanswered += 1
            continue
        log.add(
            method=method, path=path, body=body, status=r.status_code, answer=r.json(), who=key
        )
        return r
    return None


def _client(urls: list[str], key: str, seed: int, now: int, n: int, log: Log) -> None:
    rng = np.random.default_rng(seed)
    mine: list[str] = []
    for i in range(n):
        turn = seed + i
        roll = rng.random()
        if roll < 0.2 and mine:
            # cancel on one server, and ask at once for the freed space on another
            op = mine.pop(int(rng.integers(len(mine))))
            got = _send(urls, turn, "GET", f"/v1/operations/{op}", key, None, log)
            r = _send(urls, turn, "PATCH", f"/v1/operations/{op}", key, {"state": "ended"}, log)
            if r is not None and r.status_code == 200:
                with log.lock:
                    log.cancelled.add(op)
                if got is not None and got.status_code == 200:
                    tr = got.json()["trajectory"]
                    body = {
                        "path": {"departure": tr["departure"]["step"], "vertices": tr["vertices"]}
                    }
                    again = _send(urls, turn + 1, "POST", "/v1/operations", key, body, log)
                    if again is not None and again.status_code == 201:
                        mine.append(again.json()["id"])
            continue
        a, b = CROSS[int(rng.integers(len(CROSS)))]
        dep = now + 2 + int(rng.integers(0, 30))
        if roll < 0.75:
            body = {"path": {"departure": dep, "vertices": unit_path(UNIT, a, b)}}
        else:
            body = {"waypoint_groups": [[a], [b]], "earliest_departure": dep}
        r = _send(urls, turn, "POST", "/v1/operations", key, body, log)
        if r is not None and r.status_code == 201:
            mine.append(r.json()["id"])


def _cutter(
    db_url: str,
    stop: threading.Event,
    pause: threading.Event,
    cut: list[int],
    seed: int,
    every: float = 0.15,
) -> None:
    """Terminate the servers' busy database connections now and then."""
    import psycopg

    u = make_url(db_url)
    rnd = random.Random(seed)
    conninfo = f"host={u.host} port={u.port} user={u.username} dbname={u.database}"
    with psycopg.connect(conninfo, autocommit=True) as conn:
        while not stop.wait(every * (1 + 1.3 * rnd.random())):
            if pause.is_set():
                continue
            pids = [
                int(p)
                for (p,) in conn.execute(
                    "SELECT pid FROM pg_stat_activity WHERE datname = %s AND pid <> "
                    "pg_backend_pid() AND state IN ('active', 'idle in transaction') "
                    "AND application_name <> 'oracle'",
                    (u.database,),
                ).fetchall()
            ]
            if pids:
                conn.execute("SELECT pg_terminate_backend(%s)", (rnd.choice(pids),))
                cut.append(1)


def _check_answers(log: Log, rows: dict[str, Any], versions: dict[str, list]) -> None:
    """Every answer against storage: 201 stored, 409 a real conflict, 5xx only 503."""
    for e in log.answers:
        status, answer = e["status"], e["answer"]
        assert status < 500 or status == 503, e
        if status == 503:
            assert answer.get("reason"), e
        if e["method"] != "POST":
            assert status in (200, 409, 503), e
            continue
        assert status in (201, 409, 503), e
        if status == 201:
            assert answer["id"] in rows, e  # acknowledged, stored
            continue
        if status != 409:
            continue
        c = answer.get("conflict")
        if c is None:
            assert answer.get("zone") or answer.get("zones"), e
            continue
        step, res, blocking = c["step"], c["resource"], c["blocking_resource"]
        assert MODEL.conflict(res, blocking), e
        if "path" in e["body"]:
            p = e["body"]["path"]
            assert (step, res) in set(uses(MODEL, p["departure"], p["vertices"], None)), e
        # a stored operation uses the blocking resource at that step (and it was live:
        # ended only if a client cancelled it)
        holders = [
            op
            for op, trs in versions.items()
            for tr in trs
            if (step, blocking)
            in set(uses(MODEL, tr.t0, tr.vertices.tolist(), tr.ground.tolist()))
        ]
        assert holders, f"no stored operation holds {blocking} at {step}: {e}"
        if c.get("holder_operation") is not None:
            h = c["holder_operation"]
            assert h in holders, e
            assert rows[h].state in LIVE or h in log.cancelled, (e, rows[h].state)


@pytest.fixture
def pg_db(postgres_url: str) -> str:
    return new_postgres_database(postgres_url)


def test_three_servers_under_a_burst_with_a_kill_cut_connections_and_a_restart(
    pg_db: str, tmp_path: Path
):
    graph = str(save_graph(UNIT, tmp_path / "grid.npz"))
    names = {f"op{i}": "operator" for i in range(3)} | {"me": "admin"}
    keys = add_operators(pg_db, names)
    servers = _servers(pg_db, 3, graph)
    urls = [s.url for s in servers]
    log = Log()
    stop = threading.Event()
    cut: list[int] = []
    pause = threading.Event()  # (no cut while a server starts)
    restarted: Server | None = None
    try:
        now = _now(urls[0], keys["me"])
        clients = [
            threading.Thread(
                target=_client, args=(urls, keys[f"op{i % 3}"], i, now, 22, log), daemon=True
            )
            for i in range(9)
        ]
        cutter = threading.Thread(target=_cutter, args=(pg_db, stop, pause, cut, 7), daemon=True)
        for c in clients:
            c.start()
        cutter.start()
        time.sleep(2.0)
        servers[1].kill()  # in the middle of the burst
        time.sleep(1.0)
        _check_separation(pg_db)  # (a checkpoint while the others keep writing)
        pause.set()
        restarted = start_server(
            pg_db, map_=graph, step_seconds=60, env={"SKYLANES_SYNC_POLL_S": "0.2"}
        )
        urls[1] = restarted.url
        pause.clear()
        for c in clients:
            c.join(60)
        assert not any(c.is_alive() for c in clients)
        stop.set()
        cutter.join(10)
        rows = _check_separation(pg_db)
        _check_answers(log, rows, _versions(pg_db))
        n = {s: sum(e["status"] == s for e in log.answers) for s in (200, 201, 409, 503)}
        logger.info("answers %s, unanswered %d, cuts %d", n, log.unanswered, len(cut))
        assert n[201] > 0 and n[409] > 0, n
        assert cut, "no connection was cut"
        _quiet_and_equal(pg_db, [urls[0], urls[1], urls[2]], keys["me"])
    finally:
        stop.set()
        for s in (*servers, restarted):
            if s is not None:
                s.stop()


def _zone_doc(zid: str, now: int) -> dict[str, Any]:
    # the centre block of the grid, from a few steps ahead (after the replans' lead)
    return square(zid, 40, 40, 80, 80, start=now + 6, end=now + 400).to_geojson()


def test_a_zone_posted_on_one_server_while_the_others_approve_through_it(
    pg_db: str, tmp_path: Path
):
    graph = str(save_graph(UNIT, tmp_path / "grid.npz"))
    keys = add_operators(
        pg_db, {"fire": "authority", "op0": "operator", "op1": "operator", "me": "operator"}
    )
    servers = _servers(pg_db, 2, graph)  # (the zone on the first, approvals on the other)
    urls = [s.url for s in servers]
    log = Log()
    posted: dict[str, float] = {}  # zone -> when its 201 came
    try:
        now = _now(urls[0], keys["me"])
        clients = [
            threading.Thread(
                target=_client,
                args=(urls[1:], keys[f"op{i % 2}"], 100 + i, now, 16, log),
                daemon=True,
            )
            for i in range(6)
        ]
        for c in clients:
            c.start()
        time.sleep(0.8)
        doc = _zone_doc("fire", now)
        for _ in range(20):  # (a stale airspace is refused with 503: it is tried again)
            r = httpx.post(
                f"{urls[0]}/v1/zones",
                json=doc,
                headers={"Authorization": f"Bearer {keys['fire']}"},
                timeout=60,
            )
            assert r.status_code in (201, 503), r.text
            if r.status_code == 201:
                posted["fire"] = time.monotonic()
                break
            assert r.json().get("reason"), r.text
        for c in clients:
            c.join(60)
    finally:
        for s in servers:
            s.stop()
    rows, zones = _stored(pg_db)
    live = _live(rows)
    assert separation_violations(UNIT, live) == 0
    assert _brute_force_conflicts(live) == []
    _check_answers(log, rows, _versions(pg_db))
    if "fire" in posted:
        assert "fire" in zones
        table = schedule_table(UNIT, live)
        report = zone_incursions(table, parse_zones(doc), crs=LOCAL)
        assert report.zone_incursions == 0, report.examples
    else:
        pytest.fail("the zone was never posted")


def test_a_server_starting_while_connections_are_cut_fails_with_a_reason_or_starts(
    pg_db: str, tmp_path: Path
):
    graph = str(save_graph(UNIT, tmp_path / "grid.npz"))
    add_operators(pg_db, {"me": "admin"})
    first = start_server(pg_db, map_=graph, step_seconds=60)
    stop, pause = threading.Event(), threading.Event()
    cut: list[int] = []
    cutter = threading.Thread(target=_cutter, args=(pg_db, stop, pause, cut, 3, 0.02), daemon=True)
    cutter.start()
    second = None
    failures: list[str] = []
    try:
        for _ in range(3):
            try:
                second = start_server(pg_db, map_=graph, step_seconds=60)
            except RuntimeError as exc:  # it may give up: with a reason, not a crash
                failures.append(str(exc)[-600:])
            else:
                break
    finally:
        stop.set()
        cutter.join(10)
        for s in (first, second):
            if s is not None:
                s.stop()
    assert cut
    assert [f for f in failures if "internal error" in f] == []


def test_a_connection_lost_while_the_airspace_is_rebuilt_at_start_up_is_a_storage_error(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
):
    # what the cutter above hits now and then, made certain: the rebuild's read is cut
    import sqlalchemy.exc

    from skylanes.errors import StorageError
    from skylanes.service import ServiceSettings, core, create_app

    def cut(*args: Any, **kwargs: Any) -> Any:
        msg = "SELECT trajectory_versions.id FROM trajectory_versions"
        raise sqlalchemy.exc.OperationalError(msg, {}, Exception("terminating connection"))

    monkeypatch.setattr(core, "rebuild", cut)
    settings = ServiceSettings(map="grid:4x4:40", db_url=f"sqlite:///{tmp_path / 'uss.db'}")
    with pytest.raises(StorageError, match="terminating connection"):
        create_app(settings, unit=UNIT)
