"""The viewer's screenshot for the docs: a Miami run with a zone, in headless Chromium.

Runs the commands a user runs: ``skylanes simulate`` of the cropped Miami map (the paper
load's requests, 5 a second, 5 groups of 4, for ``--duration`` simulated seconds, seed 0)
with one 250 m circle zone over downtown, in force from step 300 and announced at step
240 (flights planned before keep their plans), then ``skylanes view``; then opens the
page in Debian's Chromium (Playwright, the flags of the page tests), moves the slider to
``--step``, turns the occupancy layer on, selects the drone with the longest flight in
the air then, and saves the screenshot.

Run with ``.venv/bin/python benchmarks/viewer_figure.py [--out docs/figures/viewer.png]``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import pandas as pd

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks._zonesets import MIAMI, miami_unit
from benchmarks.bench_viewer import FLAGS, READY, chromium

SKYLANES = Path(sys.executable).with_name("skylanes")


def _zone_file(path: Path) -> None:
    """One circle around the unit vertex nearest the middle of the graph's vertices."""
    from pyproj import Transformer

    unit = miami_unit()
    middle = np.median(unit.xyz[:, :2], axis=0)
    v = int(np.argmin(np.linalg.norm(unit.xyz[:, :2] - middle, axis=1)))
    to_wgs84 = Transformer.from_crs(unit.crs, "EPSG:4326", always_xy=True)
    lon, lat = to_wgs84.transform(unit.xyz[v, 0], unit.xyz[v, 1])
    feature = {
        "type": "Feature",
        "properties": {
            "id": "downtown",
            "radius_m": 250,
            "start": 300,
            "end": 3600,
            "announce": 240,
            "reason": "public event",
        },
        "geometry": {"type": "Point", "coordinates": [lon, lat]},
    }
    path.write_text(json.dumps({"type": "FeatureCollection", "features": [feature]}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", type=Path, default=Path("docs/figures/viewer.png"))
    ap.add_argument("--duration", type=float, default=900)
    ap.add_argument("--step", type=float, default=420.5)
    args = ap.parse_args()
    if not MIAMI.is_file():
        sys.exit(f"viewer_figure: {MIAMI} not found (the shared map data)")
    from playwright.sync_api import sync_playwright

    scratch = Path(tempfile.mkdtemp(prefix="viewer-figure-"))
    zones = scratch / "zones.geojson"
    _zone_file(zones)
    run = scratch / "run"
    subprocess.run(
        [str(SKYLANES), "simulate", str(MIAMI), "--crop", "--rate", "5", "--duration",
         str(args.duration), "--groups", "5", "--group-size", "4", "--seed", "0",
         "--zones", str(zones), "--out", str(run)],
        check=True, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    subprocess.run([str(SKYLANES), "view", str(run)], check=True, stdout=subprocess.DEVNULL)
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(scratch / "profile"),
            executable_path=chromium(),
            args=FLAGS,
            headless=True,
            viewport={"width": 1400, "height": 860},
        )
        page = context.new_page()
        page.goto((run / "view.html").as_uri())
        page.wait_for_function(READY)
        page.eval_on_selector(
            "#time",
            "(e, t) => { e.value = String(t); e.dispatchEvent(new Event('input')); }",
            args.step,
        )
        page.check("#layer-heat")
        page.wait_for_timeout(300)
        drawn = page.evaluate(
            "() => window.skylanesViewer.drawnIds().map((id) => "
            "[id, window.skylanesViewer.screenOf(id)])"
        )
        # the drone in mid-flight with the most of its tour still ahead
        table = pd.read_parquet(run / "schedule.parquet")
        span = table.groupby("operation_id")["t"].agg(["min", "max"])
        ahead = span["max"].where(span["min"] < args.step - 60, 0) - args.step
        op, (x, y) = max(drawn, key=lambda c: ahead.get(c[0], 0))
        box = page.locator("#map").bounding_box()
        page.mouse.click(box["x"] + x, box["y"] + y)
        page.wait_for_selector("#selected-id")
        args.out.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(args.out))
        state = page.evaluate("window.skylanesViewer.state()")
        context.close()
    print(json.dumps({"figure": str(args.out), "selected": op, **state}, default=str))
    shutil.rmtree(scratch, ignore_errors=True)


if __name__ == "__main__":
    main()
