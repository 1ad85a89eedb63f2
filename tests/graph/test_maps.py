"""load_map on every source kind, and its errors."""

from __future__ import annotations

import bz2

import numpy as np
import osmnx as ox
import pytest

from skylanes.errors import MapFormatError, MapNotFoundError, NoDrivableRoadsError, SkylanesError
from skylanes.graph import build_unit_graph, graph_stats, load_map
from skylanes.graph._osm import DRIVABLE
from tests.conftest import MIAMI_BZ2, MIAMI_PBF, needs_shared


def same_graph(a, b) -> bool:
    return (
        np.array_equal(a.node_osmid, b.node_osmid)
        and np.allclose(a.node_xyz, b.node_xyz, atol=1e-6)
        and np.array_equal(a.edge_u, b.edge_u)
        and np.array_equal(a.edge_v, b.edge_v)
        and np.array_equal(a.geom_ptr, b.geom_ptr)
        and np.allclose(a.geom_xyz, b.geom_xyz, atol=1e-6)
    )


def test_grid():
    g = load_map("grid:3x4:50")
    assert (g.n_vertices, g.n_edges) == (12, 3 * 3 + 2 * 4)
    assert g.crs is None
    assert np.allclose(g.edge_lengths(), 50.0)


@pytest.mark.parametrize(
    "spec", ["grid:3x3", "grid:0x5:10", "grid:1x1:10", "grid:axb:10", "grid:2x2:0", "grid:2x2:-5"]
)
def test_malformed_grid_spec(spec):
    with pytest.raises(MapFormatError, match="grid"):
        load_map(spec)


def test_small_osm_xml(small_osm):
    g = load_map(small_osm)
    # osmnx simplification keeps the 4 T-junctions and the centre; the 4 corners (two
    # neighbours each) and the bent shape node become interior points of polylines
    assert (g.n_vertices, g.n_edges) == (5, 8)
    assert g.crs == "EPSG:32635"  # UTM zone 35N (Helsinki)
    # the 12 streets of ~100 m (one slightly bent) survive whole; footway and building don't
    assert 1190 < g.edge_lengths().sum() < 1230
    assert not {2000, 3000, 3001, 4000} & set(g.node_osmid.tolist())
    assert (
        max(g.geometry(i).shape[0] for i in range(g.n_edges)) == 4
    )  # around a corner, via the shape node
    assert set(g.edge_osmid.tolist()) <= set(range(100, 106))
    # the one-way tertiary street is flyable both ways
    unit = build_unit_graph(g, 10)
    e = np.arange(unit.n_edges)
    assert (unit.edge_src[e ^ 1] == unit.edge_dst[e]).all()


def test_small_osm_xml_bz2_and_crop(small_osm, tmp_path):
    packed = tmp_path / "small.osm.bz2"
    packed.write_bytes(bz2.compress(small_osm.read_bytes()))
    assert same_graph(load_map(packed), load_map(small_osm))
    cropped = load_map(packed, crop_to_bounds=True)
    # the western two columns: a ring through both middle junctions, plus the chord
    assert (cropped.n_vertices, cropped.n_edges) == (2, 3)
    assert 690 < cropped.edge_lengths().sum() < 720  # 7 streets of ~100 m


def test_bbox_crop(small_osm):
    by_bbox = load_map(small_osm, bbox=(24.9399, 60.1699, 24.9427, 60.1719))
    assert same_graph(by_bbox, load_map(small_osm, crop_to_bounds=True))
    with pytest.raises(NoDrivableRoadsError, match="inside bbox"):
        load_map(small_osm, bbox=(10.0, 10.0, 10.1, 10.1))


@pytest.mark.parametrize(
    "bbox", [(1, 2, 3), (24.95, 60.1, 24.94, 60.2), ("a", 1, 2, 3), (0, -91, 1, 0)]
)
def test_bad_bbox(small_osm, bbox):
    with pytest.raises(MapFormatError, match="bbox"):
        load_map(small_osm, bbox=bbox)


def test_graphml_saved_by_osmnx_loads_as_is(small_osm, tmp_path):
    # straight from osmnx, unprojected and simplified with its own defaults
    raw = ox.graph_from_xml(small_osm)
    path = tmp_path / "small.graphml"
    ox.save_graphml(raw, path)
    g = load_map(path)
    und = ox.convert.to_undirected(raw)
    roads = [(u, v) for u, v, hw in und.edges(data="highway") if hw in DRIVABLE]
    assert len(roads) < und.number_of_edges()  # osmnx kept the footway; skylanes drops it
    assert (g.n_vertices, g.n_edges) == (len({n for e in roads for n in e}), len(roads))
    # a projected graph loads too, to the same geometry
    proj = tmp_path / "proj.graphml"
    ox.save_graphml(ox.project_graph(raw), proj)
    assert same_graph(load_map(proj), g)
    with pytest.raises(MapFormatError, match="no bounds"):
        load_map(path, crop_to_bounds=True)


def test_no_drivable_roads(tmp_path):
    path = tmp_path / "paths.osm"
    path.write_text(
        '<?xml version="1.0"?><osm version="0.6">'
        '<node id="1" lat="60.0" lon="25.0"/><node id="2" lat="60.001" lon="25.0"/>'
        '<way id="9"><nd ref="1"/><nd ref="2"/><tag k="highway" v="footway"/></way></osm>',
        encoding="utf-8",
    )
    with pytest.raises(NoDrivableRoadsError, match="no drivable roads"):
        load_map(path)


def test_missing_and_unknown(tmp_path):
    with pytest.raises(MapNotFoundError, match="not found"):
        load_map(tmp_path / "nope.osm")
    with pytest.raises(MapNotFoundError, match="not found"):
        load_map("atlantis")
    other = tmp_path / "roads.shp"
    other.write_text("x")
    with pytest.raises(MapFormatError, match="unknown map format"):
        load_map(other)
    junk = tmp_path / "junk.osm.pbf"
    junk.write_bytes(b"\x00\x00\x00\x05hello")
    with pytest.raises(MapFormatError, match="not a readable"):
        load_map(junk)
    with pytest.raises(MapFormatError, match="not a readable"):
        load_map(junk, crop_to_bounds=True)
    bad_xml = tmp_path / "bad.osm"
    bad_xml.write_text("<osm><node id=")
    with pytest.raises(SkylanesError):
        load_map(bad_xml)
    with pytest.raises(MapFormatError, match="either bbox or crop"):
        load_map("helsinki", bbox=(24, 60, 25, 61), crop_to_bounds=True)
    with pytest.raises(MapFormatError, match="cannot be cropped"):
        load_map("grid:2x2:10", crop_to_bounds=True)


@pytest.mark.parametrize("name", ["helsinki", "finland-test"])
def test_embedded_extracts(name):
    g = load_map(name)
    assert g.n_vertices > 100
    assert g.crs is not None and g.crs.startswith("EPSG:326")
    assert (g.node_osmid > 0).all()
    unit = build_unit_graph(g, 10)
    assert unit.n_edges > 10 * g.n_edges


def test_helsinki_crop_to_header_bounds():
    full = load_map("helsinki")
    cropped = load_map("helsinki", crop_to_bounds=True)
    assert 0 < cropped.n_edges <= full.n_edges


@needs_shared
def test_miami_xml_and_pbf_give_the_same_graph():
    a = load_map(MIAMI_BZ2, crop_to_bounds=True)
    b = load_map(MIAMI_PBF, crop_to_bounds=True)
    assert same_graph(a, b)
    assert a.crs == "EPSG:32617"


@needs_shared
def test_miami_cropped_sizes():
    # recorded in docs/graph.md beside the paper's Table 3 (402 / 590 / 6946 / 14264)
    unit = build_unit_graph(load_map(MIAMI_BZ2, crop_to_bounds=True), 10)
    s = graph_stats(unit)
    assert (s.spatial_vertices, s.spatial_edges) == (438, 652)
    assert (s.unit_vertices, s.unit_edges) == (8593, 17614)
    assert s.max_out_degree == 5
    w, h = s.bbox_m
    assert 2900 < w < 3100 and 2600 < h < 2700  # about 3.0 x 2.7 km


def test_2d_geometry_between_3d_nodes_gets_interpolated_altitude():
    import networkx as nx
    from shapely.geometry import LineString

    from skylanes.graph._osm import _to_arrays

    g = nx.MultiGraph()
    g.add_node(1, x=0.0, y=0.0, z=50.0)
    g.add_node(2, x=100.0, y=0.0, z=70.0)
    g.add_edge(1, 2, geometry=LineString([(0, 0), (50, 0), (100, 0)]))
    line = _to_arrays(g, crs="EPSG:32617", source="test").geometry(0)
    assert np.allclose(line[:, 2], [50.0, 60.0, 70.0])


def test_malformed_bounds(tmp_path, small_osm):
    text = small_osm.read_text().replace('minlat="', 'minlat="6.0.', 1)
    bad = tmp_path / "badbounds.osm"
    bad.write_text(text)
    with pytest.raises(MapFormatError, match="bounds"):
        load_map(bad, crop_to_bounds=True)
