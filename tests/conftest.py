from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# CI runs a fixed set of examples (reproducible); locally every run explores new ones
settings.register_profile("ci", derandomize=True, print_blob=True)
if os.environ.get("CI"):
    settings.load_profile("ci")

SHARED = Path(__file__).resolve().parents[1].parent / "shared"
MIAMI_BZ2 = SHARED / "maps" / "miami-downtown.osm.bz2"
MIAMI_PBF = SHARED / "maps" / "miami-downtown.osm.pbf"

needs_shared = pytest.mark.skipif(
    not MIAMI_BZ2.is_file() or not MIAMI_PBF.is_file(),
    reason=f"shared map data not found at {SHARED / 'maps'} (../shared is absent)",
)

# A small hand-written OSM XML extract near Helsinki: a 3 x 3 block of two-way
# residential streets (about 100 m apart), a one-way tertiary street, a footway and a
# building that must both be ignored, and a <bounds> element covering the western two
# thirds of the grid.
_LAT0, _LON0 = 60.1700, 24.9400
_DLAT, _DLON = 0.0009, 0.0018  # ~100 m in both directions at this latitude


def _node(i: int, r: int, c: int) -> str:
    return f'  <node id="{i}" lat="{_LAT0 + r * _DLAT:.7f}" lon="{_LON0 + c * _DLON:.7f}"/>'


def _way(i: int, refs: list[int], tags: dict[str, str]) -> str:
    nds = "".join(f'<nd ref="{r}"/>' for r in refs)
    tg = "".join(f'<tag k="{k}" v="{v}"/>' for k, v in tags.items())
    return f'  <way id="{i}">{nds}{tg}</way>'


def small_osm_xml() -> str:
    lines = ['<?xml version="1.0" encoding="UTF-8"?>', '<osm version="0.6" generator="test">']
    maxlon = _LON0 + 1.5 * _DLON
    lines.append(
        f'  <bounds minlat="{_LAT0 - 0.0001:.7f}" minlon="{_LON0 - 0.0001:.7f}" '
        f'maxlat="{_LAT0 + 2 * _DLAT + 0.0001:.7f}" maxlon="{maxlon:.7f}"/>'
    )
    nid = {}
    for r in range(3):
        for c in range(3):
            nid[r, c] = 1000 + 3 * r + c
            lines.append(_node(nid[r, c], r, c))
    # mid-block shape node on the south street between (0,0) and (0,1), slightly bent
    lines.append(
        f'  <node id="2000" lat="{_LAT0 + 0.00005:.7f}" lon="{_LON0 + 0.5 * _DLON:.7f}"/>'
    )
    # footway and building nodes
    lines.append(f'  <node id="3000" lat="{_LAT0 + 3 * _DLAT:.7f}" lon="{_LON0:.7f}"/>')
    lines.append(f'  <node id="3001" lat="{_LAT0 + 3 * _DLAT:.7f}" lon="{_LON0 + _DLON:.7f}"/>')
    for k, (dr, dc) in enumerate([(0, 0), (0, 1), (1, 1), (1, 0)]):
        lines.append(_node(4000 + k, 4 + dr, 4 + dc))
    w = 100
    for r in range(3):
        refs = [nid[r, 0], 2000, nid[r, 1], nid[r, 2]] if r == 0 else [nid[r, c] for c in range(3)]
        tags = {"highway": "residential"} if r != 1 else {"highway": "tertiary", "oneway": "yes"}
        lines.append(_way(w, refs, tags))
        w += 1
    for c in range(3):
        lines.append(_way(w, [nid[r, c] for r in range(3)], {"highway": "residential"}))
        w += 1
    lines.append(_way(w, [nid[2, 0], 3000, 3001], {"highway": "footway"}))
    lines.append(_way(w + 1, [4000, 4001, 4002, 4003, 4000], {"building": "yes"}))
    lines.append("</osm>")
    return "\n".join(lines) + "\n"


@pytest.fixture
def small_osm(tmp_path: Path) -> Path:
    path = tmp_path / "small.osm"
    path.write_text(small_osm_xml(), encoding="utf-8")
    return path
