"""Start-up benchmark of the USS: from ``skylanes serve`` to the first answer of ``/healthz``.

Builds the cropped Miami graph once and saves it (``.npz``), then starts ``skylanes serve
GRAPH`` in a fresh process on

* an empty SQLite database, and
* a database already holding ``--operations`` operations (planned and stored by
  ``benchmarks/_prefill.py``, departing over the hour ahead), rebuilt at start-up,

``--repeat`` times each, alternated, with numba's cache warm (a first start fills it and is
not counted). The time counts from the process's creation to the first ``200`` of
``/healthz``, polled every 10 ms (``ready_s``; the server's CPU time then,
``cpu_at_ready_s``, depends less on the machine's other load), and to the answer of a
waypoint-group request sent then (``first_plan_s``); the server's own
``skylanes_startup_seconds`` metric says where it went. Prints one JSON object.

Run: ``.venv/bin/python benchmarks/bench_startup.py [--operations 10000] [--repeat 3]``.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._prefill import prefill, request_bodies
from tests.service.conftest import _free_port

from skylanes.graph import build_unit_graph, load_map, save_graph
from skylanes.service import crud
from skylanes.service.db import make_engine, make_sessionmaker

MIAMI = Path(__file__).resolve().parents[2] / "shared" / "maps" / "miami-downtown.osm.bz2"


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process (Linux /proc)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _operator_key(db_url: str) -> str:
    """The key of a new authority: it plans, and reads ``/healthz`` whole and ``/metrics``."""
    engine = make_engine(db_url)
    try:
        with make_sessionmaker(engine)() as s:
            name = f"bench-{time.monotonic_ns()}"
            _, key = crud.create_operator(s, name=name, role="authority")
    finally:
        engine.dispose()
    return key


def start_and_time(graph: Path, db_url: str, unit: Any) -> dict[str, Any]:
    """Start a server, time it to its first answers, read its start-up metric, stop it.

    ``ready_s`` is the first ``200`` of ``/healthz``; ``first_plan_s`` the answer to a
    waypoint-group request sent right then (it may wait for the kernels the warm-up is
    still loading).
    """
    key = _operator_key(db_url)
    port = _free_port()
    args = [sys.executable, "-m", "skylanes.cli", "serve", str(graph), "--db", db_url]
    args += ["--port", str(port)]
    url = f"http://127.0.0.1:{port}"
    t0 = time.perf_counter()
    with tempfile.TemporaryFile() as log:
        proc = subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=log)
        try:
            while True:
                if proc.poll() is not None:
                    log.seek(0)
                    sys.exit(f"server exited: {log.read().decode(errors='replace')[-2000:]}")
                try:
                    if httpx.get(f"{url}/healthz", timeout=1).status_code == 200:
                        break
                except httpx.TransportError:
                    pass
                time.sleep(0.01)
            ready = time.perf_counter() - t0
            cpu = _cpu_seconds(proc.pid)
            auth = {"Authorization": f"Bearer {key}"}
            now = httpx.get(f"{url}/healthz", headers=auth).json()["now"]["step"]
            body = request_bodies(unit, 1, 3, 7, now)[0]
            answer = httpx.post(f"{url}/v1/operations", json=body, headers=auth, timeout=60)
            first_plan = time.perf_counter() - t0
            if answer.status_code not in (201, 409):
                sys.exit(f"unexpected {answer.status_code}: {answer.text[:200]}")
            phases = {}
            for line in httpx.get(f"{url}/metrics", headers=auth).text.splitlines():
                if line.startswith("skylanes_startup_seconds{"):
                    name = line.split('phase="', 1)[1].split('"', 1)[0]
                    phases[name] = round(float(line.split()[-1]), 3)
            held = httpx.get(f"{url}/healthz", headers=auth).json()["operations_in_airspace"]
        finally:
            proc.terminate()
            proc.wait(10)
    return {
        "ready_s": round(ready, 3),
        "cpu_at_ready_s": round(cpu, 3),
        "first_plan_s": round(first_plan, 3),
        "held": held,
        "phases": phases,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--operations", type=int, default=10_000, help="requests to prefill")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    if not MIAMI.is_file():
        sys.exit(f"bench_startup: {MIAMI} not found (../shared is absent)")
    tmp = Path(tempfile.mkdtemp(prefix="skylanes-startup-"))
    unit = build_unit_graph(load_map(str(MIAMI), crop_to_bounds=True), d=10.0)
    graph = save_graph(unit, tmp / "miami.npz")
    full = f"sqlite:///{tmp / 'full.db'}"
    filled = prefill(full, unit, graph, args.operations)
    print(f"prefilled: {filled}", file=sys.stderr)
    start_and_time(graph, f"sqlite:///{tmp / 'warm.db'}", unit)  # fills numba's cache if empty
    runs: dict[str, list[dict[str, Any]]] = {"empty": [], "full": []}
    for i in range(args.repeat):
        empty = f"sqlite:///{tmp / f'empty{i}.db'}"
        for name, db in (("empty", empty), ("full", full)):
            res = start_and_time(graph, db, unit)
            runs[name].append(res)
            print(f"{name}: {res}", file=sys.stderr)
    out: dict[str, Any] = {
        "map": f"Miami cropped: {unit.n_vertices} vertices, {unit.n_edges} unit edges",
        "prefill": filled,
        "load_average": os.getloadavg(),
    }
    for name, rs in runs.items():
        out[name] = {
            "held": rs[-1]["held"],
            "ready_s_median": statistics.median(r["ready_s"] for r in rs),
            "ready_s": [r["ready_s"] for r in rs],
            "cpu_at_ready_s_median": statistics.median(r["cpu_at_ready_s"] for r in rs),
            "first_plan_s_median": statistics.median(r["first_plan_s"] for r in rs),
            "phases_median": {
                k: round(statistics.median(r["phases"][k] for r in rs), 3)
                for k in rs[-1]["phases"]
            },
        }
    print(json.dumps(out))


if __name__ == "__main__":
    main()
