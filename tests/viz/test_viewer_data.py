"""The viewer's data: columns decoded back equal the schedule; occupancy by brute force."""

from __future__ import annotations

import base64
import json

import numpy as np
import pandas as pd
import pytest

from skylanes.cli import main
from skylanes.errors import ScheduleError
from skylanes.viz.viewer import NEVER, page_html, read_run, run_payload, street_of_resource
from tests.zones.helpers import grid

from .conftest import MAP


def _dec(text: str, dtype: str) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), dtype=dtype)


def test_the_traffic_columns_are_the_schedule(small_run):
    data = read_run(small_run.folder)
    tr = data["traffic"]
    table = small_run.table.sort_values(["operation_id", "t"])
    ids = sorted(table["operation_id"].unique())
    assert tr["ids"] == ids
    lengths = _dec(tr["lengths"], "<i4")
    t0 = _dec(tr["t0"], "<i4")
    assert lengths.tolist() == table.groupby("operation_id").size().loc[ids].tolist()
    assert t0.tolist() == table.groupby("operation_id")["t"].min().loc[ids].tolist()
    vtype = {"u16": "<u2", "i32": "<i4"}[tr["vertex_type"]]
    assert _dec(tr["vertices"], vtype).tolist() == table["vertex"].tolist()
    air = np.unpackbits(_dec(tr["airborne"], "u1"), bitorder="little")[: len(table)]
    assert air.astype(bool).tolist() == table["airborne"].tolist()
    assert set(tr["info"]) >= {"request_id", "arrival_s", "tour_delay_s"}
    assert (_dec(tr["marks"]["rerouted"], "<i4") == NEVER).all()
    assert tr["versions"] is None
    assert [z["id"] for z in data["zones"]] == ["closure"]
    assert data["zones"][0]["start"] == 40 and _dec(data["zones"][0]["pieces"], "<i4").size


def test_occupancy_counts_each_operation_once_per_street_and_interval(small_run):
    unit = grid(MAP)
    occ = read_run(small_run.folder)["occupancy"]
    street = street_of_resource(unit)
    expected: dict[int, dict[int, set[str]]] = {}
    table = small_run.table.sort_values(["operation_id", "t"])
    first = int(table["t"].min())
    for op, rows in table.groupby("operation_id"):
        v, t, air = rows["vertex"].tolist(), rows["t"].tolist(), rows["airborne"].tolist()
        for i in range(len(v) - 1):
            if not air[i]:
                continue
            res = unit.n_edges + v[i] if v[i] == v[i + 1] else unit.find_edge(v[i], v[i + 1])
            k = (t[i] - first) // occ["interval"]
            expected.setdefault(k, {}).setdefault(int(street[res]), set()).add(op)
    starts, ptr = _dec(occ["starts"], "<i4"), _dec(occ["ptr"], "<i4")
    streets, counts = _dec(occ["streets"], "<i4"), _dec(occ["counts"], "<i4")
    got = {
        int((s - first) // occ["interval"]): dict(
            zip(
                streets[ptr[j] : ptr[j + 1]].tolist(),
                counts[ptr[j] : ptr[j + 1]].tolist(),
                strict=True,
            )
        )
        for j, s in enumerate(starts)
    }
    assert got == {k: {s: len(ops) for s, ops in v.items()} for k, v in expected.items()}
    assert occ["max"] == max(counts)


def versioned_table():
    """Operation ``a`` rerouted at step 11 (version 2), ``b`` as planned.

    The schedule holds what each flew; the versions table (as a run writes it, numbered
    from 0) every version of ``a`` and ``b``'s one.
    """
    unit = grid("grid:3x3:10")
    rows = [
        # op "a": version 1 went straight 0 -> 1 -> 2, version 2 detours from step 11
        ("a", 10, 0, True),
        ("a", 11, 1, True),
        ("a", 12, 4, True),
        ("a", 13, 5, True),
        ("a", 14, 2, False),
        ("b", 20, 8, True),
        ("b", 21, 7, False),
    ]
    table = pd.DataFrame(rows, columns=["operation_id", "t", "vertex", "airborne"])
    xyz = unit.xyz[table["vertex"]]
    table = table.assign(x=xyz[:, 0], y=xyz[:, 1], z=xyz[:, 2])
    versions = pd.DataFrame(
        [
            ("a", 0, "approved", 10, 10, None, None, [0, 1, 2], [False, False]),
            ("a", 1, "rerouted", 11, 10, 9, "zone", [0, 1, 4, 5, 2], [False] * 4),
            ("b", 0, "approved", 20, 20, None, None, [8, 7], [False]),
        ],
        columns=[
            "operation_id",
            "version",
            "outcome",
            "since",
            "take_off",
            "step",
            "cause",
            "vertices",
            "ground",
        ],
    ).astype({"step": "Int64"})
    return unit, table, versions


def test_versions_and_marks_come_from_the_versions_table():
    unit, table, versions = versioned_table()
    plain = run_payload(unit, table)["traffic"]
    assert _dec(plain["version"], "<i4").tolist() == [1, 1]
    assert plain["versions"] is None
    assert all((_dec(m, "<i4") == NEVER).all() for m in plain["marks"].values())
    tr = run_payload(unit, table, versions=versions)["traffic"]
    assert tr["ids"] == ["a", "b"]
    assert _dec(tr["version"], "<i4").tolist() == [2, 1]  # shown from 1
    assert _dec(tr["lengths"], "<i4").tolist() == [5, 2]
    assert _dec(tr["marks"]["rerouted"], "<i4").tolist() == [11, NEVER]
    for mark in ("diverted", "holding", "nonconforming"):
        assert (_dec(tr["marks"][mark], "<i4") == NEVER).all()
    old = tr["versions"]
    assert old["count"] == 2  # a's two versions (b has one: nothing to show)
    assert _dec(old["op"], "<i4").tolist() == [0, 0]
    assert _dec(old["version"], "<i4").tolist() == [1, 2]
    assert old["outcome"] == ["approved", "rerouted"]
    assert _dec(old["since"], "<i4").tolist() == [10, 11]
    assert _dec(old["vertices"], "<u2").tolist() == [0, 1, 2, 0, 1, 4, 5, 2]
    air = np.unpackbits(_dec(old["airborne"], "u1"), bitorder="little")[:8]
    assert air.tolist() == [1, 1, 0, 1, 1, 1, 1, 0]


def test_a_deviation_marks_its_drone_nonconforming_and_stretches_share_versions():
    unit, table, versions = versioned_table()
    # "a" deviated: seen at step 9, it rejoined at step 11 (its first stretch "a@0")
    first = table[(table["operation_id"] == "a") & (table["t"] <= 11)]
    table = pd.concat([first.assign(operation_id="a@0"), table[table["t"] >= 11]])
    versions = versions.assign(cause=[None, "telemetry", None])
    tr = run_payload(unit, table, versions=versions)["traffic"]
    assert tr["ids"] == ["a", "a@0", "b"]
    assert _dec(tr["version"], "<i4").tolist() == [2, 1, 1]
    assert _dec(tr["marks"]["nonconforming"], "<i4").tolist() == [9, 9, NEVER]
    assert _dec(tr["versions"]["op"], "<i4").tolist() == [0, 0, 1, 1]


def test_a_versions_table_without_trajectories_is_refused():
    unit, table, versions = versioned_table()
    with pytest.raises(ScheduleError, match="no vertices column"):
        run_payload(unit, table, versions=versions.drop(columns="vertices"))


def test_a_schedule_that_jumps_is_refused():
    unit = grid("grid:3x3:10")
    table = pd.DataFrame(
        {"operation_id": ["a", "a"], "t": [0, 1], "vertex": [0, 8], "airborne": [True, False]}
    ).assign(x=0.0, y=0.0, z=0.0)
    with pytest.raises(ScheduleError, match="no unit edge joins"):
        run_payload(unit, table)


def test_nothing_in_the_data_closes_the_script():
    unit = grid("grid:2x2:10")
    table = pd.DataFrame(
        {
            "operation_id": ["</script><b>x"] * 2,
            "t": [0, 1],
            "vertex": [0, 1],
            "airborne": [True, False],
        }
    ).assign(x=0.0, y=0.0, z=0.0)
    html = page_html(run_payload(unit, table))
    assert "</script><b>" not in html
    blob = html.split('id="skylanes-data">', 1)[1].split("</script>", 1)[0]
    assert json.loads(blob)["traffic"]["ids"] == ["</script><b>x"]


def test_view_of_a_folder_without_a_schedule_is_one_line(tmp_path, capsys):
    assert main(["view", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no schedule.parquet" in err


def test_view_writes_the_page_beside_the_run(small_run, capsys):
    assert main(["view", str(small_run.folder)]) == 0
    page = small_run.folder / "view.html"
    assert page.is_file() and "wrote" in capsys.readouterr().out
    html = page.read_text(encoding="utf-8")
    assert "<script src" not in html and "http://" not in html and "https://" not in html


def test_view_serve_serves_the_page_on_a_local_port(small_run, tmp_path):
    import os
    import socket
    import subprocess
    import sys
    import time

    import httpx

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "page.html"
    args = [sys.executable, "-m", "skylanes.cli", "view", str(small_run.folder)]
    args += ["--out", str(out), "--serve", "--port", str(port)]
    env = {**os.environ, "BROWSER": "true"}  # (no browser is opened by the test)
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, env=env)
    try:
        deadline = time.monotonic() + 60
        while True:
            try:
                answer = httpx.get(f"http://127.0.0.1:{port}/", timeout=1)
                break
            except httpx.TransportError:
                assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else ""
                assert time.monotonic() < deadline, "the page was not served within 60 s"
                time.sleep(0.2)
        assert answer.status_code == 200
        assert answer.headers["content-type"] == "text/html; charset=utf-8"
        assert answer.content == out.read_bytes()
        assert httpx.get(f"http://127.0.0.1:{port}/other", timeout=5).status_code == 404
    finally:
        proc.terminate()
        proc.wait(10)
