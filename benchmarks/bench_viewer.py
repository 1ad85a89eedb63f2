"""Benchmark: the airspace viewer in headless Chromium on the shared Miami map.

Two figures:

* **frames per second with 2,000 drones in the air**: the viewer playing (every frame
  redraws every drone at its interpolated position) at the busiest step of a schedule
  with at least 2,000 drones in the air at once. The Miami graph holds about 1,400
  separated drones at most under these loads, so the schedule is two independent runs
  (seeds 0 and 1) drawn together; the page draws what it is given and checks nothing,
  so its cost depends on how many drones it draws, not on their separation.
* **open time of the paper load**: ``skylanes view`` of the full 4,000 s paper load
  (``--rate 5 --groups 5 --group-size 4 --seed 0``, as bench_simulate.py runs it), then
  the time from the start of the page's navigation to its first frame drawn (the data
  decoded, the graph drawn, the drones placed), median of ``--repeat`` opens.

Chromium is Debian's (``/usr/bin/chromium`` or on the PATH), driven by Playwright, with
the flags of the page tests (tests/browser.py).

Usage::

    .venv/bin/python benchmarks/bench_viewer.py [--paper-run DIR] [--repeat 3]

``--paper-run`` takes a folder already written by the paper load's ``skylanes simulate``
(otherwise it is simulated first, which takes a minute or two).
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pandas as pd

MIAMI = Path(__file__).resolve().parents[2] / "shared" / "maps" / "miami-downtown.osm.bz2"
SKYLANES = Path(sys.executable).with_name("skylanes")
FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
READY = "() => window.skylanesViewer && window.skylanesViewer.state().frames > 0"
MEASURE = """async (seconds) => {
    const v = window.skylanesViewer;
    const f0 = v.state().frames, t0 = performance.now();
    const draw = [], drawn = [];
    await new Promise((done) => {
        const loop = () => {
            const s = v.state();
            draw.push(s.lastFrameMs);
            drawn.push(s.drawn);
            if (performance.now() - t0 < seconds * 1000) requestAnimationFrame(loop);
            else done();
        };
        requestAnimationFrame(loop);
    });
    const elapsed = (performance.now() - t0) / 1000;
    draw.sort((a, b) => a - b);
    return {
        fps: (v.state().frames - f0) / elapsed,
        draw_ms_median: draw[draw.length >> 1],
        draw_ms_p95: draw[Math.floor(draw.length * 0.95)],
        drawn_min: Math.min(...drawn),
        drawn_max: Math.max(...drawn),
    };
}"""


def chromium() -> str:
    found = shutil.which("chromium") or shutil.which("chromium-browser")
    if found is None:
        sys.exit("bench_viewer: Chromium not found (scripts/ensure-test-deps installs it)")
    return found


def busiest_step(table: pd.DataFrame) -> tuple[int, int]:
    """The step with the most operations between take-off and landing, and how many."""
    span = table.groupby("operation_id")["t"].agg(["min", "max"])
    events = (
        pd.concat([pd.Series(1, index=span["min"]), pd.Series(-1, index=span["max"])])
        .groupby(level=0)
        .sum()
        .sort_index()
    )
    running = events.cumsum()
    step = int(running.idxmax())
    return step, int(running.max())


def dense_page(unit: Any, out: Path) -> tuple[Path, int, int]:
    """Two independent runs (seeds 0 and 1) drawn together: the page, its busiest step."""
    from skylanes.schedule import schedule_table
    from skylanes.sim import PlannerOptions, WorkloadConfig, generate_requests, simulate
    from skylanes.viz.viewer import run_payload, write_page

    parts = []
    for seed in (0, 1):
        config = WorkloadConfig(rate=20, duration=500, groups=3, group_size=2, seed=seed)
        stream = generate_requests(unit, config)
        result = simulate(unit, stream, PlannerOptions(planner="fast", workers=2))
        table = schedule_table(unit, result.trajectories)
        table["operation_id"] = f"s{seed}/" + table["operation_id"].astype(str)
        parts.append(table)
    table = pd.concat(parts, ignore_index=True)
    step, count = busiest_step(table)
    data = run_payload(unit, table)
    data["title"] = "two runs of Miami"
    page = write_page(data, out / "dense.html")
    return page, step, count


def paper_run(folder: Path | None, scratch: Path) -> Path:
    if folder is not None:
        return folder
    out = scratch / "paper"
    cmd = [
        str(SKYLANES), "simulate", str(MIAMI), "--crop", "--rate", "5", "--duration", "4000",
        "--groups", "5", "--group-size", "4", "--hover", "reserved", "--semantics", "paper",
        "--seed", "0", "--workers", "2", "--out", str(out), "--json",
    ]  # fmt: skip
    print("simulating the paper load (a minute or two) ...", file=sys.stderr)
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--paper-run", type=Path, default=None)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=5.0, help="playing time measured")
    ap.add_argument("--speed", type=int, default=5, help="steps per second while playing")
    args = ap.parse_args()
    if not MIAMI.is_file():
        sys.exit(f"bench_viewer: {MIAMI} not found (the shared map data)")
    from playwright.sync_api import sync_playwright

    from skylanes.graph import open_flight_graph

    scratch = Path(tempfile.mkdtemp(prefix="bench-viewer-"))
    unit = open_flight_graph(str(MIAMI), crop=True)
    dense, step, in_air = dense_page(unit, scratch)
    run = paper_run(args.paper_run, scratch)
    t0 = time.perf_counter()
    paper_page = scratch / "paper.html"
    subprocess.run(
        [str(SKYLANES), "view", str(run), "--out", str(paper_page)],
        check=True,
        stdout=subprocess.DEVNULL,
    )
    write_s = time.perf_counter() - t0
    report: dict[str, Any] = {"chromium": chromium()}
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(scratch / "profile"),
            executable_path=chromium(),
            args=FLAGS,
            headless=True,
            viewport={"width": 1280, "height": 800},
        )
        version = context.browser.version if context.browser else "?"
        page = context.new_page()
        page.goto(dense.as_uri())
        page.wait_for_function(READY)
        page.eval_on_selector(
            "#time",
            "(e, t) => { e.value = String(t); e.dispatchEvent(new Event('input')); }",
            step - args.speed * args.seconds / 2,
        )
        page.select_option("#speed", str(args.speed))
        page.click("#play")
        runs = [page.evaluate(MEASURE, args.seconds) for _ in range(args.repeat)]
        page.close()
        best = max(runs, key=lambda r: r["fps"])
        report["dense"] = {
            "html_mb": round(dense.stat().st_size / 1e6, 1),
            "busiest_step": step,
            "in_the_air_at_it": in_air,
            "fps_median": round(statistics.median(r["fps"] for r in runs), 1),
            "draw_ms_median": round(best["draw_ms_median"], 2),
            "draw_ms_p95": round(best["draw_ms_p95"], 2),
            "drawn_min": min(r["drawn_min"] for r in runs),
            "drawn_max": max(r["drawn_max"] for r in runs),
        }
        opens = []
        for _ in range(args.repeat):
            page = context.new_page()
            w0 = time.perf_counter()
            page.goto(paper_page.as_uri())
            page.wait_for_function(READY, timeout=60_000)
            wall = time.perf_counter() - w0
            first = page.evaluate("window.skylanesViewer.state().firstFrameMs")
            ops = page.evaluate("window.skylanesViewer.state().operations")
            opens.append((first / 1000, wall))
            page.close()
        context.close()
    summary = json.loads((run / "summary.json").read_text())
    report["chromium_version"] = version
    report["paper"] = {
        "operations": ops,
        "requests": summary["requests"],
        "view_command_s": round(write_s, 2),
        "html_mb": round(paper_page.stat().st_size / 1e6, 1),
        "first_frame_s_median": round(statistics.median(o[0] for o in opens), 2),
        "goto_to_ready_s_median": round(statistics.median(o[1] for o in opens), 2),
    }
    print(json.dumps(report, indent=2))
    shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
