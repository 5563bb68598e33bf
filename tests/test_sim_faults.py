"""The payload-change and stuck-motor fault models and the 10 % moment of a ramped fault (hand numbers)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mdk_mav.sim.faults import SCENARIOS, PayloadChange, StuckMotor, level_time
from mdk_mav.sim.scenario import SimRequest, draw_disturbances
from mdk_mav.sim.trajectory import build_plan


def test_payload_mass_scale():
    p = PayloadChange(magnitude=0.3, onset=10.0)
    assert p.mass_scale(9.99) == 1.0 and p.mass_scale(10.0) == pytest.approx(1.3)
    r = PayloadChange(magnitude=0.3, onset=10.0, ramp_s=4.0)
    assert r.mass_scale(11.0) == pytest.approx(1.075) and r.mass_scale(20.0) == pytest.approx(1.3)


def test_stuck_motor_holds_the_command_it_had_at_the_onset():
    s = StuckMotor(rotor=2, onset=5.0)
    cmd = np.array([500.0, 510.0, 520.0, 530.0])
    assert np.array_equal(s.apply(4.9, cmd), cmd) and s.held is None
    assert np.array_equal(s.apply(5.0, cmd), cmd) and s.held == 520.0
    out = s.apply(6.0, cmd + 100.0)
    assert out[2] == 520.0 and np.array_equal(out[[0, 1, 3]], (cmd + 100.0)[[0, 1, 3]])


def test_level_time():
    assert level_time(60.0, 0.0, 0.3) == 60.0  # abrupt: the onset
    assert level_time(60.0, 20.0, 0.4) == pytest.approx(65.0)  # 0.1 / 0.4 of the ramp
    assert level_time(60.0, 20.0, 0.05) is None  # never reaches 10 %


@pytest.mark.parametrize("scenario", ["payload-change", "stuck-motor"])
def test_new_scenarios_are_drawn(scenario):
    assert scenario in SCENARIOS
    req = SimRequest(scenario=scenario, duration=150.0, seed=3, output=Path("x.tlog"))
    plan = build_plan(req.duration, req.seed, req.trajectory, req.speed_scale)
    dist, info = draw_disturbances(req, plan)
    assert dist.fault is not None and info["kind"] == scenario and info["profile"] == "abrupt"
    assert dist.fault.onset >= 60.0
    if scenario == "payload-change":
        assert 0.2 <= info["magnitude"] <= 0.35 and dist.payload.magnitude == info["magnitude"]
    else:
        assert info["rotor"]["ardupilot_motor"] in (1, 2, 3, 4) and dist.stuck.held is None
