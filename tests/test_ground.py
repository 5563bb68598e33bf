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
           ([0.0] * 4, -0.05, True)]   # disarmed again ...
    for motors, z, want in seq:
        assert g.update(state(motors, z), 0.1) is want
    assert g.ground_z == 0.0  # ... a moment of idle is not yet a landing (state/segments GROUND_IDLE_S)
    for _ in range(10):  # idle for 1 s: the new reference
        assert g.update(state([0.0] * 4, -0.05), 0.1)
    assert g.ground_z == -0.05
    off = GroundGate(idle=0.05, height_m=0.5, enabled=False)
    assert not off.update(state([0.0] * 4, 0.0))


def test_a_throttle_cut_in_flight_is_not_the_ground():
    """Half a second of idle motors at 5.5 m (the Erle flight 6-11-2014_GPS_issues1 at 18.5 s) is idle, but
    the flight after it at 6 m is not "near the ground"; the first idle of a log sets the ground at once."""
    g = GroundGate(idle=0.12, height_m=0.5)
    assert g.update(state([0.06] * 4, 0.0), None) and g.ground_z == 0.0
    for z in (-3.0, -5.5):
        assert not g.update(state([0.6] * 4, z), 0.1)
    for _ in range(5):
        assert g.update(state([0.06] * 4, -5.6), 0.1) and g.reason == "idle"
    assert g.ground_z == 0.0
    assert not g.update(state([0.6] * 4, -5.9), 0.1) and g.reason is None


def test_position_jump_scores_the_attitude_and_holds_the_position():
    g = GroundGate(idle=0.12, height_m=0.5, max_speed_m_s=30.0, jump_hold_s=1.0)
    g.update(state([0.0] * 4, 0.0), None)
    a = state([0.6] * 4, -5.0)
    assert not g.update(a, None) and g.partial is None  # after a gap: no speed check
    b = state([0.6] * 4, -5.0)
    b[4] = 300.0  # 300 m in 0.1 s: an EKF jump
    b[7] = 0.2  # roll
    assert not g.update(b, 0.1) and g.reason is None and g.partial == "position_jump"
    y_hat = b.copy()
    y_hat[4], y_hat[7] = 1.0, 0.15
    xm, ym, none = g.masked(b, y_hat, None)
    assert none is None and xm[4] == 0.0 and ym[4] == 0.0 and xm[6] == -5.0  # held at the last scored
    assert xm[7] == 0.2 and ym[7] == 0.15  # the attitude as it is
    g.no_xy = True
    for _ in range(12):  # after jump_hold_s: scored whole again, but a log without x, y masks them
        g.update(state([0.6] * 4, -5.0), 0.1)
    assert g.partial == "no_position"
    c = state([0.6] * 4, -5.1)
    pred = state([0.6] * 4, -5.3)
    pred[4] = 2.0
    xm, pm = g.masked(c, pred)
    assert pm[4] == xm[4] and pm[6] == -5.3  # x y held, z scored


def _linear_10d():
    """test_evolution's small linear twin, pinned to what this test was written for: the 10-D state and the
    relative formulation (2026-12-23: the built-in model.extras [att_target, rates, velocity] gave it an
    input the synthetic flight has none of; the ground gate does not depend on the model's inputs)."""
    import torch
    from torch import nn

    from mdk_mav.config import ModelConfig, TrainConfig
    from mdk_mav.model.forecaster import Forecaster
    from mdk_mav.training.fit import fit
    from tests.test_evolution import synth_flight

    class Linear(Forecaster):
        kind = "linear-test"

        def __init__(self):
            super().__init__(ModelConfig(extras=[], formulation="relative"), history=3)
            self.lin = nn.Linear(3 * 10 + 4, 10)

        def _core(self, F, u):
            return self.lin(torch.cat([F.reshape(F.shape[0], -1), u], dim=1))

    torch.manual_seed(0)
    f = Linear()
    tcfg = TrainConfig(epochs=6, batch_size=64, lr=3e-3, patience=3, threads=1)
    fit(f, [synth_flight(800, seed=s) for s in range(3)], None, tcfg, progress=False)
    return f


def test_twin_does_not_score_or_evolve_on_ground():
    from mdk_mav.twin.runtime import Twin
    from tests.test_evolution import synth_flight

    model = _linear_10d()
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
