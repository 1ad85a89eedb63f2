"""`skylanes zones`, `verify --zones`, `graph-export --zones`, and lon/lat in schedules."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from skylanes.cli import main
from skylanes.graph import save_graph
from skylanes.schedule import COLUMNS, GEO_COLUMNS, read_schedule, schedule_table, write_schedule
from skylanes.trajectory import Trajectory
from tests.zones.helpers import LAT0, LON0, disc, grid, lonlat, square


@pytest.fixture
def graph_file(tmp_path):
    return str(save_graph(grid(), tmp_path / "grid.npz"))


@pytest.fixture
def zone_file(tmp_path):
    doc = {
        "type": "FeatureCollection",
        "features": [
            square("mid", 15, 15, 25, 25, start=0, end=50).to_geojson(),
            disc("corner", 0, 0, 1.0).to_geojson(),
        ],
    }
    path = tmp_path / "zones.geojson"
    path.write_text(json.dumps(doc), encoding="utf-8")
    return str(path)


def run(capsys, *argv):
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def test_zones_report(capsys, graph_file, zone_file):
    code, out, _ = run(capsys, "zones", graph_file, zone_file, "--json")
    assert code == 0
    report = json.loads(out)
    assert report["zones"] == 2
    # the centre's 4 pieces and vertex 12; the corner's 2 pieces and vertex 0
    assert (report["blocked_edges"], report["blocked_hover_points"]) == (12, 2)
    assert [(z["id"], z["edges"], z["hover_points"]) for z in report["per_zone"]] == [
        ("mid", 8, 1),
        ("corner", 4, 1),
    ]
    assert report["per_zone"][0]["area_m2"] == pytest.approx(100.0, rel=1e-3)
    assert report["seconds"] >= 0
    code, out, _ = run(capsys, "zones", graph_file, zone_file)
    assert code == 0
    assert "12 of 80 directed unit edges" in out
    assert "mid" in out


def test_zones_bad_input_is_one_line_and_exit_2(capsys, tmp_path, graph_file):
    bad = tmp_path / "bad.json"
    bad.write_text(
        '{"type": "FeatureCollection", "features": [{"type": "Feature", '
        '"properties": {"lower_m": 5, "upper_m": 1}, "geometry": {"type": "Point", '
        '"coordinates": [0, 0]}, "id": "x"}]}',
        encoding="utf-8",
    )
    for path in (bad, tmp_path / "missing.json"):
        code, out, err = run(capsys, "zones", graph_file, str(path))
        assert code == 2
        assert out == ""
        assert err.count("\n") == 1
        assert err.startswith("skylanes zones: error: ")
    # a grid map records no CRS
    good = tmp_path / "good.json"
    good.write_text(json.dumps(disc("c", 0, 0, 1.0).to_geojson()), encoding="utf-8")
    code, _, err = run(capsys, "zones", "grid:3x3:10", str(good))
    assert code == 2
    assert "no geographic reference" in err


def test_zones_with_instants_on_the_command_line(capsys, tmp_path, graph_file):
    doc = disc("c", 0, 0, 1.0).to_geojson()
    doc["properties"]["start"] = "2024-08-10T12:00:00Z"
    path = tmp_path / "z.json"
    path.write_text(json.dumps(doc), encoding="utf-8")
    code, _, err = run(capsys, "zones", graph_file, str(path))
    assert code == 2
    assert "--epoch" in err
    code, out, _ = run(
        capsys,
        "zones",
        graph_file,
        str(path),
        "--epoch",
        "2024-08-10T11:00:00Z",
        "--step-seconds",
        "1",
        "--json",
    )
    assert code == 0
    assert json.loads(out)["per_zone"][0]["hover_points"] == 1


def test_graph_export_marks_the_blocked_pieces(capsys, tmp_path, graph_file, zone_file):
    out_path = tmp_path / "g.geojson"
    code, _, _ = run(
        capsys, "graph-export", graph_file, "--geojson", str(out_path), "--zones", zone_file
    )
    assert code == 0
    doc = json.loads(out_path.read_text(encoding="utf-8"))
    blocked = [f["properties"] for f in doc["features"] if f["properties"]["blocked"]]
    assert sorted(p["zones"] for p in blocked) == ["corner"] * 2 + ["mid"] * 4
    assert len(doc["features"]) == 40


def test_verify_counts_zone_incursions(capsys, tmp_path, zone_file):
    unit = grid()
    # op a flies along y = 20 through the middle square during steps 0..4; b stays south
    trajectories = {"a": Trajectory(0, [10, 11, 12, 13, 14]), "b": Trajectory(0, [1, 2, 3])}
    path = write_schedule(
        schedule_table(unit, trajectories), tmp_path / "s.parquet", crs=unit.crs, d=10.0
    )
    code, out, _ = run(capsys, "verify", str(path), "--zones", zone_file, "--json")
    assert code == 1
    report = json.loads(out)
    assert report["zone_incursions"] == 2
    assert report["zone_examples"] == [
        {"operation": "a", "t": 1, "zone": "mid"},
        {"operation": "a", "t": 2, "zone": "mid"},
    ]
    code, out, _ = run(capsys, "verify", str(path), "--zones", zone_file)
    assert code == 1
    assert "zone incursion: operation 'a' in zone 'mid' at step 1" in out
    clean = write_schedule(
        schedule_table(unit, {"b": trajectories["b"]}), tmp_path / "c.csv", crs=unit.crs, d=10.0
    )
    code, out, _ = run(capsys, "verify", str(clean), "--zones", zone_file, "--json")
    assert code == 0
    assert json.loads(out)["zone_incursions"] == 0
    # without zones, nothing about them
    code, out, _ = run(capsys, "verify", str(path), "--json")
    assert code == 0
    assert "zone_incursions" not in json.loads(out)


def test_verify_zones_need_a_crs(capsys, tmp_path, zone_file):
    unit = grid()
    path = write_schedule(
        schedule_table(unit, {"a": Trajectory(0, [0, 1])}), tmp_path / "s.parquet", crs=None
    )
    code, _, err = run(capsys, "verify", str(path), "--zones", zone_file)
    assert code == 2
    assert "records no CRS" in err


# -- lon/lat in the schedule -----------------------------------------------------------
def test_schedules_carry_lon_lat(tmp_path):
    unit = grid()
    df = schedule_table(unit, {"a": Trajectory(3, [0, 1, 6])})
    assert list(df.columns) == [*COLUMNS, *GEO_COLUMNS]
    expected = lonlat(unit.xyz[[0, 1, 6], 0], unit.xyz[[0, 1, 6], 1])
    assert np.allclose(df[["lon", "lat"]].to_numpy(), expected, rtol=0, atol=1e-12)
    assert df["lon"].iloc[0] == pytest.approx(LON0)
    assert df["lat"].iloc[0] == pytest.approx(LAT0)
    for suffix in (".parquet", ".csv"):
        path = write_schedule(df, tmp_path / f"s{suffix}", crs=unit.crs, d=10.0)
        back, meta = read_schedule(path)
        assert np.allclose(back[["lon", "lat"]].to_numpy(), expected, rtol=0, atol=1e-9)
        assert meta["crs"] == unit.crs
    # any reader of the Parquet file finds the columns and the CRS without skylanes
    arrow = pq.read_table(tmp_path / "s.parquet")
    assert {"lon", "lat"} <= set(arrow.column_names)
    meta = json.loads(arrow.schema.metadata[b"skylanes"])
    assert (meta["crs"], meta["lonlat_crs"]) == (unit.crs, "EPSG:4326")


def test_a_map_without_crs_has_empty_lon_lat(tmp_path):
    from skylanes.graph import build_unit_graph, load_map

    unit = build_unit_graph(load_map("grid:2x2:10"), d=10)
    df = schedule_table(unit, {"a": Trajectory(0, [0, 1])})
    assert df["lon"].isna().all()
    assert df["lat"].isna().all()


def test_older_schedules_without_lon_lat_are_read(tmp_path):
    unit = grid()
    old = schedule_table(unit, {"a": Trajectory(0, [0, 1, 2])})[list(COLUMNS)]
    arrow = pa.Table.from_pandas(old, preserve_index=False)
    meta = {"crs": unit.crs, "d": 10.0, "columns": list(COLUMNS)}
    arrow = arrow.replace_schema_metadata({b"skylanes": json.dumps(meta).encode()})
    pq.write_table(arrow, tmp_path / "old.parquet")
    back, _ = read_schedule(tmp_path / "old.parquet")
    assert np.allclose(
        back[["lon", "lat"]].to_numpy(), lonlat(unit.xyz[[0, 1, 2], 0], unit.xyz[[0, 1, 2], 1])
    )
    old.to_csv(tmp_path / "old.csv", index=False)  # no metadata at all: empty lon/lat
    back, _ = read_schedule(tmp_path / "old.csv")
    assert back["lon"].isna().all()
    assert isinstance(back, pd.DataFrame)
