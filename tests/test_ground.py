"""Ground gate: hand-made states, and the Twin holds on-ground samples out of scoring and evolution."""

from __future__ import annotations

import numpy as np

from mdk_mav.config import Config
from mdk_mav.credibility.ground import GroundGate, on_ground


def state(motors, z):
    x = np.zeros(10)
    x[:4] = motors
    x[6] = z
    return x


def test_on_ground_hand_numbers():
    assert on_ground(state([0.0] * 4, -3.0), None, 0.05, 0.5)  # disarmed: idle at any height
    assert on_ground(state([0.04, 0.05, 0.0, 0.01], -3.0), None, 0.05, 0.5)
    assert not on_ground(state([0.06, 0.0, 0.0, 0.0], -3.0), None, 0.05, 0.5)  # one motor spinning
    assert not on_ground(state([0.5] * 4, -3.0), None, 0.05, 0.5)  # flying, ground unknown
    assert on_ground(state([0.5] * 4, -0.4), 0.0, 0.05, 0.5)  # 0.4 m above the last idle point
    assert not on_ground(state([0.5] * 4, -0.6), 0.0, 0.05, 0.5)
    assert on_ground(state([0.5] * 4, 10.2), 10.5, 0.05, 0.5)  # NED: ground at z 10.5, 0.3 m up


def test_gate_follows_take_off_and_touchdown():
    g = GroundGate(idle=0.05, height_m=0.5, enabled=True)
    seq = [([0.0] * 4, 0.0, True),     # disarmed on the pad: ground reference z = 0
           ([0.5] * 4, -0.2, True),    # spinning up, still close
           ([0.5] * 4, -2.0, False),   # flying
           ([0.5] * 4, -0.3, True),    # descending to touchdown
           ([0.0] * 4, -0.05, True)]   # disarmed again: new reference
    for motors, z, want in seq:
        assert g.update(state(motors, z)) is want
    assert g.ground_z == -0.05
    off = GroundGate(idle=0.05, height_m=0.5, enabled=False)
    assert not off.update(state([0.0] * 4, 0.0))


def test_twin_does_not_score_or_evolve_on_ground():
    from mdk_mav.twin.runtime import Twin
    from tests.test_evolution import synth_flight, trained

    model = trained()
    X = synth_flight(400, seed=3)
    X[:, 6] -= 5.0  # fly 5 m up ...
    X[:60, :4] = 0.0  # ... after 60 disarmed samples at z = -5 (the pad) ...
    X[:60, 6] = -5.0 + 5.0  # ... on the ground at z = 0
    X[300:, :4] = 0.0  # and land (disarm) at the end
    t = np.arange(len(X)) * 0.02
    # max_speed_m_s: the synthetic take-off is a 5 m teleport, which the jump check would rightly gate
    cfg = Config().replace("credibility", window=40, horizon=1, max_speed_m_s=1e4).replace(
        "evolution", background=False, cooldown_s=0.0, gamma=1.0)  # gamma 1: any scored sample triggers
    out = Twin(model, cfg).run_segment(t, X)
    assert out["ground"][:60].all() and out["ground"][300:].all() and not out["ground"][100:300].any()
    assert np.isnan(out["C"][out["ground"]]).all() and not out["triggered"][out["ground"]].any()
    assert np.isfinite(out["C"][110:300]).all() and out["triggered"][100:300].any()
    # the window after the gate starts afresh: C is undefined for its first sample
    first = np.argmax(~out["ground"])
    assert np.isnan(out["C"][first])
    rows = [Twin(model, cfg).step(t[0], X[0], new_segment=True)]
    assert rows[0].ground
    ungated = Twin(model, cfg.replace("credibility", ground_gate=False)).run_segment(t, X)
    assert not ungated["ground"].any() and np.isfinite(ungated["C"][300:]).all()
