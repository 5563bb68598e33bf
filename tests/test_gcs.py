"""GCS messages: real pymavlink encode/decode, and the alert policy on hand-built sequences."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mdk_mav.config import Config
from mdk_mav.record import StepResult
from mdk_mav.sinks import gcs
from mdk_mav.sinks.gcs import TwinMessages
from mdk_mav.twin.alerts import AlertPolicy


def _mav():
    return mavlink2.MAVLink(None, srcSystem=0, srcComponent=0)


def _decode(data: bytes):
    rx = mavlink2.MAVLink(None)
    msgs = rx.parse_buffer(data)
    assert msgs, "nothing decoded"
    return msgs


def test_named_values_roundtrip_from_vehicle_sysid_and_191():
    tm = TwinMessages(_mav(), sysid=7)
    r = StepResult(C=0.75, error=0.2, seq=0.9, evolutions=3, lat_ms=0.31, error_h=0.05)
    msgs = tm.named_values(12345, gcs.values(r))
    wire = b"".join(m.pack(tm.mav) for m in msgs)
    got = _decode(wire)
    assert [m.get_type() for m in got] == ["NAMED_VALUE_FLOAT"] * 6
    assert [m.name for m in got] == ["MDK_CRED", "MDK_ERR", "MDK_SEQ", "MDK_EVO", "MDK_LAT", "MDK_ERRH"]
    assert math.isclose(got[5].value, 0.05, rel_tol=1e-6)
    r.error_h = None
    assert len(gcs.values(r)) == 5  # no H-step term: no MDK_ERRH
    assert all(len(m.name) <= 10 for m in got)
    assert all(m.get_srcSystem() == 7 and m.get_srcComponent() == 191 for m in got)
    assert all(m.time_boot_ms == 12345 for m in got)
    assert math.isclose(got[0].value, 0.75, rel_tol=1e-6)
    assert math.isclose(got[3].value, 3.0)


def test_undefined_values_are_left_out():
    tm = TwinMessages(_mav(), sysid=1, compid=191)
    r = StepResult(C=None, error=float("nan"), seq=float("inf"), evolutions=0, lat_ms=0.1)
    msgs = tm.named_values(0, gcs.values(r))
    assert [m.name for m in msgs] == ["MDK_EVO", "MDK_LAT"]


def test_boot_ms_wraps_uint32():
    assert gcs.boot_ms(1.5) == 1500
    assert gcs.boot_ms(-3) == 0
    assert gcs.boot_ms(2**32 / 1000 + 1) == 1000


def test_statustext_prefix_and_truncation():
    tm = TwinMessages(_mav(), sysid=3)
    (m,) = _decode(tm.statustext(gcs.WARNING, "x" * 80).pack(tm.mav))
    assert m.get_type() == "STATUSTEXT" and m.severity == mavlink2.MAV_SEVERITY_WARNING
    assert m.text.startswith("MDK: ") and len(m.text) == 50
    # A multi-byte character straddling byte 50 is dropped whole, never split.
    clipped = gcs.clip_text("MDK: " + "a" * 44 + "\u00e9\u00e9")
    assert len(clipped) <= 50
    clipped.decode("utf-8")  # must not raise
    assert clipped == ("MDK: " + "a" * 44).encode()


def _cfg(**kw):
    base = dict(alert_after_s=2.0, critical_after_failures=3)
    base["statustext_min_interval_s"] = 2.0
    base.update(kw)
    return Config().replace("gcs", **base)  # the threshold is evolution.gamma 0.9


def _run(policy, seq):
    """seq: list of (t, C, event); returns [(t, severity, text)]."""
    out = []
    for t, c, ev in seq:
        out += [(t, s, txt) for s, txt in policy.update(t, c, ev)]
    return out


def test_start_and_link_messages_are_info_and_rate_limited():
    # INFO: QGroundControl speaks NOTICE and worse; a start or a telemetry gap is not for the operator's ears
    p = AlertPolicy(_cfg())
    assert p.on_start(0.0) == [(gcs.INFO, "twin started")]
    assert p.on_link(1.0, "stale") == [(gcs.INFO, "telemetry stale, twin paused")]
    assert p.on_link(1.5, "recovered") == [(gcs.INFO, "telemetry back, twin resumed")]
    assert p.on_link(2.0, "stale") == []  # 1 s after the last 'stale': held back
    assert p.on_link(3.1, "stale") != []


def test_warning_after_alert_after_s_below_not_before():
    p = AlertPolicy(_cfg())
    seq = [(0.1 * k, 0.95, None) for k in range(10)]  # above
    seq += [(1.0 + 0.1 * k, 0.5, None) for k in range(30)]  # below from t=1.0 to 3.9
    out = _run(p, seq)
    assert [(round(t, 1), s) for t, s, _ in out] == [(3.0, gcs.WARNING)]
    assert "C=0.50" in out[0][2]


def test_short_dips_never_warn():
    p = AlertPolicy(_cfg())
    seq = []
    for k in range(100):  # 1.5 s below, 0.5 s above, repeated
        t = 0.1 * k
        seq.append((t, 0.5 if (k % 20) < 15 else 0.95, None))
    assert _run(p, seq) == []


def test_undefined_c_is_neither_above_nor_below():
    p = AlertPolicy(_cfg())
    out = _run(p, [(0.0, 0.5, None), (1.0, None, None), (2.1, 0.5, None)])
    assert [s for _, s, _ in out] == [gcs.WARNING]


def test_info_when_an_evolution_brings_c_back():
    p = AlertPolicy(_cfg())
    seq = [(0.0, 0.5, None), (2.0, 0.5, None), (2.5, 0.6, "accepted"), (3.0, 0.93, None), (3.5, 0.95, None)]
    seq += [(4.9, 0.95, None), (5.0, 0.95, None), (6.0, 0.95, None)]
    out = _run(p, seq)
    assert [(t, s) for t, s, _ in out] == [(2.0, gcs.WARNING), (5.0, gcs.NOTICE)]
    assert out[1][2].startswith("evolved")


def test_critical_after_n_failed_evolutions_once():
    p = AlertPolicy(_cfg(critical_after_failures=3))
    seq = [(0.0, 0.5, None), (2.0, 0.5, None)]  # WARNING at 2.0
    seq += [(5.0, 0.5, "rolled_back")]  # failure 1
    seq += [(10.0, 0.5, "accepted")]  # pending
    seq += [(15.0, 0.5, "rolled_back")]  # previous accepted failed (2) + this one (3) -> CRITICAL
    seq += [(20.0, 0.5, "rolled_back")]  # already sent this episode
    out = _run(p, seq)
    assert [(t, s) for t, s, _ in out] == [(2.0, gcs.WARNING), (15.0, gcs.CRITICAL)]
    assert p.failures == 4


def test_failed_evolutions_outside_the_envelope_do_not_escalate():
    from mdk_mav.credibility.envelope import Outside

    p = AlertPolicy(_cfg(critical_after_failures=2))
    out = p.update(0.0, 0.5) + p.update(2.0, 0.5)  # WARNING at 2.0
    outside = (Outside("tilt", 70.0, 40.0),)
    for t in (3.0, 4.0, 5.0):  # a twin failing to learn what it has never seen: no CRITICAL
        out += p.update(t, 0.5, "rolled_back", envelope=outside)
    assert [s for s, _ in out] == [gcs.WARNING, gcs.NOTICE] and p.failures == 0  # NOTICE: outside
    out = p.update(6.0, 0.5, "rolled_back", envelope=()) + p.update(7.0, 0.5, "rolled_back", envelope=())
    assert [s for s, _ in out] == [gcs.CRITICAL] and p.failures == 2


def test_a_reverted_evolution_counts_as_a_failure():
    p = AlertPolicy(_cfg(critical_after_failures=2))
    seq = [(0.0, 0.5, None), (2.0, 0.5, None), (3.0, 0.5, "reverted"), (4.0, 0.5, "reverted")]
    out = _run(p, seq)
    assert [(t, s) for t, s, _ in out] == [(2.0, gcs.WARNING), (4.0, gcs.CRITICAL)]
    with pytest.raises(ValueError):
        p.update(5.0, 0.5, "kept")


def test_recovery_rearms_warning_and_resets_failures():
    p = AlertPolicy(_cfg(critical_after_failures=2))
    seq = [(0.0, 0.5, None), (2.0, 0.5, None), (3.0, 0.5, "rolled_back")]
    seq += [(4.0, 0.95, None), (6.0, 0.95, None)]
    seq += [(7.0, 0.5, None), (9.0, 0.5, None), (10.0, 0.5, "rolled_back")]
    out = _run(p, seq)
    assert [(t, s) for t, s, _ in out] == [(2.0, gcs.WARNING), (6.0, gcs.NOTICE), (9.0, gcs.WARNING)]
    assert p.failures == 1


def test_warning_held_back_by_rate_limit_is_sent_later():
    p = AlertPolicy(_cfg(alert_after_s=0.0, statustext_min_interval_s=10.0))  # no debounce here
    seq = [(0.0, 0.5, None), (1.0, 0.95, None), (2.0, 0.5, None), (11.0, 0.5, None), (12.0, 0.5, None)]
    out = _run(p, seq)
    assert [(t, s) for t, s, _ in out] == [(0.0, gcs.WARNING), (1.0, gcs.NOTICE), (11.0, gcs.WARNING)]


def test_hovering_at_the_threshold_does_not_flap():
    p = AlertPolicy(_cfg(statustext_min_interval_s=0.0))
    seq = [(0.1 * k, 0.5, None) for k in range(25)]  # WARNING at 2.0
    seq += [(2.5 + 0.1 * k, 0.95 if k % 10 < 5 else 0.85, None) for k in range(100)]  # 0.5 s up, 0.5 s down
    out = _run(p, seq)
    assert [s for _, s, _ in out] == [gcs.WARNING]


def test_stall_is_a_rate_limited_warning_and_its_end_info():
    p = AlertPolicy(Config().replace("gcs", statustext_min_interval_s=2.0))
    assert p.on_stall(10.0, "no SERVO_OUTPUT_RAW") == [(gcs.WARNING, "twin stalled: no SERVO_OUTPUT_RAW")]
    assert p.on_stall(11.0, "no SERVO_OUTPUT_RAW") == []  # flapping streams cannot flood the GCS
    assert p.on_unstall(11.5) == [(gcs.INFO, "twin stepping again")]
    assert p.on_stall(12.5, "no ATTITUDE") == [(gcs.WARNING, "twin stalled: no ATTITUDE")]
    msg = TwinMessages(mavlink2.MAVLink(None), 1).statustext(gcs.WARNING, "twin stalled: no SERVO_OUTPUT_RAW")
    assert len(msg.text) <= gcs.STATUSTEXT_LEN
