"""What a zone blocks: exact cases on small graphs, and a brute force from the model."""

from __future__ import annotations

import numpy as np
import pytest
import shapely
from hypothesis import given, settings
from hypothesis import strategies as st
from pyproj import Proj, Transformer

from skylanes.errors import MapFormatError
from skylanes.graph import build_unit_graph, load_map, spatial_graph_from_segments
from skylanes.zones import Zone, blocked_geojson, blocked_resources, blocked_resources_many
from skylanes.zones._blocking import _index
from tests.nojit import examples
from tests.zones.helpers import LOCAL, disc, edges_of, grid, lonlat, square, two_layers

# grid:5x5:10: vertex r * 5 + c at (10 c, 10 r); vertex 12 is the centre (20, 20)
CENTRE_PIECES = [(11, 12), (12, 13), (7, 12), (12, 17)]


def test_a_square_in_the_middle_of_a_grid():
    unit = grid()
    b = blocked_resources(unit, square("mid", 15, 15, 25, 25))
    assert b.edges.tolist() == edges_of(unit, CENTRE_PIECES)
    assert b.vertices.tolist() == [12]
    assert b.hover_points.tolist() == [unit.n_edges + 12]
    assert b.resources.tolist() == [*b.edges.tolist(), unit.n_edges + 12]


def test_the_margin_widens_the_closure():
    unit = grid()
    b = blocked_resources(unit, square("mid", 15, 15, 25, 25, margin_m=5.5))
    # within 5.5 m of the square: the four vertices next to the centre (5 m off), not the
    # corners (7.07 m off), and every piece that touches one of the five
    around = [(2, 7), (6, 7), (7, 8), (6, 11), (10, 11), (11, 16)]
    around += [(8, 13), (13, 14), (13, 18), (16, 17), (17, 18), (17, 22)]
    assert b.edges.tolist() == edges_of(unit, CENTRE_PIECES + around)
    assert b.vertices.tolist() == [7, 11, 12, 13, 17]


def test_a_circle_blocks_what_its_radius_reaches():
    unit = grid()
    # 4 m around (20, 15): the middle of piece 7-12 only, no vertex
    b = blocked_resources(unit, disc("c", 20, 15, 4.0))
    assert b.edges.tolist() == edges_of(unit, [(7, 12)])
    assert b.vertices.tolist() == []
    # with a 1.5 m margin it reaches vertex 12 (5 m off) and the pieces that meet there
    b = blocked_resources(unit, disc("c", 20, 15, 4.0, margin_m=1.5))
    assert b.vertices.tolist() == [7, 12]
    assert set(b.edges.tolist()) >= set(edges_of(unit, CENTRE_PIECES))


def test_the_band_picks_the_layer():
    unit = two_layers()
    lower = set(range(9))
    whole = square("all", -5, -5, 25, 25, lower_m=0, upper_m=30)
    b = blocked_resources(unit, whole)
    src, dst = unit.edge_src[b.edges], unit.edge_dst[b.edges]
    z = unit.xyz[:, 2]
    # every piece of the lower layer, and the vertical ones that start in it
    assert set(b.vertices.tolist()) == {v for v in range(unit.n_vertices) if z[v] <= 30}
    assert (np.minimum(z[src], z[dst]) <= 30).all()
    low_pieces = {
        e for e in range(unit.n_edges) if min(z[unit.edge_src[e]], z[unit.edge_dst[e]]) <= 30
    }
    assert set(b.edges.tolist()) == low_pieces
    assert {
        int(unit.vertex_spatial[v]) for v in b.vertices if unit.vertex_spatial[v] >= 0
    } == lower
    # a band over the upper layer only: its pieces and the top of the vertical ones
    high = blocked_resources(unit, square("high", -5, -5, 25, 25, lower_m=45, upper_m=60))
    assert (np.maximum(z[unit.edge_src[high.edges]], z[unit.edge_dst[high.edges]]) >= 45).all()
    assert not set(high.vertices.tolist()) & set(b.vertices.tolist())
    # the vertical segments are cut into 10 m pieces: a band between the layers blocks the
    # three pieces from 20 to 50 m of each, and the hover points at 30 and 40 m
    mid = blocked_resources(unit, square("mid", -5, -5, 25, 25, lower_m=25, upper_m=45))
    assert sorted(set(z[mid.vertices].tolist())) == [30.0, 40.0]
    assert mid.vertices.shape[0] == 18
    assert mid.edges.shape[0] == 9 * 3 * 2
    assert (unit.xyz[unit.edge_src[mid.edges], :2] == unit.xyz[unit.edge_dst[mid.edges], :2]).all()


def test_a_zone_outside_the_map_blocks_nothing():
    unit = grid()
    far = Zone.circle("far", (100.0, 45.0), 1000.0)  # the other side of the globe
    near = square("beside", 100, 100, 200, 200)
    for zone in (far, near):
        b = blocked_resources(unit, zone)
        assert b.edges.size == 0
        assert b.vertices.size == 0


def test_a_graph_without_a_crs():
    unit = build_unit_graph(load_map("grid:2x2:10"), d=10)
    with pytest.raises(MapFormatError, match="no geographic reference"):
        blocked_resources(unit, disc("c", 0, 0, 1))
    b = blocked_resources(unit, disc("c", 0, 0, 1), crs=LOCAL)
    assert b.vertices.tolist() == [0]


def test_the_trees_are_built_once_per_graph():
    unit = grid()
    first = _index(unit)
    blocked_resources_many(unit, [disc("a", 0, 0, 1), square("b", 0, 0, 5, 5)])
    assert _index(unit) is first
    assert _index(grid()) is not first


def test_blocked_geojson_marks_the_pieces():
    unit = grid()
    doc = blocked_geojson(unit, [square("mid", 15, 15, 25, 25), disc("c", 20, 15, 4.0)])
    marked = {
        f["properties"]["edge"]: f["properties"]["zones"]
        for f in doc["features"]
        if f["properties"]["blocked"]
    }
    assert marked == {
        **dict.fromkeys(edges_of(unit, CENTRE_PIECES)[0::2], "mid"),
        unit.find_edge(7, 12) & ~1: "mid,c",
    }
    assert all(
        f["properties"]["zones"] == "" for f in doc["features"] if not f["properties"]["blocked"]
    )


# -- against a brute force written from the model ---------------------------------------
def brute_force(unit, zone, slack):
    """Every edge and vertex, with shapely's scalar distance, the margin moved by ``slack``."""
    to_crs = Transformer.from_crs("EPSG:4326", unit.crs, always_xy=True)
    if zone.polygon is not None:
        xy = [to_crs.transform(lon, lat) for lon, lat in zone.polygon.exterior.coords]
        shape, reach = shapely.Polygon(xy), zone.margin_m
    else:
        lon, lat = zone.center
        shape = shapely.Point(*to_crs.transform(lon, lat))
        k = Proj(unit.crs).get_factors(lon, lat).tissot_semimajor
        reach = zone.radius_m * k + zone.margin_m
    reach += slack
    edges = []
    for e in range(unit.n_edges):
        a, b = unit.xyz[unit.edge_src[e]], unit.xyz[unit.edge_dst[e]]
        chord = (
            shapely.LineString([a[:2], b[:2]]) if (a[:2] != b[:2]).any() else shapely.Point(a[:2])
        )
        meets = max(a[2], b[2]) >= zone.lower_m and min(a[2], b[2]) <= zone.upper_m
        if meets and chord.distance(shape) <= reach:
            edges.append(e)
    verts = [
        v
        for v in range(unit.n_vertices)
        if zone.lower_m <= unit.xyz[v, 2] <= zone.upper_m
        and shapely.Point(unit.xyz[v, :2]).distance(shape) <= reach
    ]
    return set(edges), set(verts)


coord = st.floats(min_value=0.0, max_value=60.0, allow_nan=False)


@st.composite
def cases(draw):
    n = draw(st.integers(3, 8))
    pts = [(draw(coord), draw(coord), draw(st.sampled_from([0.0, 10.0, 40.0]))) for _ in range(n)]
    m = draw(st.integers(1, 10))
    edges = []
    for _ in range(m):
        u = draw(st.integers(0, n - 1))
        v = draw(st.integers(0, n - 1).filter(lambda k, u=u: k != u))
        if pts[u] != pts[v]:
            edges.append((u, v))
    if not edges:
        edges = [(0, 1)] if pts[0] != pts[1] else [(0, 2)]
    low = draw(st.sampled_from([-1e9, 0.0, 5.0, 20.0]))
    band = {"lower_m": low, "upper_m": low + draw(st.sampled_from([1.0, 15.0, 1e12]))}
    margin = draw(st.sampled_from([0.0, 0.5, 3.0, 12.0]))
    if draw(st.booleans()):
        k = draw(st.integers(3, 7))
        ring = [(draw(coord), draw(coord)) for _ in range(k)]
        hull = shapely.MultiPoint(ring).convex_hull
        if hull.geom_type != "Polygon" or hull.area < 1.0:
            hull = shapely.box(10, 10, 30, 25)
        xy = np.asarray(hull.exterior.coords)
        zone = Zone.from_polygon(
            "p", [lonlat(xy[:, 0], xy[:, 1]).tolist()], margin_m=margin, **band
        )
    else:
        x, y = draw(coord), draw(coord)
        zone = Zone.circle(
            "c", lonlat([x], [y])[0].tolist(), draw(st.floats(0.5, 25.0)), margin_m=margin, **band
        )
    d = draw(st.sampled_from([5.0, 10.0]))
    return pts, edges, d, zone


@settings(max_examples=examples(150, 20), deadline=None)
@given(cases())
def test_blocked_resources_equal_a_brute_force(case):
    pts, edges, d, zone = case
    unit = build_unit_graph(spatial_graph_from_segments(pts, edges, crs=LOCAL), d)
    b = blocked_resources(unit, zone)
    got_edges, got_verts = set(b.edges.tolist()), set(b.vertices.tolist())
    # within a hair of the margin, projecting only the vertices and densifying agree
    inner_edges, inner_verts = brute_force(unit, zone, -1e-4)
    outer_edges, outer_verts = brute_force(unit, zone, 1e-4)
    assert inner_edges <= got_edges <= outer_edges
    assert inner_verts <= got_verts <= outer_verts
    assert all(e ^ 1 in got_edges for e in got_edges)  # both directions of a piece
