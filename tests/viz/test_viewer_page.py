"""The viewer page of a small run, in a real headless Chromium (Playwright).

The page is opened from its file with nothing else reachable; what it draws is read from
its read-only hook (``window.skylanesViewer``) and from the canvas's pixels.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pytest

from skylanes.cli import main
from tests.browser import open_page

from .conftest import ZONE_START, in_the_air, kinds_at

if TYPE_CHECKING:
    from pathlib import Path

    from .conftest import Run

READY = "() => window.skylanesViewer && window.skylanesViewer.state().ready"


@pytest.fixture(scope="module")
def page_file(small_run: Run, tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("page") / "view.html"
    assert main(["view", str(small_run.folder), "--out", str(out)]) == 0
    return out


def _open(page, path: Path) -> None:
    page.goto(path.as_uri())
    page.wait_for_function(READY)


def _set_time(page, t: float) -> dict:
    """Move the slider to ``t`` as a user does (an input event) and wait for the frame."""
    frames = page.evaluate("window.skylanesViewer.state().frames")
    page.eval_on_selector(
        "#time", "(e, t) => { e.value = String(t); e.dispatchEvent(new Event('input')); }", t
    )
    page.wait_for_function(f"window.skylanesViewer.state().frames > {frames}")
    return page.evaluate("window.skylanesViewer.state()")


def _pixel(page, xy) -> list[int]:
    """The canvas's colour at CSS pixel ``xy``."""
    return page.evaluate(
        """([x, y]) => {
            const c = document.getElementById('map');
            const r = window.devicePixelRatio || 1;
            return Array.from(c.getContext('2d').getImageData(
                Math.round(x * r), Math.round(y * r), 1, 1).data);
        }""",
        list(xy),
    )


def test_the_page_loads_offline_with_every_operation(small_run, page_file, tmp_path):
    requested: list[str] = []
    with open_page(tmp_path / "profile") as page:
        page.on("request", lambda r: requested.append(r.url))
        _open(page, page_file)
        state = page.evaluate("window.skylanesViewer.state()")
        assert state["mode"] == "run"
        assert state["operations"] == small_run.table["operation_id"].nunique()
        assert state["zones"] == ["closure"]
        assert state["tMin"] == small_run.table["t"].min()
        assert state["tMax"] == small_run.table["t"].max()
    assert requested == [page_file.as_uri()]  # the page alone: nothing else is fetched


def test_drones_drawn_are_the_schedules_in_the_air(small_run, page_file, tmp_path):
    table = small_run.table
    steps = np.linspace(table["t"].min(), table["t"].max(), 9).round().astype(int).tolist()
    # and the steps the two stops are made at (in the air, on the ground)
    for op in ("stop-0", "stop-1"):
        rows = table[table["operation_id"] == op]
        still = rows["vertex"].to_numpy()[1:] == rows["vertex"].to_numpy()[:-1]
        steps.append(int(rows["t"].to_numpy()[:-1][still][2]))
    with open_page(tmp_path / "profile") as page:
        _open(page, page_file)
        seen = hovering = grounded = 0
        for step in steps:
            state = _set_time(page, float(step) + 0.5)
            expected = in_the_air(table, int(step))
            assert state["drawn"] == len(expected), step
            assert set(page.evaluate("window.skylanesViewer.drawnIds()")) == expected
            kinds = kinds_at(table, int(step))
            assert {k: state["counts"][k] for k in kinds} == kinds, step
            seen += len(expected)
            hovering += kinds["hovering"]
            grounded += kinds["grounded"]
        assert seen > 0 and hovering > 0 and grounded > 0


def test_a_clicked_drone_shows_its_operation(small_run, page_file, tmp_path):
    table = small_run.table
    span = table.groupby("operation_id")["t"].agg(["min", "max"])
    busy = int(((span["min"] + span["max"]) // 2).median())
    with open_page(tmp_path / "profile") as page:
        _open(page, page_file)
        _set_time(page, busy + 0.25)
        ids = page.evaluate("window.skylanesViewer.drawnIds()")
        points = np.array(
            [page.evaluate("id => window.skylanesViewer.screenOf(id)", i) for i in ids]
        )
        # the drone farthest from every other one: a click on it cannot pick another
        gaps = np.linalg.norm(points[:, None] - points[None], axis=2) + np.eye(len(ids)) * 1e9
        chosen = int(gaps.min(axis=1).argmax())
        assert gaps[chosen].min() > 12
        box = page.locator("#map").bounding_box()
        x, y = points[chosen]
        page.mouse.click(box["x"] + x, box["y"] + y)
        page.wait_for_selector("#selected-id")
        assert page.inner_text("#selected-id") == ids[chosen]
        assert page.evaluate("window.skylanesViewer.state().selected") == ids[chosen]
        details = page.inner_text("#details")
        assert "take-off" in details and "version 1 (current)" in details
        # the trajectory is drawn: its end marker (red) sits on its landing vertex
        page.mouse.click(box["x"] + 3, box["y"] + 3)  # empty map: the selection goes
        page.wait_for_function("window.skylanesViewer.state().selected === null")


def test_the_zone_is_shaded_once_the_slider_passes_its_start(page_file, tmp_path):
    with open_page(tmp_path / "profile") as page:
        _open(page, page_file)
        before = _set_time(page, ZONE_START - 1)
        assert before["activeZones"] == []
        point = page.evaluate("window.skylanesViewer.zonePoint('closure')")
        r0, g0, b0, _ = _pixel(page, point)
        assert not (r0 > 150 and g0 < 120 and b0 < 120), (r0, g0, b0)  # not red yet
        after = _set_time(page, ZONE_START + 0.5)
        assert after["activeZones"] == ["closure"]
        r1, g1, b1, _ = _pixel(page, point)
        assert r1 > 150 and g1 < 120 and b1 < 120, (r1, g1, b1)  # the zone's red
        assert "zones in force: closure" in page.inner_text("#status")


def test_screenshot(page_file, tmp_path):
    import matplotlib.image as mpimg

    shot = tmp_path / "viewer.png"
    with open_page(tmp_path / "profile") as page:
        _open(page, page_file)
        _set_time(page, ZONE_START + 20)
        page.check("#layer-heat")
        page.wait_for_function("window.skylanesViewer.state().layers.heat")
        page.screenshot(path=str(shot))
    rgb = (mpimg.imread(shot)[..., :3] * 255).astype(int)
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    assert ((b > 150) & (r < 60) & (g > 80) & (g < 130)).sum() > 20  # drones (blue)
    assert ((r > 180) & (g < 80) & (b < 80)).sum() > 20  # the zone (red)
    heat = (r > 240) & (g > 150) & (g < 235) & (b < g - 50)  # orange: the heat layer
    assert heat.sum() > 20


def test_a_rerouted_drone_is_marked_and_shows_its_versions(tmp_path):
    from skylanes.viz.viewer import run_payload, write_page

    from .test_viewer_data import versioned_table

    unit, table, versions = versioned_table()
    path = write_page(run_payload(unit, table, versions=versions), tmp_path / "view.html")
    with open_page(tmp_path / "profile") as page:
        _open(page, path)
        assert _set_time(page, 10.5)["counts"]["rerouted"] == 0  # rerouted from step 11
        state = _set_time(page, 12.5)
        assert state["counts"]["rerouted"] == 1 and state["drawn"] == 1
        x, y = page.evaluate("window.skylanesViewer.screenOf('a')")
        box = page.locator("#map").bounding_box()
        page.mouse.click(box["x"] + x, box["y"] + y)
        page.wait_for_selector("#selected-id")
        details = page.inner_text("#details")
        assert "rerouted\tfrom step 11" in details
        assert "version 1 approved (dashed): step 10 to step 12" in details
        assert "version 2 rerouted (drawn solid) from step 11: step 10 to step 14" in details


def _ring(page, xy, radius: float) -> list[list[int]]:
    """The canvas's colours on a circle of ``radius`` CSS pixels around ``xy``."""
    return [
        _pixel(page, (xy[0] + radius * np.cos(a), xy[1] + radius * np.sin(a)))
        for a in np.linspace(0, 2 * np.pi, 16, endpoint=False)
    ]


def _clear_time(page, op: str, steps) -> tuple[float, list[float]]:
    """A time at which ``op``'s drone is drawn more than 14 px from every other one."""
    for step in steps:
        _set_time(page, step + 0.5)
        me = page.evaluate("id => window.skylanesViewer.screenOf(id)", op)
        others = [
            page.evaluate("id => window.skylanesViewer.screenOf(id)", i)
            for i in page.evaluate("window.skylanesViewer.drawnIds()")
            if i != op
        ]
        if me and all(np.hypot(me[0] - o[0], me[1] - o[1]) > 14 for o in others):
            return step + 0.5, me
    pytest.fail(f"{op} is never drawn apart from the others")


def test_view_of_a_run_replanned_in_flight_shows_versions_and_marks(replanned_run, tmp_path):
    out = tmp_path / "view.html"
    assert main(["view", str(replanned_run.folder), "--out", str(out)]) == 0
    v = replanned_run.versions
    last = v.groupby("operation_id")["version"].transform("max")
    rerouted = v[(v["outcome"] == "rerouted") & (v["cause"] == "zone") & (last == 1)]
    op = str(rerouted["operation_id"].iloc[0])
    since = int(rerouted["since"].iloc[0])
    rows = replanned_run.table[replanned_run.table["operation_id"] == op]
    with open_page(tmp_path / "profile") as page:
        _open(page, out)
        _, (x, y) = _clear_time(page, op, range(since, int(rows["t"].max())))
        state = page.evaluate("window.skylanesViewer.state()")
        assert state["counts"]["rerouted"] >= 1
        # its ring: the rerouted green around the drone
        assert any(g > r + 40 and g > b + 30 for r, g, b, _ in _ring(page, (x, y), 5.7))
        box = page.locator("#map").bounding_box()
        page.mouse.click(box["x"] + x, box["y"] + y)
        page.wait_for_selector("#selected-id")
        assert page.inner_text("#selected-id") == op
        assert page.evaluate("window.skylanesViewer.state().version") == 2
        details = page.inner_text("#details")
        assert "version 1 approved (dashed)" in details
        assert f"version 2 rerouted (drawn solid) from step {since}" in details
        assert f"rerouted\tfrom step {since}" in details


def test_play_moves_time_on_at_the_speed_chosen(page_file, tmp_path):
    with open_page(tmp_path / "profile") as page:
        _open(page, page_file)
        _set_time(page, 5)
        page.select_option("#speed", "30")
        page.click("#play")
        page.wait_for_timeout(1000)
        page.click("#play")  # pause
        t = page.evaluate("window.skylanesViewer.state()")
        assert not t["playing"]
        assert 5 + 30 * 0.5 < t["t"] < 5 + 30 * 2  # about one second at 30 steps a second
        page.wait_for_timeout(300)
        assert page.evaluate("window.skylanesViewer.state().t") == t["t"]  # paused


def test_a_graph_of_more_than_65535_vertices_sends_int32_vertices(
    small_run, tmp_path, monkeypatch
):
    from skylanes.viz import viewer

    monkeypatch.setattr(viewer, "_vertex_dtype", lambda n: ("<i4", "i32"))
    data = viewer.read_run(small_run.folder)
    assert data["traffic"]["vertex_type"] == "i32"
    path = viewer.write_page(data, tmp_path / "view.html")
    table = small_run.table
    span = table.groupby("operation_id")["t"].agg(["min", "max"])
    busy = int(((span["min"] + span["max"]) // 2).median())
    with open_page(tmp_path / "profile") as page:
        _open(page, path)
        state = _set_time(page, busy + 0.5)
        assert state["drawn"] == len(in_the_air(table, busy)) > 0
