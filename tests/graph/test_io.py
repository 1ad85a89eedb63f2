"""Saving/loading built graphs and the GeoJSON export."""

from __future__ import annotations

import json

import numpy as np
import pytest

from skylanes.errors import GraphFileError, MapFormatError
from skylanes.graph import build_unit_graph, load_graph, load_map, save_graph, write_geojson
from skylanes.graph.io import _ARRAYS


def test_roundtrip(tmp_path, small_osm):
    unit = build_unit_graph(load_map(small_osm), 10)
    path = save_graph(unit, tmp_path / "g")
    assert path.name == "g.npz"
    back = load_graph(path)
    for name in _ARRAYS:
        a, b = getattr(unit, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
        assert not b.flags.writeable
    for name in ("d", "eps", "crs", "source", "spatial_vertices", "spatial_edges"):
        assert getattr(unit, name) == getattr(back, name)


def test_load_errors(tmp_path):
    with pytest.raises(GraphFileError, match="not found"):
        load_graph(tmp_path / "none.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"not a zip")
    with pytest.raises(GraphFileError, match="not a skylanes graph"):
        load_graph(junk)
    other = tmp_path / "other.npz"
    np.savez(other, a=np.zeros(3))
    with pytest.raises(GraphFileError, match="not a skylanes graph"):
        load_graph(other)
    unit = build_unit_graph(load_map("grid:2x2:10"), 10)
    path = save_graph(unit, tmp_path / "old.npz")
    with np.load(path) as data:
        arrays = dict(data)
    meta = json.loads(str(arrays["meta"]))
    meta["format_version"] = 0
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(path, **arrays)
    with pytest.raises(GraphFileError, match="version"):
        load_graph(path)


def test_geojson_export_is_wgs84(tmp_path, small_osm):
    unit = build_unit_graph(load_map(small_osm), 10)
    path = write_geojson(unit, tmp_path / "g.geojson")
    doc = json.loads(path.read_text())
    assert doc["type"] == "FeatureCollection"
    assert len(doc["features"]) == unit.n_edges // 2
    coords = np.array([c for f in doc["features"] for c in f["geometry"]["coordinates"]])
    # the test extract spans lon 24.9400-24.9436, lat 60.1700-60.1718
    assert coords[:, 0].min() > 24.9399 and coords[:, 0].max() < 24.9437
    assert coords[:, 1].min() > 60.1699 and coords[:, 1].max() < 60.1719
    f = doc["features"][0]["properties"]
    assert f["reverse_edge"] == f["edge"] + 1
    assert 0 < f["length_m"] <= 10 + 1e-6
    assert f["osm_way"] in range(100, 106)


def test_geojson_export_of_a_grid_is_refused(tmp_path):
    unit = build_unit_graph(load_map("grid:2x2:10"), 10)
    with pytest.raises(MapFormatError, match="no geographic reference"):
        write_geojson(unit, tmp_path / "g.geojson")
