"""The curl walk-through of docs/service.md is docs/walkthrough.sh, run literally against a
real ``skylanes serve``: the page shows the script whole, and the statuses it shows are
the statuses the script gets."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from .server import start_server

DOCS = Path(__file__).resolve().parents[2] / "docs"
SCRIPT = DOCS / "walkthrough.sh"


def _section() -> str:
    page = (DOCS / "service.md").read_text()
    start = page.index("## A walk-through with curl")
    return page[start : page.index("\n## ", start + 1)]


def _blocks(kind: str) -> list[str]:
    return re.findall(rf"```{kind}\n(.*?)\n```", _section(), flags=re.DOTALL)


def test_the_page_shows_the_script_whole_and_in_order():
    assert "\n\n".join(_blocks("bash")) + "\n" == SCRIPT.read_text()


def _answers(out: str) -> list[tuple[int, str]]:
    """``(status, body)`` of each call, in order."""
    found = []
    body: list[str] = []
    for line in out.splitlines():
        m = re.fullmatch(r"HTTP (\d{3})", line)
        if m:
            found.append((int(m.group(1)), "\n".join(body)))
            body = []
        else:
            body.append(line)
    return found


def test_the_walkthrough_runs_literally_against_a_real_server(tmp_path: Path):
    for tool in ("bash", "curl"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed")
    db = f"sqlite:///{tmp_path / 'uss.db'}"
    server = start_server(db)
    env = {
        **os.environ,
        "USS": server.url,
        "SKYLANES_DB_URL": db,
        "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}",
    }
    try:
        done = subprocess.run(
            ["bash", str(SCRIPT)],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
            timeout=300,
            check=False,
        )
    finally:
        server.stop()
    assert done.returncode == 0, done.stderr[-3000:]
    answers = _answers(done.stdout)
    shown = [int(s) for s in re.findall(r"^HTTP (\d{3})$", "\n".join(_blocks("text")), re.M)]
    statuses = [status for status, _ in answers]
    assert statuses == shown  # what the page shows is what the script gets
    expected = [200, 201, 201, 409, 200, 404, 200, 200, 200, 200, 201, 201, 200, 200]
    in_flight = [200, 200, 202, 200, 200]
    assert statuses == [*expected, *in_flight, 401, 401, 415]
    bodies = [json.loads(b.splitlines()[-1]) for _, b in answers[:-4]]  # (after metrics)
    health, groups, path, rejected, read, hidden, listed = bodies[:7]
    activated, ended, events, freed, delivery, streets, occupancy = bodies[7:14]
    replanned, versions, reported, positions = bodies[14:18]
    assert (replanned["outcome"], replanned["version"]) == ("unchanged", 1)
    assert replanned["operation"]["id"] == groups["id"]
    assert [v["outcome"] for v in versions["versions"]] == ["approved"]
    assert versions["versions"][0]["trajectory"] == groups["trajectory"]
    assert reported == {"stored": 1, "state": "accepted", "trajectory_version": 1}
    assert positions["count"] == 1 and positions["positions"][0]["lat"] == 60.1699
    stream = answers[-4][1]
    kinds = re.findall(r"^event: (\w+)$", stream, re.M)
    ids = [int(i) for i in re.findall(r"^id: (\d+)$", stream, re.M)]
    assert kinds[0] == "accepted" and kinds[-1] == "unchanged" and "ended" in kinds
    assert ids == sorted(ids)
    assert groups["kind"] == "groups"
    assert [v["vertex"] for v in groups["visits"]][-1] == 15
    assert groups["trajectory"]["departure"]["step"] >= health["now"]["step"] + 10
    assert rejected["reason"] == "conflict"
    assert rejected["conflict"]["held_by_same_operator"] is False
    assert rejected["conflict"]["holder_operation"] is None
    assert read["id"] == path["id"]
    assert path["id"] in hidden["detail"]
    assert [o["id"] for o in listed["operations"]] == [groups["id"], path["id"]]
    assert listed["next_offset"] is None
    for summary in listed["operations"]:  # summaries: no steps unless asked for
        assert summary["trajectory"]["vertices"] is None
        assert summary["trajectory"]["departure"]["step"] > health["now"]["step"]
    assert activated["state"] == "activated"
    assert (ended["state"], ended["end_reason"]) == ("ended", "cancelled")
    assert ended["held_until"] == path["trajectory"]["departure"]  # it held nothing
    assert [(e["from_state"], e["to_state"]) for e in events["events"]] == [
        (None, "accepted"),
        ("accepted", "activated"),
        ("activated", "ended"),
    ]
    assert freed["operator"] == "other-drones"
    assert delivery["kind"] == "delivery"
    assert delivery["delivery_case"] == 1
    # an operator sees the other's flight as one operation on each of its streets, per minute
    departure = path["trajectory"]["departure"]["step"]
    assert (streets["view"], streets["interval_steps"]) == ("streets", 60)
    assert [i["start"]["step"] for i in streets["intervals"]] == [departure]
    assert streets["intervals"][0]["streets"]
    assert set(streets["intervals"][0]["operations"]) == {1}
    assert "steps" not in streets or streets["steps"] is None
    assert occupancy["view"] == "resources"
    assert [s["step"] for s in occupancy["steps"]] == [
        path["trajectory"]["departure"]["step"] + i for i in range(3)
    ]
    assert all(s["resources"] for s in occupancy["steps"])  # the other's flight
    assert 'skylanes_rejections_total{kind="path",reason="conflict"} 1.0' in done.stdout
    refusals = [json.loads(b.splitlines()[-1])["detail"] for _, b in answers[-3:]]
    assert "missing API key" in refusals[0]
    assert "Bearer" in refusals[1]
    assert "Basic" in refusals[1]
    assert "application/json" in refusals[2]
