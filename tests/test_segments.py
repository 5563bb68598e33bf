"""state.segments: airborne labels by reason, hand-checked on small synthetic flights."""

import math

import numpy as np

from mdk_mav.state.segments import (
    AIRBORNE,
    IDLE,
    JUMP,
    NEAR_GROUND,
    TIPPED,
    AirborneGate,
    count,
    describe,
    label_segment,
    runs,
    tilt,
    training_mask,
)


def x(m, z, roll=0.0, pitch=0.0, px=0.0, n=4):
    return np.array([m] * n + [px, 0.0, z, roll, pitch, 0.0])


def test_tilt_hand_numbers():
    assert tilt(0.0, 0.0) == 0.0
    assert math.isclose(tilt(math.radians(30), 0.0), math.radians(30))
    # cos 45 * cos 45 = 0.5 -> 60 deg
    assert math.isclose(tilt(math.radians(45), math.radians(45)), math.radians(60))
    assert math.isclose(tilt(math.pi, 0.0), math.pi)  # on its back


def test_labels_take_off_flight_tip_over_and_rest():
    g = AirborneGate(idle=0.05, height_m=0.5, max_tilt_deg=60, max_speed_m_s=30, jump_hold_s=0.2)
    seq = [x(0.0, 0.0), x(0.5, -0.2), x(0.5, -2.0), x(0.5, -2.0, roll=1.2),  # 69 deg: tipped
           x(0.5, -0.1, roll=0.1),  # still tipped: it does not right itself while the motors run
           x(0.0, 0.0, roll=3.0),   # idle: on its back, motors off
           x(0.5, -0.3)]            # re-armed, 0.3 m up: near ground again
    labels = [g.update(s, 0.1) for s in seq]
    assert labels == [IDLE, NEAR_GROUND, AIRBORNE, TIPPED, TIPPED, IDLE, NEAR_GROUND]


def test_position_jump_held_then_released_and_not_across_gaps():
    g = AirborneGate(max_speed_m_s=30, jump_hold_s=0.25)
    g.update(x(0.0, 0.0), None)  # take-off point z 0
    assert g.update(x(0.5, -5.0), 0.1) == JUMP  # 50 m/s
    g = AirborneGate(max_speed_m_s=30, jump_hold_s=0.25)
    g.update(x(0.0, 0.0), None)
    labels = [g.update(x(0.5, -(1 + 0.1 * k)), 0.1) for k in range(1, 4)]  # 1 m/s climb after a 11 m/s step
    assert labels == [AIRBORNE] * 3
    jumped = g.update(x(0.5, -1.4, px=400.0), 0.1)  # GPS glitch: 400 m in 0.1 s
    held = [g.update(x(0.5, -1.5, px=400.0), 0.1) for _ in range(4)]
    assert jumped == JUMP and held == [JUMP, JUMP, AIRBORNE, AIRBORNE]  # 0.1, 0.2 <= 0.25 < 0.3
    g.forget_motion()  # a gap: the next sample's displacement is not a speed
    assert g.update(x(0.5, -1.5, px=0.0), None) == AIRBORNE


def test_disabled_gate_labels_everything_airborne():
    g = AirborneGate(enabled=False)
    assert g.update(x(0.0, 0.0), 0.1) == AIRBORNE and g.update(x(0.5, 0.0, roll=3.0), 0.1) == AIRBORNE


def test_six_motor_state_checks_every_motor():
    g = AirborneGate()
    s = x(0.0, -3.0, n=6)
    s[5] = 0.3  # one motor of six still spinning: not idle
    assert g.update(s, None) == AIRBORNE  # no take-off point known yet


def test_training_mask_cuts_the_margin_before_a_tip_over():
    lab = np.array([AIRBORNE] * 10 + [TIPPED] * 2 + [IDLE], dtype=object)
    keep = training_mask(lab, rate_hz=10.0, margin_s=0.3)
    assert keep.tolist() == [True] * 7 + [False] * 6
    assert runs(keep) == [(0, 7)]
    assert runs(np.array([0, 1, 1, 0, 1], bool)) == [(1, 3), (4, 5)]


def test_label_segment_count_and_describe():
    t = np.arange(5) * 0.1
    X = np.stack([x(0.0, 0.0), x(0.5, -0.2), x(0.5, -1.0), x(0.5, -1.1), x(0.0, -1.1)])
    lab = label_segment(t, X, AirborneGate())
    c = count([lab])
    assert c == {AIRBORNE: 2, IDLE: 2, NEAR_GROUND: 1, TIPPED: 0, JUMP: 0}
    assert describe(c, 10.0) == "airborne 0.2 s of 0.5 s; excluded: idle 0.2 s, near ground 0.1 s"
