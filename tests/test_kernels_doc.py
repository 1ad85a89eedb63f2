"""The worked example of ``docs/kernels.md`` runs as written and shows what the kernels hold."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from skylanes.airspace import _bitmap as bm
from skylanes.airspace._blockstore import BIG
from skylanes.planners import _fast_kernel as fk
from skylanes.planners import fast as fast_module

DOC = Path(__file__).resolve().parents[1] / "docs" / "kernels.md"


def run_example(monkeypatch, capsys):
    """Run the doc's first Python block; the air it made and the last label table."""
    text = DOC.read_text(encoding="utf-8")
    code = re.search(r"```python\n(.*?)```", text, re.DOTALL)
    assert code is not None
    tables = []
    search = fk.search

    def spy(*args):
        out = search(*args)
        tables.append(out[2].copy())
        return out

    monkeypatch.setattr(fast_module.fk, "search", spy)
    scope: dict[str, object] = {}
    exec(code.group(1), scope)  # (the repository's own documentation)
    printed = capsys.readouterr().out.strip()
    comment = re.search(r"print\(plan\.trajectory\.path\(\)\)  # (.*)\n", code.group(1))
    assert comment is not None
    assert printed == comment.group(1)
    return scope["air"], tables[-1]


@pytest.mark.nojit
def test_the_worked_example_holds(monkeypatch, capsys):
    air, table = run_example(monkeypatch, capsys)
    st = air.store
    blocked = [0, 1, 2, 3, 5]  # the conflict set of h(1)
    for r in range(7):
        steps = st.pool_t[st.head[r] : st.head[r] + st.size[r]].tolist()
        counts = st.pool_c[st.head[r] : st.head[r] + st.size[r]].tolist()
        assert (steps, counts) == (([0, 1], [1, 1]) if r in blocked else ([], []))
    assert st.base.tolist() == [0, 4, 8, 12, 0, 16, 0]
    assert st.cap.tolist() == [4, 4, 4, 4, 0, 4, 0]
    assert st.head.tolist() == [1, 5, 9, 13, 0, 17, 0]
    assert st.size.tolist() == [2, 2, 2, 2, 0, 2, 0]
    assert int(st.top[0]) == 20

    bitmap = air.bitmap()
    assert bitmap.meta.tolist() == [0, 128, 0, 8192, 2, 896]
    assert [int(bitmap.bits[r * 128]) for r in range(7)] == [3, 3, 3, 3, 0, 3, 0]
    assert int(bitmap.bits.sum()) == 5 * 3 + 5 * 1  # the words, then their summary bits
    args = (bitmap.bits, bitmap.meta, st.head, st.size, st.pool_t)
    assert bm.q_next_free(*args, 0, 0) == 2

    never, unset = -BIG + 1, fk.UNSET
    settled = [  # LAY VER TIM PAR KIND DEP GND IVAL NBAG NQ WEND REF
        [0, 0, 0, -1, fk.START, 0, 1, never, -1, -1, unset, BIG],
        [0, 1, 3, 0, fk.MOVE, 2, 0, 2, -1, -1, BIG, BIG],
        [0, 2, 4, 1, fk.MOVE, 3, 0, never, -1, -1, BIG, BIG],
    ]
    assert table[:3].tolist() == settled
    goal = table[3].tolist()
    assert goal[: fk.IVAL] == [1, 2, 4, 2, fk.CLAIM, 4, 0]  # (IVAL, NBAG: never settled)
    assert goal[fk.NQ :] == [-1, unset, BIG]
    assert table.shape[0] == 4


@pytest.mark.nojit
def test_the_run_of_the_worked_example_holds():
    """The doc's run: "other" hovering at 1 during steps 0 to 9 is 3 slots in list 0."""
    from skylanes.airspace import CompiledAirspace
    from skylanes.graph import build_unit_graph, load_map
    from skylanes.trajectory import Trajectory

    air = CompiledAirspace(build_unit_graph(load_map("grid:1x3:10"), 10.0))
    air.allocate("other", Trajectory(0, [1] * 11))
    st = air.store
    assert (int(st.head[0]), int(st.size[0]), int(st.steps[0])) == (1, 3, 10)
    assert st.pool_t[1:4].tolist() == [0, 9, 9]
    assert st.pool_c[1:4].tolist() == [1, 1, 1]
    text = DOC.read_text(encoding="utf-8")
    for slot, step, count in ((1, 0, 1), (2, 9, 1), (3, 9, 1)):
        assert re.search(rf"\| {slot} +\| {step} +\| {count} +\|", text)


def test_the_debugger_session_names_the_line_of_the_queue():
    """The line ``grep`` prints in the doc's debugger session is the kernel's own."""
    text = DOC.read_text(encoding="utf-8")
    shown = re.search(r"^(\d+):(\s+lab = q_head\[slot\])$", text, re.MULTILINE)
    stop = re.search(r"^\(Pdb\) b skylanes/planners/_fast_kernel\.py:(\d+)$", text, re.MULTILINE)
    assert shown is not None
    assert stop is not None
    lines = Path(fk.__file__).read_text(encoding="utf-8").splitlines()
    assert lines[int(shown.group(1)) - 1] == shown.group(2)
    assert int(stop.group(1)) == int(shown.group(1)) + 1
