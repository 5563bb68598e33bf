"""State assembly on hand-built MAVLink logs: every number here is checked by hand."""

from __future__ import annotations

import math

import mavgen
import numpy as np
import pytest

from mdk_mav.config import Config
from mdk_mav.state import geo
from mdk_mav.state.assembly import (
    StateAssembler,
    auto_rate,
    median_rate,
    scale_pwm,
    unwrap_step,
)
from mdk_mav.state.logs import assemble_log

T0 = 990.0  # tlog clock = autopilot boot clock + T0 (no latency) unless a test says otherwise


def cfg(**kw):
    base = {"rate_hz": 10.0}
    base.update(kw)
    return Config().replace("state", **base).state


def stream(n, boot0=10.0, dt=0.1, skip=lambda k, kind: False, t_jitter=None, local=True, gpos=False):
    """Heartbeat + ATTITUDE (roll = 0.01 k), LOCAL_POSITION_NED (x = k), SERVO_OUTPUT_RAW (pwm1 = 1000 + 10 k)
    at boot0 + dt k + 0.01 / 0.02 / 0.03."""
    recs = [(T0 + boot0 - 0.5, mavgen.heartbeat())]
    for k in range(n):
        b = boot0 + dt * k
        jit = 0.0 if t_jitter is None else t_jitter[k]
        if not skip(k, "att"):
            recs.append((T0 + b + 0.01 + jit, mavgen.attitude(round((b + 0.01) * 1000), roll=0.01 * k)))
        if local and not skip(k, "pos"):
            recs.append((T0 + b + 0.02 + jit, mavgen.local_position_ned(round((b + 0.02) * 1000), x=k)))
        if gpos and not skip(k, "pos"):
            recs.append((T0 + b + 0.02 + jit, mavgen.global_position_int(
                round((b + 0.02) * 1000), 47.0 + 1e-5 * k, 8.0, 500.0 + k)))
        if not skip(k, "servo"):
            recs.append((T0 + b + 0.03 + jit, mavgen.servo_output_raw(
                round((b + 0.03) * 1e6), [1000 + 10 * k, 1500, 2000, 900])))
    return recs


def assemble(tmp_path, recs, c=None, name="t.tlog"):
    p = mavgen.write_tlog(tmp_path / name, recs)
    return assemble_log(p, c or cfg())


# ---- pure functions ---------------------------------------------------------------------------------

def test_scale_pwm():
    assert scale_pwm(1500, 1000, 2000) == 0.5
    assert scale_pwm(1300, 1100, 1900) == 0.25
    assert scale_pwm(900, 1000, 2000) == 0.0
    assert scale_pwm(0, 1000, 2000) == 0.0
    assert scale_pwm(2100, 1000, 2000) == 1.0


def test_unwrap_step_crosses_pi():
    # raw 3.0 -> -3.0 is a +0.283 rad turn, not -6 rad
    assert unwrap_step(3.0, 3.0, -3.0) == pytest.approx(2 * math.pi - 3.0)
    u = -3.0 + 4 * math.pi
    assert unwrap_step(-3.0, u, 3.0) == pytest.approx(u - (2 * math.pi - 6.0))


def test_global_to_ned_hand_checked():
    # 0.001 deg of latitude = 6378137 m * pi/180 * 0.001 = 111.3195 m; east scales by cos(47 deg) = 0.681998
    n, e, d = geo.global_to_ned(47.001, 8.001, 510.0, 47.0, 8.0, 500.0)
    assert n == pytest.approx(111.3195, abs=1e-3)
    assert e == pytest.approx(75.9197, abs=1e-3)
    assert d == pytest.approx(-10.0)
    assert geo.global_to_ned(0.0, -179.999, 0, 0.0, 179.999, 0)[1] == pytest.approx(222.639, abs=1e-2)


def test_rates():
    assert median_rate([0.0, 0.02, 0.04, 0.06, 0.5]) == pytest.approx(50.0)
    assert median_rate([1.0]) is None
    assert auto_rate([50.0, 20.0, 50.0], 50.0) == 20.0
    assert auto_rate([200.0, 100.0, 150.0], 50.0) == 50.0
    assert auto_rate([50.0, None, 50.0], 50.0) is None


# ---- grid values -----------------------------------------------------------------------------------

def test_values_on_grid_zero_order_hold(tmp_path):
    s = assemble(tmp_path, stream(30))
    assert s.position_source == "local" and len(s.segments) == 1 and s.warnings == []
    seg = s.segments[0]
    # grid = multiples of 0.1 s on the mapped clock; the first point with all three fields is 1000.1
    assert seg.t[0] == pytest.approx(1000.1)
    assert np.allclose(np.diff(seg.t), 0.1)
    k = np.arange(len(seg))  # the point at 1000.1 + 0.1 j holds message j (sent at +0.01..0.03)
    assert np.allclose(seg.X[:, 4], k)  # x
    assert np.allclose(seg.X[:, 7], 0.01 * k, atol=1e-6)  # roll (float32 on the wire)
    assert np.allclose(seg.X[:, 0], 0.01 * k)  # m1 = (1000 + 10 k - 1000) / 1000
    assert np.allclose(seg.X[:, 1:4], [0.5, 1.0, 0.0])  # 1500 -> 0.5, 2000 -> 1, 900 clips to 0
    # message j fills grid point 1000.1 + 0.1 j; the last (j = 29) would fill 1003.0, after the log ends
    assert len(seg) == 29


def test_autopilot_clock_beats_tlog_jitter(tmp_path):
    rng = np.random.default_rng(1)
    clean = assemble(tmp_path, stream(40), name="a.tlog")
    jitter = rng.uniform(0, 0.04, 40)
    jitter[0] = 0.0  # the clock offset is anchored on the first timed message
    noisy = assemble(tmp_path, stream(40, t_jitter=jitter), name="b.tlog")
    assert np.array_equal(clean.segments[0].X, noisy.segments[0].X)
    assert np.allclose(clean.segments[0].t, noisy.segments[0].t)


def test_motor_channels_and_pwm_range(tmp_path):
    recs = [(T0, mavgen.heartbeat())]
    for k in range(10):
        b = 10.0 + 0.1 * k
        pwm = [1000, 1000, 1000, 1000, 1300, 1500, 1700, 1900]
        ms = round(b * 1000)
        recs += [(T0 + b, mavgen.attitude(ms)), (T0 + b, mavgen.local_position_ned(ms)),
                 (T0 + b, mavgen.servo_output_raw(ms * 1000, pwm))]
    s = assemble(tmp_path, recs, cfg(motor_channels=[5, 6, 7, 8], pwm_min=1100.0, pwm_max=1900.0))
    assert np.allclose(s.segments[0].X[:, :4], [0.25, 0.5, 0.75, 1.0])


def test_staleness_drops_points_and_splits(tmp_path):
    # position missing for messages 10..16 (0.7 s > max_staleness 0.5 s, < gap 1.0 s)
    s = assemble(tmp_path, stream(40, skip=lambda k, kind: kind == "pos" and 10 <= k <= 16))
    assert len(s.segments) == 2
    t, X, seg = s.concat()
    # position held from message 9 (at 1000.92) is fresh up to 1001.42: grid 1001.0 .. 1001.4 still emitted
    a, b = s.segments
    assert a.t[-1] == pytest.approx(1001.4)
    assert np.allclose(a.X[-5:, 4], 9.0)
    assert b.t[0] == pytest.approx(1001.8)  # message 17 at 1001.72 arrives -> first fresh point 1001.8
    assert b.X[0, 4] == 17.0


def test_gap_splits_segments_without_bridging(tmp_path):
    # nothing at all for messages 15..44 (3 s)
    s = assemble(tmp_path, stream(60, skip=lambda k, kind: 15 <= k <= 44))
    assert len(s.segments) == 2
    a, b = s.segments
    assert a.t[-1] < 1001.6 and b.t[0] > 1004.5
    assert b.X[0, 4] == 45.0
    cfg_long = cfg(max_staleness_s=5.0)  # even a long staleness must not bridge a gap > gap_s
    s2 = assemble(tmp_path, stream(60, skip=lambda k, kind: (15 <= k <= 44) or (kind == "pos" and k == 45)),
                  cfg_long, name="b.tlog")
    assert len(s2.segments) == 2
    assert s2.segments[1].X[0, 4] == 46.0  # not x = 14 held across the gap


def test_yaw_unwrap(tmp_path):
    recs = [(T0, mavgen.heartbeat())]
    for k in range(60):
        b = 10.0 + 0.1 * k
        yaw = (0.3 * k + math.pi) % (2 * math.pi) - math.pi
        recs += [(T0 + b, mavgen.attitude(round(b * 1000), yaw=yaw)),
                 (T0 + b, mavgen.local_position_ned(round(b * 1000))),
                 (T0 + b, mavgen.servo_output_raw(round(b * 1e6)))]
    X = assemble(tmp_path, recs).segments[0].X
    assert np.allclose(np.diff(X[:, 9]), 0.3, atol=1e-5)
    assert X[-1, 9] > 4 * math.pi  # kept turning, never wrapped


def test_time_backwards_message_dropped(tmp_path):
    clean = assemble(tmp_path, stream(30), name="a.tlog")
    recs = stream(30)
    # a stale ATTITUDE from 0.3 s earlier with a different value, in the middle
    recs.insert(40, (T0 + 11.2, mavgen.attitude(round(10.71 * 1000), roll=0.9)))
    s = assemble(tmp_path, recs, name="b.tlog")
    assert np.array_equal(s.segments[0].X, clean.segments[0].X)
    assert any("going back in time" in w for w in s.warnings)


def test_tlog_clock_backwards_is_harmless(tmp_path):
    # the GCS clock steps back 100 s half way; the autopilot clock does not
    recs = [(t - 100.0 if t > T0 + 11.5 else t, m) for t, m in stream(30)]
    s = assemble(tmp_path, recs)
    assert len(s.segments) == 1 and len(s.segments[0]) == 29


def test_reboot_new_segment_and_cleared_hold(tmp_path):
    first = stream(20, boot0=100.0)  # boot clock 100 .. 102 s, tlog 1090 ..
    second = [(t + 103.0, m) for t, m in stream(20, boot0=0.5)]  # tlog clock continues at 1093.5
    s = assemble(tmp_path, first + second)
    assert len(s.segments) == 2
    assert any("reboot" in w for w in s.warnings)
    a, b = s.segments
    assert b.t[0] > a.t[-1]
    assert b.X[0, 4] == 0.0 and a.X[-1, 4] == 18.0  # nothing from before the reboot in the new segment


def test_nan_and_inf_rejected(tmp_path):
    recs = stream(30)
    recs.insert(20, (T0 + 10.6 + 0.011, mavgen.attitude(10611, roll=float("nan"))))
    recs.insert(30, (T0 + 10.8 + 0.021, mavgen.local_position_ned(10821, x=float("inf"))))
    s = assemble(tmp_path, recs)
    t, X, _ = s.concat()
    assert np.isfinite(X).all()
    assert any("NaN/inf" in w and w.split(": ")[1].startswith("2 ") for w in s.warnings)
    clean = assemble(tmp_path, stream(30), name="c.tlog")
    assert np.array_equal(X, clean.concat()[1])


def test_global_position_converted_and_flagged(tmp_path):
    s = assemble(tmp_path, stream(30, local=False, gpos=True))
    assert s.position_source == "global"
    X = s.segments[0].X
    k = np.arange(len(X))
    # lat + 1e-5 deg per step = 1.113195 m north; alt + 1 m per step -> z = -k
    assert np.allclose(X[:, 4], 1.113195 * k, atol=2e-2)  # lat is 1e-7 deg integers on the wire
    assert np.allclose(X[:, 5], 0.0)
    assert np.allclose(X[:, 6], -k)


def test_local_preferred_when_both_present(tmp_path):
    s = assemble(tmp_path, stream(30, local=True, gpos=True))
    assert s.position_source == "local"
    assert np.allclose(s.segments[0].X[:, 4], np.arange(29))


def test_auto_rate_from_slowest_stream(tmp_path):
    recs = [(T0, mavgen.heartbeat())]
    for k in range(200):  # attitude and position 50 Hz, servo 10 Hz
        b = 10.0 + 0.02 * k
        ms = round(b * 1000)
        recs += [(T0 + b, mavgen.attitude(ms)), (T0 + b, mavgen.local_position_ned(ms))]
        if k % 5 == 0:
            recs.append((T0 + b, mavgen.servo_output_raw(round(b * 1e6))))
    s = assemble(tmp_path, recs, cfg(rate_hz="auto"))
    assert s.rate_hz == 10.0
    s = assemble(tmp_path, recs, cfg(rate_hz="auto", max_rate_hz=4.0), name="b.tlog")
    assert s.rate_hz == 4.0
    assert s.rate_hz == 4.0


def test_servo_time_usec_wraps(tmp_path):
    # boot clock 4294.0 .. 4297.0 s: SERVO_OUTPUT_RAW.time_usec (uint32) wraps at 4294.967296 s
    s = assemble(tmp_path, stream(30, boot0=4294.0))
    assert len(s.segments) == 1 and len(s.segments[0]) == 29
    assert not s.warnings


def test_streaming_matches_offline_and_flags_first_sample(tmp_path):
    recs = stream(25)
    asm = StateAssembler(cfg(), 10.0, "local")
    out = []
    for t, m in recs:
        out += asm.push(t, m)
    out += asm.flush()
    assert out[0].new_segment and not any(s.new_segment for s in out[1:])
    off = assemble(tmp_path, recs).segments[0]
    # pushed objects carry float64 values, the tlog float32 ones
    assert np.allclose(np.array([s.x for s in out]), off.X, atol=1e-6)


def test_missing_streams_are_one_line_errors(tmp_path):
    from mdk_mav.errors import InputError

    no_servo = [(t, m) for t, m in stream(20) if m.get_type() != "SERVO_OUTPUT_RAW"]
    with pytest.raises(InputError, match="SERVO_OUTPUT_RAW"):
        assemble(tmp_path, no_servo)
    no_att = [(t, m) for t, m in stream(20) if m.get_type() != "ATTITUDE"]
    with pytest.raises(InputError, match="ATTITUDE"):
        assemble(tmp_path, no_att, name="b.tlog")
    no_pos = [(t, m) for t, m in stream(20) if m.get_type() != "LOCAL_POSITION_NED"]
    with pytest.raises(InputError, match="LOCAL_POSITION_NED or GLOBAL_POSITION_INT"):
        assemble(tmp_path, no_pos, name="c.tlog")


def test_implausible_samples_are_dropped_and_split_the_segment():
    """An attitude of 1e30 rad (finite, absurd) is never a sample, live or offline; the stretch is counted."""
    from mdk_mav.config import StateConfig
    from mdk_mav.state.assembly import StateAssembler

    asm = StateAssembler(StateConfig(), 10.0)
    out = []
    for i in range(40):  # real pymavlink messages (they carry every field, rates and velocities too)
        t = 100.0 + i * 0.1
        ms = int(i * 100)
        roll = 1e30 if 15 <= i < 20 else 0.01
        out += asm.push(t, mavgen.attitude(ms, roll=roll, pitch=0.0, yaw=0.2))
        out += asm.push(t, mavgen.local_position_ned(ms, x=1.0, y=2.0, z=-3.0))
        out += asm.push(t, mavgen.servo_output_raw(ms * 1000, pwm=(1500, 1500, 1500, 1500)))
    assert out and all(abs(s.x[7]) < 1 for s in out)
    n = asm.counters["implausible"]
    assert n > 0 and asm.rejected == {"attitude out of range": n}
    assert sum(s.new_segment for s in out) == 2  # the absurd stretch split the flight


def test_neutral_updates_equal_mavlink_push():
    """push(t, msg) is only a dispatcher: the same values through attitude/local/motors give the same
    samples (DataFlash and ULog go that way)."""
    import mavgen

    from mdk_mav.state.assembly import StateAssembler

    recs = mavgen.flight_records(duration_s=6, rate_hz=10, seed=5)
    a = StateAssembler(cfg(), 10.0, "local")
    b = StateAssembler(cfg(), 10.0, "local")
    out_a, out_b = [], []
    for t, m in recs:
        out_a += a.push(t, m)
        kind = m.get_type()
        if kind == "ATTITUDE":
            out_b += b.attitude(t, m.time_boot_ms * 1e-3, m.roll, m.pitch, m.yaw)
        elif kind == "LOCAL_POSITION_NED":
            out_b += b.local(t, m.time_boot_ms * 1e-3, m.x, m.y, m.z)
        elif kind == "SERVO_OUTPUT_RAW":
            out_b += b.motors(t, m.time_usec * 1e-6, [getattr(m, f"servo{c}_raw") for c in (1, 2, 3, 4)])
    out_a += a.flush()
    out_b += b.flush()
    assert len(out_a) > 40 and len(out_a) == len(out_b)
    for x, y in zip(out_a, out_b, strict=True):
        assert x.t == y.t and x.new_segment == y.new_segment
        np.testing.assert_array_equal(x.x, y.x)
    c = StateAssembler(cfg(), 10.0, "local")  # scaled motors: [0, 1] in, clipped like PWM
    c.attitude(1.0, 1.0, 0.0, 0.0, 0.0)
    c.local(1.0, 1.0, 0.0, 0.0, 0.0)
    c.motors_scaled(1.0, 1.0, [0.25, 1.5, -0.1, 0.5])
    (s,) = c.attitude(1.2, 1.2, 0.0, 0.0, 0.0)[:1]
    np.testing.assert_array_equal(s.x[:4], [0.25, 1.0, 0.0, 0.5])
