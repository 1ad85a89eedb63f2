"""Workload generator, simulation runner, and the simulate / bench / demo commands."""

from __future__ import annotations

import itertools
import json
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from skylanes.cli import main
from skylanes.errors import ParameterError, SkylanesError
from skylanes.graph import build_unit_graph, load_map
from skylanes.graph.hops import hop_ball
from skylanes.requests import GroupRequest, MaxFlight
from skylanes.schedule import schedule_table
from skylanes.sim import (
    PlannerOptions,
    StreamRequest,
    WorkloadConfig,
    generate_requests,
    read_requests,
    simulate,
    write_requests,
)
from tests.nojit import examples

UNIT = build_unit_graph(load_map("grid:6x6:30"), 10.0)


def test_generator_is_reproducible_and_poisson():
    cfg = WorkloadConfig(rate=2.0, duration=300, groups=4, group_size=3, leg_limit=20, seed=7)
    a, b = generate_requests(UNIT, cfg), generate_requests(UNIT, cfg)
    assert [r.request for r in a] == [r.request for r in b]
    other = generate_requests(UNIT, WorkloadConfig(**{**cfg.__dict__, "seed": 8}))
    assert [r.request for r in a] != [r.request for r in other]
    assert 500 < len(a) < 700  # 600 expected
    arrivals = np.array([r.arrival_s for r in a])
    assert (np.diff(arrivals) > 0).all()
    assert abs(np.diff(arrivals).mean() - 0.5) < 0.08
    for r in a:
        assert r.request.n_groups == 4
        assert all(len(g) == 3 and len(set(g)) == 3 for g in r.request.groups)
        assert r.request.earliest_departure >= r.arrival_s
        assert MaxFlight(0, 1, 20) in r.request.constraints
        assert MaxFlight(0, 3, 60) in r.request.constraints


def test_generated_requests_are_feasible_in_the_idle_graph():
    cfg = WorkloadConfig(rate=1.0, duration=100, groups=3, group_size=2, leg_limit=15, seed=1)
    for r in generate_requests(UNIT, cfg):
        # the anchor chain: first vertex of every group, each within the leg limit of the last
        chain = [g[0] for g in r.request.groups]
        for u, v in itertools.pairwise(chain):
            assert v in set(hop_ball(UNIT.out_ptr, UNIT.out_edge, UNIT.edge_dst, u, 15).tolist())


def test_generator_gives_the_same_stream_with_and_without_the_hop_table(monkeypatch):
    from skylanes.planners import fast as fast_module

    cfg = WorkloadConfig(rate=1.0, duration=120, groups=4, group_size=2, leg_limit=12, seed=5)
    with_table = generate_requests(UNIT, cfg)
    monkeypatch.setattr(fast_module, "HOP_TABLE_MAX_VERTICES", 0)  # breadth-first balls
    assert fast_module.hop_table_of(UNIT) is None
    assert [r.request for r in generate_requests(UNIT, cfg)] == [r.request for r in with_table]


def test_every_generated_request_is_admitted_alone():
    cfg = WorkloadConfig(rate=0.5, duration=80, groups=3, group_size=2, leg_limit=15, seed=3)
    for r in generate_requests(UNIT, cfg):
        res = simulate(UNIT, [r], PlannerOptions(planner="fast", hover="reserved"))
        assert bool(res.records["admitted"].iloc[0]), r.request


@pytest.mark.parametrize("suffix", [".parquet", ".jsonl"])
def test_stream_save_and_replay(tmp_path, suffix):
    stream = generate_requests(UNIT, WorkloadConfig(rate=1, duration=30, seed=2))
    path = write_requests(stream, tmp_path / f"s{suffix}")
    back = read_requests(path)
    assert [(r.request_id, r.arrival_s, r.request) for r in back] == [
        (r.request_id, r.arrival_s, r.request) for r in stream
    ]
    with pytest.raises(SkylanesError, match="not found"):
        read_requests(tmp_path / "none.jsonl")
    (tmp_path / "bad.jsonl").write_text('{"a": 1}\n')
    with pytest.raises(SkylanesError, match="not a skylanes request stream"):
        read_requests(tmp_path / "bad.jsonl")


def test_runner_bookkeeping_on_a_hand_checked_stream():
    unit = build_unit_graph(load_map("grid:1x4:10"), 10.0)  # 0 - 1 - 2 - 3
    stream = [
        StreamRequest(0, 0.5, GroupRequest(((0,), (3,)), 1, operation_id="a")),
        StreamRequest(1, 0.7, GroupRequest(((0,), (3,)), 1, operation_id="b")),
        StreamRequest(2, 0.9, GroupRequest(((0,), (3,)), 1, (MaxFlight(0, 1, 3),), "c")),
    ]
    res = simulate(unit, stream, PlannerOptions(planner="fast", hover="free", semantics="paper"))
    rec = res.records.set_index("operation_id")
    # a flies 1..4; b must hover one step (lands at 5); c would too but may not (3 steps)
    assert rec.loc["a", "landing"] == 4 and rec.loc["a", "take_off"] == 1
    assert rec.loc["b", "landing"] == 5
    assert not rec.loc["c", "admitted"] and rec.loc["c", "reason"] == "constraint"
    s = res.summary()
    assert s["requests"] == 3 and s["admitted"] == 2
    assert s["admission_ratio"] == pytest.approx(2 / 3, abs=1e-6)
    assert s["mean_tour_delay_s"] == pytest.approx(((4 - 0.5) + (5 - 0.7)) / 2)
    assert s["peak_in_flight"] == 2
    paper = simulate(
        unit, stream, PlannerOptions(planner="paper", hover="free", semantics="paper")
    )
    assert paper.records["admitted"].tolist() == res.records["admitted"].tolist()
    with pytest.raises(ParameterError, match="paper's semantics"):
        simulate(unit, stream, PlannerOptions(planner="paper", semantics="skylanes"))
    with pytest.raises(ParameterError, match="unknown planner"):
        simulate(unit, stream, PlannerOptions(planner="magic"))


def test_simulate_cli_end_to_end(tmp_path, capsys):
    out = tmp_path / "run"
    code = main(
        [
            "simulate",
            "grid:6x6:30",
            "--rate",
            "1",
            "--duration",
            "120",
            "--groups",
            "3",
            "--group-size",
            "2",
            "--leg-limit",
            "30",
            "--seed",
            "4",
            "--out",
            str(out),
            "--json",
        ]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    summary = json.loads(captured.out)
    for key in (
        "requests",
        "admitted",
        "admission_ratio",
        "mean_tour_delay_s",
        "plan_seconds_total",
        "plan_ms_median",
        "plan_ms_p99",
        "wall_seconds",
        "peak_in_flight",
        "violations",
        "violations_with_hover",
        "min_separation_m",
    ):
        assert key in summary
    assert summary["violations"] == 0
    assert json.loads((out / "summary.json").read_text())["requests"] == summary["requests"]
    assert len(pd.read_parquet(out / "requests.parquet")) == summary["requests"]
    assert main(["verify", str(out / "schedule.parquet"), "--map", "grid:6x6:30"]) == 0
    capsys.readouterr()
    # replaying the saved stream with the paper's planner gives the same requests
    code = main(
        [
            "simulate",
            "grid:6x6:30",
            "--planner",
            "paper",
            "--requests",
            str(out / "requests.parquet"),
            "--out",
            str(tmp_path / "replay"),
            "--json",
        ]
    )
    replay = json.loads(capsys.readouterr().out)
    assert code == 0 and replay["requests"] == summary["requests"]
    assert replay["violations"] == 0


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["simulate", "grid:3x3:20", "--rate", "0", "--out", "x"], "rate must be"),
        (["simulate", "grid:3x3:20", "--groups", "1", "--out", "x"], "at least 2 groups"),
        (["simulate", "grid:3x3:20", "--duration", "-5", "--out", "x"], "duration must be"),
        (["simulate", "grid:3x3:20", "--planner", "magic", "--out", "x"], "invalid choice"),
        (["simulate", "grid:3x3:20"], "required"),
        (
            [
                "simulate",
                "grid:3x3:20",
                "--planner",
                "paper",
                "--semantics",
                "skylanes",
                "--out",
                "x",
            ],
            "paper's semantics",
        ),
        (["simulate", "grid:3x3:20", "--requests", "/none.jsonl", "--out", "x"], "not found"),
        (
            ["simulate", "grid:3x3:20", "--planner", "paper", "--clocks", "pareto", "--out", "x"],
            "needs the fast planner",
        ),
        (
            ["simulate", "grid:3x3:20", "--clocks", "exact", "--out", "x"],
            "invalid choice: 'exact'",
        ),
    ],
)
def test_simulate_bad_arguments(capsys, tmp_path, monkeypatch, argv, needle):
    monkeypatch.chdir(tmp_path)
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2
    assert needle in err
    assert len(err.strip().splitlines()) == 1


def test_bench_cli(capsys):
    code = main(
        ["bench", "grid:5x5:30", "--rate", "1", "--duration", "30", "--leg-limit", "30", "--json"]
    )
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert set(out["planners"]) == {"paper", "fast"}
    for s in out["planners"].values():
        for key in ("requests", "admitted", "plan_ms_median", "plan_ms_p99"):
            assert key in s
    assert out["planners"]["fast"]["admitted"] >= out["planners"]["paper"]["admitted"]
    assert out["speedup_median"] > 1
    assert out["clocks"] == "greedy"


def test_bench_cli_clocks_reach_the_fast_side(capsys, monkeypatch):
    from skylanes.sim import runner

    real = runner.fast_plan
    modes = []

    def spy(*args, **kwargs):
        modes.append(kwargs.get("clocks"))
        return real(*args, **kwargs)

    monkeypatch.setattr(runner, "fast_plan", spy)
    argv = ["bench", "grid:5x5:30", "--rate", "1", "--duration", "20", "--leg-limit", "30"]
    code = main([*argv, "--clocks", "pareto", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert code == 0
    assert out["clocks"] == "pareto"
    assert modes and all(m == "pareto" for m in modes)  # every fast plan of the run
    assert out["planners"]["fast"]["admitted"] >= out["planners"]["paper"]["admitted"]


def test_demo_writes_its_files(tmp_path, capsys):
    code = main(["demo", "--out", str(tmp_path / "demo"), "--duration", "60"])
    out = capsys.readouterr().out
    assert code == 0
    assert "PASSED" in out
    for name in ("routes.png", "schedule.parquet", "summary.json", "requests.parquet"):
        assert (tmp_path / "demo" / name).is_file()
    assert (tmp_path / "demo" / "routes.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(("hover", "semantics"), [("reserved", "paper"), ("free", "skylanes")])
def test_parallel_rounds_answer_every_request_on_what_came_before(hover, semantics, monkeypatch):
    """workers=2: each answer is the sequential planner's on the traffic committed before.

    Replaying the commits in order on a fresh airspace, the planner asked on that state
    gives the same verdict and (no max_flight here: the search is exact) the same
    arrival; the schedule keeps separation; two runs are identical.
    """
    from skylanes.airspace import CompiledAirspace
    from skylanes.planners.fast import fast_plan
    from skylanes.verify import check_separation

    unit = build_unit_graph(load_map("grid:4x4:20"), 10.0)
    rng = np.random.default_rng(4)
    stream = [
        StreamRequest(
            i,
            i * 0.3,
            GroupRequest(
                tuple(
                    tuple(rng.choice(unit.n_vertices, 2, replace=False).tolist()) for _ in "ab_"
                ),
                math.ceil(i * 0.3) + int(rng.integers(0, 3)),
                operation_id=f"o{i}",
                horizon=40,
            ),
        )
        for i in range(160)
    ]
    from skylanes.sim import runner

    attempts = []

    def counted(*args, **kwargs):
        attempts.append(1)
        return fast_plan(*args, **kwargs)

    monkeypatch.setattr(runner, "fast_plan", counted)
    runs = [
        simulate(
            unit,
            stream,
            PlannerOptions(planner="fast", hover=hover, semantics=semantics, workers=2),
        )
        for _ in range(2)
    ]
    assert len(attempts) > 2 * 160  # some plans met one committed before them: planned again
    a, b = (r.records.drop(columns="plan_ms") for r in runs)
    pd.testing.assert_frame_equal(a, b)
    assert {op: tr.path() for op, tr in runs[0].trajectories.items()} == {
        op: tr.path() for op, tr in runs[1].trajectories.items()
    }
    res = runs[0]
    assert res.records["request_id"].tolist() == list(range(160))  # answered in order
    assert int(res.records["admitted"].sum()) > 40
    air = CompiledAirspace(unit, hover=hover)
    for item, row in zip(stream, res.records.itertuples(), strict=True):
        now = math.floor(item.arrival_s)
        if now > air.now:
            air.advance(now)
        alone = fast_plan(air, item.request, semantics=semantics, allocate=False)
        assert alone.approved == row.admitted, item
        if row.admitted:
            tr = res.trajectories[item.request.operation_id]
            assert alone.trajectory.t_end == tr.t_end  # the same earliest arrival
            air.allocate(item.request.operation_id, tr)  # and it fits what came before
    report = check_separation(schedule_table(unit, res.trajectories), d=10.0)
    if hover == "reserved":
        assert report.violations == 0
    with pytest.raises(ParameterError, match="fast planner"):
        simulate(unit, stream[:3], PlannerOptions(planner="paper", workers=2))
    with pytest.raises(ParameterError, match="positive integer"):
        simulate(unit, stream[:3], PlannerOptions(workers=0))


@pytest.mark.nojit
@settings(max_examples=examples(100, 30), deadline=None)
@given(
    st.lists(st.integers(0, 70), min_size=1, max_size=60),
    st.integers(1, 70),
    st.integers(0, 2**32 - 1),
)
def test_compiled_ball_draw_is_the_plain_one(row, limit, seed):
    """Size and j-th vertex of a hop-table row's ball: the same as the array _ball makes."""
    from skylanes.sim.workload import _ball_at, _ball_size

    hops = np.array([row], dtype=np.uint16)
    ball = np.flatnonzero((hops[0] > 0) & (hops[0] <= limit))
    assert _ball_size(hops[0], limit) == ball.shape[0]
    if ball.size:
        j = int(np.random.default_rng(seed).integers(ball.shape[0]))
        assert _ball_at(hops[0], limit, j) == ball[j]


@pytest.mark.parametrize("workers", [1, 2])
def test_compacting_the_pool_now_and_then_changes_no_answer(monkeypatch, workers):
    from skylanes.sim import runner

    stream = generate_requests(UNIT, WorkloadConfig(rate=2.0, duration=60, groups=3, seed=4))
    kept = {"hover": "reserved", "semantics": "paper", "workers": workers}
    monkeypatch.setattr(runner, "SHRINK_EVERY", 10**9)
    plain = simulate(UNIT, stream, PlannerOptions(**kept))
    shrinks = []
    real = runner._Tidy.__call__

    def counted(self, arrival_s):
        before = self.next
        real(self, arrival_s)
        shrinks.extend([arrival_s] if self.next != before else [])

    monkeypatch.setattr(runner, "SHRINK_EVERY", 3)
    monkeypatch.setattr(runner._Tidy, "__call__", counted)
    tidied = simulate(UNIT, stream, PlannerOptions(**kept))
    assert len(shrinks) >= 10
    cols = ["request_id", "admitted", "reason", "take_off", "landing"]
    pd.testing.assert_frame_equal(plain.records[cols], tidied.records[cols])
    for op, tr in plain.trajectories.items():
        assert tidied.trajectories[op].path() == tr.path()


@pytest.mark.parametrize("workers", [1, 2])
@pytest.mark.parametrize("clocks", ["greedy", "certified", "pareto"])
def test_the_clocks_reach_every_plan_of_the_run(monkeypatch, workers, clocks):
    """Every plan of the run is made with the clocks asked for (greedy by default)."""
    from skylanes.sim import runner
    from skylanes.sim.outputs import verify_result

    modes = []
    real = runner.fast_plan

    def spy(*args, **kwargs):
        modes.append(kwargs.get("clocks"))
        return real(*args, **kwargs)

    monkeypatch.setattr(runner, "fast_plan", spy)
    stream = generate_requests(UNIT, WorkloadConfig(rate=1.0, duration=40, groups=3, seed=2))
    given = {} if clocks == "greedy" else {"clocks": clocks}
    result = simulate(UNIT, stream, PlannerOptions(hover="reserved", workers=workers, **given))
    assert modes and all(m == clocks for m in modes)
    assert result.settings.get("clocks", "greedy") == clocks
    assert verify_result(UNIT, result)["violations"] == 0


class _FirstCallCompiles:
    """A fake clock, and ``fast_plan`` whose first call in the process costs 100 s on it.

    As numba's first call of the planner's kernels does, wherever that call is made.
    """

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        import skylanes.planners.warmup
        import skylanes.sim.runner
        from skylanes.planners import fast

        self.now = 0.0
        self.calls = 0
        self.real = fast.fast_plan
        fake_time = type("FakeTime", (), {"perf_counter": staticmethod(lambda: self.now)})
        monkeypatch.setattr(skylanes.sim.runner, "time", fake_time)
        monkeypatch.setattr(skylanes.sim.runner, "fast_plan", self)
        monkeypatch.setattr(skylanes.planners.warmup, "fast_plan", self)

    def __call__(self, *args: object, **kwargs: object) -> object:
        self.calls += 1
        if self.calls == 1:
            self.now += 100.0  # compiling
        self.now += 0.001  # planning
        return self.real(*args, **kwargs)  # type: ignore[arg-type]


@pytest.mark.parametrize("workers", [1, 2])
def test_compiling_the_kernels_is_no_planning_time(monkeypatch, workers):
    clock = _FirstCallCompiles(monkeypatch)
    stream = generate_requests(UNIT, WorkloadConfig(rate=1.0, duration=8.0, seed=3))
    res = simulate(UNIT, stream, PlannerOptions(workers=workers))
    assert clock.calls > len(stream)  # the warm-up planned first
    plan_ms = res.records["plan_ms"].to_numpy()
    assert plan_ms.max() < 1000.0  # a millisecond each on the fake clock, not 100 s
    assert res.summary()["plan_seconds_total"] < 1.0
    assert res.wall_seconds < 100.0


def test_the_cli_says_when_it_compiles_the_kernels(monkeypatch, tmp_path, capsys):
    import skylanes.planners.warmup

    for cached in (False, True):
        monkeypatch.setattr(skylanes.planners.warmup, "kernels_cached", lambda c=cached: c)
        out = tmp_path / str(cached)
        assert main(["demo", "--out", str(out), "--duration", "10"]) == 0
        err = capsys.readouterr().err
        assert ("compiling the planner's kernels (first run only" in err) is not cached
