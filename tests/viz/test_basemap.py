"""The basemap: the areas of the map's own OSM file, projected, clipped, drawn on demand."""

from __future__ import annotations

import base64

import numpy as np
import pandas as pd
import pytest

from skylanes.cli import main
from skylanes.errors import MapFormatError
from skylanes.graph import open_flight_graph
from skylanes.viz._basemap import basemap_payload
from skylanes.viz.viewer import run_payload, write_page
from tests.browser import open_page
from tests.conftest import (
    _DLAT,
    _DLON,
    _LAT0,
    _LON0,
    MIAMI_BZ2,
    MIAMI_PBF,
    needs_shared,
    small_osm_xml,
)
from tests.zones.helpers import grid


def _square(first_id: int, way_id: int, r0: float, c0: float, size: float, tags: str) -> str:
    corners = [(r0, c0), (r0, c0 + size), (r0 + size, c0 + size), (r0 + size, c0)]
    nodes = [
        f'  <node id="{first_id + k}" lat="{_LAT0 + r * _DLAT:.7f}" '
        f'lon="{_LON0 + c * _DLON:.7f}"/>'
        for k, (r, c) in enumerate(corners)
    ]
    refs = "".join(f'<nd ref="{first_id + k}"/>' for k in [0, 1, 2, 3, 0])
    return "\n".join([*nodes, f'  <way id="{way_id}">{refs}{tags}</way>'])


@pytest.fixture
def osm_with_areas(tmp_path):
    """The small extract with a building and a park inside its blocks."""
    extra = [
        _square(5000, 900, 0.3, 0.3, 0.4, '<tag k="building" v="yes"/>'),
        _square(5100, 901, 1.3, 1.3, 0.4, '<tag k="leisure" v="park"/>'),
    ]
    path = tmp_path / "areas.osm"
    path.write_text(small_osm_xml().replace("</osm>", "\n".join(extra) + "\n</osm>"))
    return path


def _dec(text: str, dtype: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), dtype=dtype)


def test_the_areas_of_the_osm_file_in_map_coordinates(osm_with_areas):
    unit = open_flight_graph(str(osm_with_areas))
    b = basemap_payload(unit, str(osm_with_areas))
    kinds = _dec(b["kinds"], "u1").tolist()
    # the building and the park inside; the extract's far building is clipped away
    assert sorted(kinds) == [0, 2]
    assert b["count"] == 2
    rings, points = _dec(b["polygon_rings"], "<i4"), _dec(b["ring_points"], "<i4")
    assert rings.tolist() == [0, 1, 2] and points[-1] == _dec(b["xy"], "<f4").size // 2
    xy = _dec(b["xy"], "<f4").reshape(-1, 2) + unit.xyz[:, :2].min(axis=0)
    building = xy[points[rings[kinds.index(0)]] : points[rings[kinds.index(0)] + 1]]
    # a 0.4-block square (about 40 m) between the first streets, in the graph's metres
    size = building.max(axis=0) - building.min(axis=0)
    assert np.all((size > 30) & (size < 50)), size
    lo, hi = unit.xyz[:, :2].min(axis=0), unit.xyz[:, :2].max(axis=0)
    assert np.all(building.min(axis=0) > lo) and np.all(building.max(axis=0) < hi)


def test_a_basemap_needs_an_osm_file_and_a_crs(tmp_path):
    with pytest.raises(MapFormatError, match="no geographic reference"):
        basemap_payload(open_flight_graph("grid:2x2:10"), "grid:2x2:10")
    with pytest.raises(MapFormatError, match="OpenStreetMap file"):
        basemap_payload(grid("grid:2x2:10"), str(tmp_path / "graph.npz"))


def test_view_basemap_of_a_grid_run_is_one_line(small_run, capsys):
    assert main(["view", str(small_run.folder), "--basemap"]) == 2
    assert "no geographic reference" in capsys.readouterr().err


def test_the_basemap_is_drawn_when_turned_on(osm_with_areas, tmp_path):
    unit = open_flight_graph(str(osm_with_areas))
    table = pd.DataFrame(
        {"operation_id": ["a", "a"], "t": [0, 1], "vertex": [0, 0], "airborne": [True, False]}
    ).assign(x=0.0, y=0.0, z=0.0)
    data = run_payload(unit, table)
    data["basemap"] = basemap_payload(unit, str(osm_with_areas))
    page_file = write_page(data, tmp_path / "view.html")
    xy = _dec(data["basemap"]["xy"], "<f4").reshape(-1, 2)
    middle = xy[:4].mean(axis=0)  # the first area's centre, relative to the origin
    with open_page(tmp_path / "profile") as page:
        page.goto(page_file.as_uri())
        page.wait_for_function("() => window.skylanesViewer.state().ready")
        assert page.is_visible("#layer-basemap")
        assert not page.evaluate("window.skylanesViewer.state().layers.basemap")  # off
        point = page.evaluate(
            "([x, y]) => window.skylanesViewer.toScreen(x, y)", [float(v) for v in middle]
        )
        pixel = (
            "([x, y]) => Array.from(document.getElementById('map').getContext('2d')"
            ".getImageData(Math.round(x), Math.round(y), 1, 1).data)"
        )
        assert page.evaluate(pixel, point)[3] == 0  # nothing drawn inside the block
        page.check("#layer-basemap")
        page.wait_for_function("() => window.skylanesViewer.state().layers.basemap")
        page.wait_for_timeout(100)
        r, g, b, a = page.evaluate(pixel, point)
        assert a == 255 and (r, g, b) != (255, 255, 255)
        assert max(r, g, b) - min(r, g, b) < 40 or g > r  # a building's grey or a park's green


@needs_shared
def test_the_xml_and_pbf_extracts_of_miami_give_the_same_buildings():
    unit = open_flight_graph(str(MIAMI_BZ2), crop=True)
    xml = basemap_payload(unit, str(MIAMI_BZ2))
    pbf = basemap_payload(unit, str(MIAMI_PBF))
    assert xml["count"] == pbf["count"] > 500
    assert (_dec(xml["kinds"], "u1") == 0).sum() == (_dec(pbf["kinds"], "u1") == 0).sum()
