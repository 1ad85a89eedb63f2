"""Load benchmark of the USS service: planned operations per second and latency.

Starts ``skylanes serve`` on the Miami map (cropped, d = 10, hover reserved, SQLite with
``synchronous=FULL``) in its own process, then plays a seeded stream of waypoint-group
requests against it from this process:

* **open loop** at ``--rate`` requests per second for ``--duration`` seconds: each request
  is sent at its scheduled time whatever the server's pace, over 64 connections, and its
  latency counts from that time (so queueing, in the server or for a connection, counts);
* **closed loop** with ``--clients`` connections, each sending its next request as soon
  as the previous one is answered: the sustained maximum.

With ``--prefill N`` the database first holds the operations approved of ``N`` other
requests of the same workload (``benchmarks/_prefill.py``), and the server starts on it,
rebuilding its airspace as after a restart, before the measured load.

With ``--instances N`` (N > 1) the database is PostgreSQL (``--db-url``, else a server
of its own started in a temporary directory, ``fsync`` on), ``N`` servers share it, and
the connections of the load go to them in turn (a plain round robin).

Requests are those of the simulator's workload (``--groups`` groups of 4, 200-step legs),
with departures spread over the next hour, as operators plan ahead. Every answer must be
201 or 409. Prints one JSON object.

Run: ``.venv/bin/python benchmarks/bench_service.py [--rate 200] [--duration 20]
[--instances 2]``.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._prefill import prefill, request_bodies
from tests.service.conftest import new_postgres_database, throwaway_postgres
from tests.service.server import Server, start_server

from skylanes.graph import build_unit_graph, load_map, save_graph
from skylanes.service import crud
from skylanes.service.db import make_engine, make_sessionmaker

MIAMI = Path(__file__).resolve().parents[2] / "shared" / "maps" / "miami-downtown.osm.bz2"


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _summary(lat: list[float], codes: list[int], wall: float) -> dict[str, Any]:
    lat_ms = sorted(x * 1000 for x in lat)
    return {
        "requests": len(codes),
        "approved": codes.count(201),
        "rejected": codes.count(409),
        "other": len(codes) - codes.count(201) - codes.count(409),
        "wall_s": round(wall, 2),
        "throughput_per_s": round(len(codes) / wall, 1),
        "p50_ms": round(statistics.median(lat_ms), 2),
        "p90_ms": round(lat_ms[int(0.90 * (len(lat_ms) - 1))], 2),
        "p99_ms": round(lat_ms[int(0.99 * (len(lat_ms) - 1))], 2),
        "max_ms": round(lat_ms[-1], 2),
    }


class _Connection:
    """One keep-alive HTTP/1.1 connection that POSTs JSON bodies, written for the load.

    A general-purpose client such as ``httpx`` spends many times the server's planning
    time in CPU per request, and the load generator shares the server's cores; this
    client writes pre-encoded requests and reads the status line, the headers and a
    ``Content-Length`` body, and little else.
    """

    def __init__(self, url: str, key: str, path: str) -> None:
        parts = urlsplit(url)
        self.host, self.port = parts.hostname or "127.0.0.1", parts.port or 80
        self.head = (
            f"POST {path} HTTP/1.1\r\nHost: {parts.netloc}\r\n"
            f"Authorization: Bearer {key}\r\nContent-Type: application/json\r\n"
            "Content-Length: "
        ).encode()
        self.reader: asyncio.StreamReader | None = None
        self.writer: asyncio.StreamWriter | None = None

    async def post(self, body: bytes) -> tuple[int, bytes]:
        """Send one request; return its status and body."""
        if self.reader is None or self.writer is None:
            self.reader, self.writer = await asyncio.open_connection(self.host, self.port)
        self.writer.write(self.head + str(len(body)).encode() + b"\r\n\r\n" + body)
        head = await self.reader.readuntil(b"\r\n\r\n")
        status = int(head[9:12])
        length = None
        for line in head.split(b"\r\n")[1:]:
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        if length is None:
            msg = f"answer {status} without Content-Length"
            raise RuntimeError(msg)
        return status, await self.reader.readexactly(length)

    async def close(self) -> None:
        if self.writer is not None:
            self.writer.close()
            with contextlib.suppress(OSError):
                await self.writer.wait_closed()


def _check(status: int, data: bytes) -> None:
    if status not in (201, 409):
        print(f"unexpected {status}: {data[:200]!r}", file=sys.stderr)


async def _open_loop(
    urls: list[str], key: str, bodies: list[bytes], rate: float, connections: int = 64
) -> dict[str, Any]:
    """Send request ``i`` at ``t0 + i / rate``, whatever the server's pace.

    ``connections`` workers, each with its own connection, take the next request of the
    schedule, wait for its time and send it; a request's latency runs from its
    *scheduled* time, so time spent waiting for a free connection (when the server falls
    behind) counts too.
    """
    lat = [0.0] * len(bodies)
    codes: list[int] = []
    t0 = time.perf_counter()
    schedule = iter(enumerate(bodies))

    async def worker(url: str) -> None:
        conn = _Connection(url, key, "/v1/operations")
        try:
            for i, body in schedule:
                due = t0 + i / rate
                await asyncio.sleep(max(0.0, due - time.perf_counter()))
                status, data = await conn.post(body)
                lat[i] = time.perf_counter() - due
                codes.append(status)
                _check(status, data)
        finally:
            await conn.close()

    await asyncio.gather(*(worker(urls[c % len(urls)]) for c in range(connections)))
    res = _summary(lat, codes, time.perf_counter() - t0)
    # the airspace fills as the run goes on: latency per tenth of the schedule
    tenth = max(1, len(lat) // 10)
    res["p99_ms_by_tenth"] = [
        round(1000 * float(np.percentile(lat[i : i + tenth], 99)), 1)
        for i in range(0, len(lat) - tenth + 1, tenth)
    ]
    return res


async def _closed_loop(
    urls: list[str], key: str, bodies: list[bytes], clients: int
) -> dict[str, Any]:
    lat: list[float] = []
    codes: list[int] = []
    queue = list(reversed(bodies))
    t0 = time.perf_counter()

    async def worker(url: str) -> None:
        conn = _Connection(url, key, "/v1/operations")
        try:
            while queue:
                body = queue.pop()
                start = time.perf_counter()
                status, data = await conn.post(body)
                lat.append(time.perf_counter() - start)
                codes.append(status)
                _check(status, data)
        finally:
            await conn.close()

    await asyncio.gather(*(worker(urls[c % len(urls)]) for c in range(clients)))
    return _summary(lat, codes, time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--groups", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mode", choices=["both", "open_loop", "closed_loop"], default="both")
    ap.add_argument(
        "--prefill",
        type=int,
        default=0,
        metavar="N",
        help="first plan N other requests into the database (departing over the hour "
        "ahead), so that the server starts as after a restart with them held",
    )
    ap.add_argument(
        "--instances",
        type=int,
        default=1,
        metavar="N",
        help="N servers on one PostgreSQL database (1: one server on SQLite)",
    )
    ap.add_argument(
        "--db-url",
        default=None,
        metavar="URL",
        help="with --instances: a PostgreSQL server to make the databases on (else one "
        "of its own)",
    )
    ap.add_argument(
        "--profile",
        default=None,
        metavar="PREFIX",
        help="sample each server with py-spy (when installed) during the measured load: "
        "PREFIX.N.gil.txt (the thread holding Python's lock) and PREFIX.N.all.txt (every "
        "thread on a CPU), collapsed stacks",
    )
    args = ap.parse_args()
    with contextlib.ExitStack() as stack:
        pg = None
        if args.instances > 1:
            pg = args.db_url or stack.enter_context(throwaway_postgres(fsync=True))
        _run(args, pg)


def _profile(prefix: str, servers: list[Server], duration: float) -> list[subprocess.Popen[bytes]]:
    """Start py-spy on each server for the load's ``duration`` (without pausing them)."""
    spy = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    samplers = []
    for i, srv in enumerate(servers):
        for kind, extra in (("gil", ["--gil"]), ("all", [])):
            out = f"{prefix}.{i}.{kind}.txt"
            cmd = [spy, "record", "--nonblocking", "-f", "raw", "-r", "100", "-o", out]
            cmd += ["-d", str(int(duration)), "-p", str(srv.proc.pid), *extra]
            samplers.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL))
    return samplers


def _run(args: argparse.Namespace, pg: str | None) -> None:
    if not MIAMI.is_file():
        sys.exit(f"bench_service: {MIAMI} not found (../shared is absent)")
    tmp = Path(tempfile.mkdtemp(prefix="skylanes-bench-"))
    unit = build_unit_graph(load_map(str(MIAMI), crop_to_bounds=True), d=10.0)
    graph = save_graph(unit, tmp / "miami.npz")
    results: dict[str, Any] = {
        "map": f"Miami cropped: {unit.n_vertices} vertices, {unit.n_edges} unit edges",
        "instances": args.instances,
        "storage": "sqlite" if pg is None else "postgresql",
        "groups": args.groups,
        "group_size": 4,
    }
    n = int(args.rate * args.duration)
    # the load generator must not stall on its own garbage (the map's build leaves plenty):
    # freeze what exists, so its collections stay small while it sends
    gc.collect()
    gc.freeze()
    modes = ("closed_loop", "open_loop") if args.mode == "both" else (args.mode,)
    for mode in modes:
        db = f"sqlite:///{tmp / f'{mode}.db'}" if pg is None else new_postgres_database(pg)
        engine = make_engine(db)
        with make_sessionmaker(engine)() as s:
            _, key = crud.create_operator(s, name="bench")
            _, watch = crud.create_operator(s, name="watch", role="authority")
        engine.dispose()
        if args.prefill:
            filled = prefill(db, unit, graph, args.prefill, groups=args.groups, seed=args.seed + 1)
            print(f"prefilled: {filled}", file=sys.stderr)
        started = time.perf_counter()
        servers: list[Server] = []
        try:
            servers += [start_server(db, map_=str(graph)) for _ in range(args.instances)]
            ready_s = round(time.perf_counter() - started, 2)
            urls = [srv.url for srv in servers]
            auth = {"Authorization": f"Bearer {watch}"}
            health = httpx.get(f"{urls[0]}/healthz", headers=auth).json()
            now = health["now"]["step"]
            held = health["operations_in_airspace"]
            lead = int(args.duration) + 30
            bodies = [
                json.dumps(b).encode()
                for b in request_bodies(unit, n, args.groups, args.seed, now, lead)
            ]
            samplers = _profile(args.profile, servers, args.duration) if args.profile else []
            cpu0 = sum(_cpu_seconds(srv.proc.pid) for srv in servers)
            client0 = time.process_time()
            if mode == "open_loop":
                res = asyncio.run(_open_loop(urls, key, bodies, args.rate))
                res["offered_per_s"] = args.rate
            else:
                res = asyncio.run(_closed_loop(urls, key, bodies, args.clients))
                res["clients"] = args.clients
            cpu = sum(_cpu_seconds(srv.proc.pid) for srv in servers) - cpu0
            for sampler in samplers:
                sampler.wait()
            res["server_cpu_ms_per_request"] = round(1000 * cpu / res["requests"], 2)
            client = time.process_time() - client0
            res["client_cpu_ms_per_request"] = round(1000 * client / res["requests"], 2)
            planning = 0.0
            for url in urls:
                metrics = httpx.get(f"{url}/metrics", headers=auth).text
                planning += next(
                    float(line.split()[-1])
                    for line in metrics.splitlines()
                    if line.startswith('skylanes_planning_seconds_sum{kind="groups"}')
                )
            res["planning_ms_mean"] = round(1000 * planning / res["requests"], 2)
            res["held_at_start"] = held
            res["start_s"] = ready_s
        finally:
            for srv in servers:
                srv.stop()
        results[mode] = res
        print(f"{mode}: {res}", file=sys.stderr)
    print(json.dumps(results))


if __name__ == "__main__":
    main()
