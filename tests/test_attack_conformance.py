"""Conformance monitoring at its exact thresholds, against positions computed here."""

from __future__ import annotations

import numpy as np
import pytest

from skylanes.conformance import ConformanceSettings, FlightState
from skylanes.graph import build_unit_graph, load_map
from skylanes.trajectory import Trajectory

UNIT = build_unit_graph(load_map("grid:1x4:10"), d=10.0)  # 0 - 1 - 2 - 3 along x
XYZ = np.asarray(UNIT.xyz, dtype=float)
PLAN = Trajectory(2, [0, 1, 2, 3])  # takes off at step 2, lands at step 5


def _planned(t_s: float) -> np.ndarray:
    """The plan's position at ``t_s`` (one-second steps): along its segment, linearly."""
    i = int(np.floor(t_s)) - PLAN.t0
    a, b = XYZ[PLAN.vertices[i]], XYZ[PLAN.vertices[min(i + 1, PLAN.n_steps)]]
    return a + (t_s - np.floor(t_s)) * (b - a)


@pytest.mark.parametrize("comm_loss_s", [0.5, 1.0, 2.0])
def test_a_silence_of_exactly_the_threshold_is_conforming_and_a_longer_one_is_not(
    comm_loss_s: float,
) -> None:
    s = ConformanceSettings(comm_loss_s=comm_loss_s)
    heard = FlightState().report(s, UNIT, PLAN, 2.25, _planned(2.25))
    assert heard.state == "conforming"
    assert heard.silence(s, PLAN, 2.25 + comm_loss_s).state == "conforming"
    late = heard.silence(s, PLAN, 2.25 + comm_loss_s + 1e-9)
    assert late.state == "nonconforming" and late.reason == "comm_loss"
    # counted from the take-off when nothing was heard; nothing on the ground or landed
    assert FlightState().silence(s, PLAN, 2.0 + comm_loss_s).state == "conforming"
    assert FlightState().silence(s, PLAN, 2.0 + comm_loss_s + 1e-9).state == "nonconforming"
    assert FlightState().silence(s, PLAN, 1.99).state == "conforming"
    assert heard.silence(s, PLAN, 5.0 + comm_loss_s * 3).state == "conforming"


@pytest.mark.parametrize("t_s", [2.0, 2.5, 3.75, 4.999])
def test_a_report_exactly_at_conformance_m_conforms_and_one_beyond_does_not(t_s: float) -> None:
    s = ConformanceSettings(conformance_m=2.5)
    side = np.array([0.0, 1.0, 0.0])  # across the street
    at = FlightState().report(s, UNIT, PLAN, t_s, _planned(t_s) + 2.5 * side)
    assert at.state == "conforming" and at.deviation_m == pytest.approx(2.5)
    off = FlightState().report(s, UNIT, PLAN, t_s, _planned(t_s) + (2.5 + 1e-6) * side)
    assert off.state == "nonconforming" and off.reason == "deviation"
