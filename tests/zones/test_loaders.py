"""Zones from GeoJSON and EUROCAE ED-269 files, and every kind of bad input."""

from __future__ import annotations

import datetime as dt
import json
import math

import pytest

from skylanes.errors import InputError, InvalidZoneError, ZoneFileError
from skylanes.zones import MAX_VERTICES, Zone, load_zones, parse_zones

SQUARE = [[[-80.20, 25.77], [-80.19, 25.77], [-80.19, 25.78], [-80.20, 25.78], [-80.20, 25.77]]]
EPOCH = "2024-08-10T12:00:00Z"


def feature(geometry, **props):
    return {"type": "Feature", "properties": props, "geometry": geometry}


def polygon(coords=SQUARE):
    return {"type": "Polygon", "coordinates": coords}


def point(lon=-80.19, lat=25.77):
    return {"type": "Point", "coordinates": [lon, lat]}


def write(tmp_path, doc, name="zones.json"):
    path = tmp_path / name
    path.write_text(json.dumps(doc) if not isinstance(doc, str) else doc, encoding="utf-8")
    return path


def ed269(*versions):
    return {"title": "test zones", "description": "made in the test", "features": list(versions)}


def version(identifier="Z1", *, geometry=None, applicability=None, **extra):
    return {
        "identifier": identifier,
        "country": "USA",
        "name": "a test zone",
        "type": "COMMON",
        "restriction": "PROHIBITED",
        "reason": ["SENSITIVE", "EMERGENCY"],
        "zoneAuthority": [{"name": "city", "purpose": "AUTHORIZATION"}],
        "applicability": applicability or [{"permanent": "YES"}],
        "geometry": geometry
        or [
            {
                "uomDimensions": "M",
                "lowerLimit": 0,
                "lowerVerticalReference": "AGL",
                "upperLimit": 120,
                "upperVerticalReference": "AGL",
                "horizontalProjection": {"type": "Polygon", "coordinates": SQUARE},
            }
        ],
        **extra,
    }


# -- GeoJSON ---------------------------------------------------------------------------
def test_geojson_feature_collection(tmp_path):
    doc = {
        "type": "FeatureCollection",
        "features": [
            feature(
                polygon(),
                id="event",
                lower_m=0,
                upper_m=120,
                start=10,
                end=70,
                announce=5,
                margin_m=15,
                reason="a concert",
                fill="#ff0000",  # (what QGIS adds is ignored)
            ),
            feature(point(), id="fire", radius_m=300),
        ],
    }
    event, fire = load_zones(write(tmp_path, doc))
    assert event.kind == "polygon"
    assert (event.lower_m, event.upper_m, event.start, event.end, event.announce) == (
        0.0,
        120.0,
        10,
        70,
        5,
    )
    assert (event.margin_m, event.reason) == (15.0, "a concert")
    assert next(iter(event.polygon.exterior.coords)) == (-80.20, 25.77)
    assert 1.0e6 < event.area_m2 < 1.2e6  # 0.01 deg x 0.01 deg at 25.8 N
    assert fire.kind == "circle"
    assert fire.center == (-80.19, 25.77)
    assert fire.radius_m == 300.0
    assert fire.area_m2 == pytest.approx(math.pi * 300**2)
    # the defaults: ground to unlimited, from the beginning, permanent, known at once
    assert (fire.lower_m, fire.upper_m) == (-math.inf, math.inf)
    assert (fire.start, fire.end, fire.announce, fire.margin_m, fire.reason) == (
        None,
        None,
        None,
        0.0,
        "",
    )


def test_geojson_single_feature_multipolygon_and_ids(tmp_path):
    single = load_zones(write(tmp_path, {**feature(polygon()), "id": "top-level"}))
    assert [z.id for z in single] == ["top-level"]
    unnamed = parse_zones({"type": "FeatureCollection", "features": [feature(polygon())] * 2})
    assert [z.id for z in unnamed] == ["0", "1"]
    shifted = [[[x + 0.05, y] for x, y in SQUARE[0]]]
    multi = parse_zones(feature({"type": "MultiPolygon", "coordinates": [SQUARE, shifted]}, id=7))
    assert [z.id for z in multi] == ["7/0", "7/1"]


def test_geojson_round_trip_through_to_geojson():
    zones = [
        Zone.from_polygon("a", SQUARE, lower_m=10, upper_m=60, start=3, end=9, announce=1),
        Zone.circle("b", (-80.19, 25.77), 50, margin_m=5, reason="crane"),
    ]
    back = parse_zones({"type": "FeatureCollection", "features": [z.to_geojson() for z in zones]})
    assert back == zones


def test_geojson_instants_need_an_epoch_and_a_step_length(tmp_path):
    doc = feature(
        polygon(),
        id="late",
        start="2024-08-10T12:00:30Z",
        end="2024-08-10T12:01:00.5+00:00",
        announce="2024-08-10T11:59:59.5",  # (no time zone: UTC)
    )
    path = write(tmp_path, doc)
    with pytest.raises(InvalidZoneError, match="instants need a reference epoch"):
        load_zones(path)
    (zone,) = load_zones(path, epoch=EPOCH, step_s=1.0)
    # outwards: the end rounds up, the start and the announcement down
    assert (zone.start, zone.end, zone.announce) == (30, 61, -1)
    (zone,) = load_zones(path, epoch=dt.datetime(2024, 8, 10, 12, tzinfo=dt.UTC), step_s=2.0)
    assert (zone.start, zone.end, zone.announce) == (15, 31, -1)
    with pytest.raises(InvalidZoneError, match="both a reference epoch and a step length"):
        load_zones(path, epoch=EPOCH)
    with pytest.raises(InvalidZoneError, match="positive number of seconds"):
        load_zones(path, epoch=EPOCH, step_s=0.0)
    with pytest.raises(InvalidZoneError, match="not an ISO 8601 instant"):
        load_zones(path, epoch="yesterday", step_s=1.0)
    with pytest.raises(InvalidZoneError, match="neither an integer step nor an ISO 8601"):
        parse_zones(feature(polygon(), start="soon"), epoch=EPOCH, step_s=1.0)


# -- ED-269 ----------------------------------------------------------------------------
def test_ed269_polygon_permanent(tmp_path):
    (zone,) = load_zones(write(tmp_path, ed269(version())))
    assert (zone.id, zone.kind, zone.lower_m, zone.upper_m) == ("Z1", "polygon", 0.0, 120.0)
    assert (zone.start, zone.end) == (None, None)
    assert zone.reason == "SENSITIVE, EMERGENCY"
    assert zone.polygon.equals(Zone.from_polygon("x", SQUARE).polygon)


def test_ed269_circle_in_feet_with_a_time_window(tmp_path):
    circle = {
        "uomDimensions": "FT",
        "lowerLimit": 100,
        "lowerVerticalReference": "AMSL",
        "upperLimit": 400,
        "upperVerticalReference": "AMSL",
        "horizontalProjection": {"type": "Circle", "center": [-80.19, 25.77], "radius": 1000},
    }
    window = {
        "permanent": "NO",
        "startDateTime": "2024-08-10T12:10:00Z",
        "endDateTime": "2024-08-10T13:00:00Z",
    }
    path = write(tmp_path, ed269(version("C1", geometry=[circle], applicability=[window])))
    with pytest.raises(InvalidZoneError, match="instants need a reference epoch"):
        load_zones(path)
    (zone,) = load_zones(path, epoch=EPOCH, step_s=1.0)
    assert zone.kind == "circle"
    assert zone.center == (-80.19, 25.77)
    assert zone.radius_m == pytest.approx(304.8)
    assert (zone.lower_m, zone.upper_m) == (pytest.approx(30.48), pytest.approx(121.92))
    assert (zone.start, zone.end) == (600, 3600)


def test_ed269_several_volumes_and_periods_and_no_restriction(tmp_path):
    low = version()["geometry"][0]
    high = {**low, "lowerLimit": 200, "upperLimit": 300}
    periods = [
        {"permanent": "NO", "startDateTime": EPOCH, "endDateTime": "2024-08-10T12:00:10Z"},
        {"permanent": "NO", "startDateTime": "2024-08-10T12:00:20Z"},
    ]
    doc = ed269(
        version("MULTI", geometry=[low, high], applicability=periods),
        version("FREE", restriction="NO_RESTRICTION"),
    )
    zones = load_zones(write(tmp_path, doc), epoch=EPOCH, step_s=1.0)
    assert [(z.id, z.start, z.end, z.lower_m) for z in zones] == [
        ("MULTI/0/0", 0, 10, 0.0),
        ("MULTI/0/1", 0, 10, 200.0),
        ("MULTI/1/0", 20, None, 0.0),
        ("MULTI/1/1", 20, None, 200.0),
    ]


def test_ed269_uas_zone_list_variant():
    zones = parse_zones({"formatVersion": "1.0", "UASZoneList": [version("L1")]})
    assert [z.id for z in zones] == ["L1"]


def test_ed269_fields_are_checked_by_its_types():
    with pytest.raises(InvalidZoneError, match=r"not a valid ED-269 document.*restriction"):
        parse_zones(ed269(version(restriction="MAYBE")))
    with pytest.raises(InvalidZoneError, match=r"not a valid ED-269 document.*Required field"):
        parse_zones(ed269({"identifier": "X"}))


# -- bad input -------------------------------------------------------------------------
BAD = [
    # self-intersecting (a bow tie)
    (
        feature(polygon([[[0, 0], [1, 1], [1, 0], [0, 1], [0, 0]]])),
        "not valid: Self-intersection",
    ),
    # degenerate: collinear, or a repeated point
    (feature(polygon([[[0, 0], [1, 0], [2, 0], [0, 0]]])), "degenerate"),
    (feature(polygon([[[0, 0], [0, 0], [0, 0], [0, 0]]])), "degenerate"),
    (feature(polygon([[[0, 0], [1, 0]]])), "malformed"),
    (feature(polygon([])), "exterior ring"),
    (feature(polygon(), lower_m=100, upper_m=100), "lower_m .* must be below upper_m"),
    (feature(polygon(), lower_m=120, upper_m=0), "must be below"),
    (feature(polygon(), lower_m="low"), "lower_m must be a number"),
    (feature(polygon(), start=10, end=10), r"ends \(step 10\) before it starts"),
    (feature(polygon(), start=10, end=5), "before it starts"),
    (feature(polygon(), start=10, announce=11), "announced at step 11, after it starts"),
    (feature(polygon(), announce=3), "after it starts \\(the beginning\\)"),
    (feature(polygon(), margin_m=-1), "margin_m must be a finite number >= 0"),
    (feature(polygon(), start=1.5), "start must be an integer step or an ISO 8601 instant"),
    (feature(point()), "radius_m"),
    (feature(point(), radius_m=0), "radius_m must be a positive"),
    (feature(point(), radius_m=60_000), "km², more than the 10,000 km² allowed"),
    (feature(point(lon=200)), "radius_m"),
    (feature(point(lon=200), radius_m=5), "not a WGS84"),
    (feature(polygon([[[0, 0], [1, 0], [1, 1], [0, 1], [0, 0]]])), "km², more than"),
    (feature(polygon([[[0, 100], [1, 100], [1, 101], [0, 100]]])), "latitude in \\[-90, 90\\]"),
    (feature({"type": "LineString", "coordinates": [[0, 0], [1, 1]]}), "is not a zone"),
    (feature(None), "no geometry"),
    (feature(polygon(), id=""), "id must be a non-empty"),
    ({"type": "FeatureCollection", "features": [feature(polygon(), id="a")] * 2}, "two zones"),
    ({"type": "FeatureCollection"}, "needs a list of features"),
]


@pytest.mark.parametrize(("doc", "message"), BAD)
def test_bad_zones_are_refused_with_a_clear_message(tmp_path, doc, message):
    with pytest.raises(InvalidZoneError, match=message) as info:
        load_zones(write(tmp_path, doc))
    assert isinstance(info.value, InputError)
    assert "\n" not in str(info.value)


def test_more_than_the_vertex_limit():
    n = MAX_VERTICES + 1
    ring = [
        [
            -80.19 + 0.01 * math.cos(2 * math.pi * k / n),
            25.77 + 0.01 * math.sin(2 * math.pi * k / n),
        ]
        for k in range(n)
    ]
    with pytest.raises(InvalidZoneError, match="1,001 vertices, more than the 1,000 allowed"):
        Zone.from_polygon("many", [[*ring, ring[0]]])
    assert Zone.from_polygon("enough", [[*ring[:-1], ring[0]]]).kind == "polygon"


def test_a_zone_needs_one_shape():
    with pytest.raises(InvalidZoneError, match="either a polygon or a circle"):
        Zone("nothing")
    square = Zone.from_polygon("x", SQUARE).polygon
    with pytest.raises(InvalidZoneError, match="either a polygon or a circle"):
        Zone("both", polygon=square, center=(0.0, 0.0), radius_m=1.0)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("not json at all", "is not JSON"),
        ('{"type": "Topology"}', "neither GeoJSON .* nor EUROCAE ED-269"),
        ("[1, 2, 3]", "neither GeoJSON"),
        ('{"features": "none"}', "neither GeoJSON"),
    ],
)
def test_files_that_are_not_zone_files(tmp_path, text, message):
    with pytest.raises(ZoneFileError, match=message):
        load_zones(write(tmp_path, text))


def test_a_missing_zone_file(tmp_path):
    with pytest.raises(ZoneFileError, match="cannot read zone file"):
        load_zones(tmp_path / "nowhere.geojson")
