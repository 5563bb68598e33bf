"""Which vehicle a log is (state/identity.py, sources/vehicle_facts.py): hand-made parameters, real
pymavlink messages in a real tlog, and the shared real logs (the six CUAV flights are one vehicle; the Erle
quads differ by their calibration; the SITL quad and hexa differ in frame)."""

from __future__ import annotations

from pathlib import Path

import mavgen
import pytest

from mdk_mav.config import Config
from mdk_mav.sources.vehicle_facts import VehicleFacts, firmware_version, tlog_facts
from mdk_mav.state.identity import Difference, compare, from_facts, identity_of, summary_line
from mdk_mav.state.logs import assemble_log

SHARED = Path(__file__).resolve().parents[2] / "shared"
needs_shared = pytest.mark.skipif(not (SHARED / "logs").is_dir(), reason="needs ../shared")

AP = {"autopilot": "ARDUPILOTMEGA"}
QUAD_X = {"FRAME_CLASS": 1, "FRAME_TYPE": 1, "MOT_THST_HOVER": 0.35, "MOT_PWM_MIN": 1000, "MOT_PWM_MAX": 2000,
          "INS_ACCOFFS_X": 0.1234, "INS_ACCOFFS_Y": -0.02, "INS_ACCOFFS_Z": 0.3}
BOOT = ["ArduCopter V4.1.3 (2fb939a1)", "ChibiOS: 45395b6a", "CUAVv5Nano 001A002F 30395113 33333539",
        "Frame: QUAD/X"]


def test_ardupilot_identity_from_hand_made_params():
    ident = from_facts(QUAD_X, AP, BOOT)
    assert ident["autopilot"] == "ArduPilot"
    assert ident["firmware"] == "ArduCopter V4.1.3 (2fb939a1)"
    assert (ident["board"], ident["board_id"]) == ("CUAVv5Nano", "001A002F 30395113 33333539")
    assert (ident["frame_class"], ident["frame_type"], ident["frame"], ident["motors"]) == (1, 1, "QUAD/X", 4)
    assert ident["hover_throttle"] == 0.35 and (ident["pwm_min"], ident["pwm_max"]) == (1000, 2000)
    assert ident["calibration"] == {"INS_ACCOFFS_X": 0.123, "INS_ACCOFFS_Y": -0.02, "INS_ACCOFFS_Z": 0.3}


def test_ardupilot_33_frame_from_message_and_rc3_range():
    """3.3: the class is compiled in ("Frame: HEXA"), FRAME is the type; MOT_PWM_* 0 -> RC3_MIN/MAX."""
    ident = from_facts({"FRAME": 0, "RC3_MIN": 991, "RC3_MAX": 2016, "MOT_PWM_MIN": 0, "MOT_PWM_MAX": 0},
                       AP, ["ArduCopter V3.3-dev (834f90e8)", "Frame: HEXA"])
    assert (ident["frame_class"], ident["frame_type"], ident["motors"]) == (2, 0, 6)
    assert (ident["pwm_min"], ident["pwm_max"]) == (991, 2016)
    assert ident["board"] is None and ident["board_id"] is None and ident["calibration"] is None


def test_px4_identity():
    ident = from_facts({"CA_AIRFRAME": 0, "SYS_AUTOSTART": 4001, "CA_ROTOR_COUNT": 6, "MPC_THR_HOVER": 0.42,
                        "PWM_MAIN_MIN1": 1100, "PWM_MAIN_MAX1": 1900, "CAL_ACC0_XOFF": 0.01},
                       {"autopilot": "PX4", "board": "PX4_FMU_V5", "uuid": "0006abc", "git": "cb09dd",
                        "release": "v1.15.0"}, [])
    assert ident["autopilot"] == "PX4" and ident["firmware"] == "v1.15.0 cb09dd"
    assert (ident["board"], ident["board_id"]) == ("PX4_FMU_V5", "0006abc")
    assert (ident["frame_class"], ident["frame_type"], ident["motors"]) == (0, 4001, 6)
    assert (ident["hover_throttle"], ident["pwm_min"], ident["pwm_max"]) == (0.42, 1100, 1900)


def test_compare_frame_is_one_error_the_rest_notices():
    a = from_facts(QUAD_X, AP, BOOT)
    assert compare(a, a) == [] and summary_line([]) is None
    hexa = from_facts({**QUAD_X, "FRAME_CLASS": 2}, AP, BOOT[:3] + ["Frame: HEXA/X"])
    d = compare(a, hexa)
    assert [x.level for x in d] == ["error"] and d[0].field == "frame"
    assert "4 motors" in d[0].text and "6 motors" in d[0].text
    plus = from_facts({**QUAD_X, "FRAME_TYPE": 0}, AP, BOOT)
    assert [(x.level, x.field) for x in compare(a, plus)] == [("error", "frame")]
    other = from_facts({**QUAD_X, "MOT_THST_HOVER": 0.5, "INS_ACCOFFS_X": 0.2},
                       AP, ["ArduCopter V4.5.5 (142aece2)", "CUAVv5Nano 0000000A 0000000B 0000000C"])
    d = compare(a, other)
    assert {x.field for x in d} == {"firmware", "board_id", "hover_throttle", "calibration"}
    assert all(x.level == "notice" for x in d)
    assert summary_line(d).startswith("not the vehicle the model was trained on: firmware")


def test_compare_tolerances_and_unknowns():
    a = from_facts(QUAD_X, AP, BOOT)
    near = from_facts({**QUAD_X, "MOT_THST_HOVER": 0.35 + 0.07, "MOT_PWM_MIN": 1004}, AP, BOOT)
    assert compare(a, near) == []  # hover learning and PWM rounding are not another vehicle
    assert compare(a, {}) == [] and compare({}, a) == []  # nothing known on one side: nothing to say
    px4 = from_facts({"CA_AIRFRAME": 0, "SYS_AUTOSTART": 4001, "CA_ROTOR_COUNT": 4}, {"autopilot": "PX4"}, [])
    d = compare(a, px4)  # frame numbers of two autopilots are not compared, the motor count is
    assert [x.field for x in d] == ["autopilot"] and d[0] == Difference(
        "notice", "autopilot", "autopilot ArduPilot in the model, PX4 in this vehicle")


def test_identity_of_accepts_every_holder():
    ident = from_facts(QUAD_X, AP, BOOT)
    assert identity_of(ident) == ident
    facts = VehicleFacts(1)
    facts.params, facts.vehicle, facts.msgs = dict(QUAD_X), dict(AP), list(BOOT)
    assert identity_of(facts) == ident


def test_firmware_version_word():
    assert firmware_version(0x040505FF) == "4.5.5" and firmware_version(0) is None


def _facts_records():
    av = mavgen.mav.MAVLink_autopilot_version_message(
        64495, 0x040505FF, 0, 0, 7, list(b"142aece2"), [0] * 8, [0] * 8, 0x1209, 0x5740, 0x0123456789ABCDEF,
        list(b"6a08c2d9038448d8b5"))
    recs = [(1.0, mavgen.gcs_heartbeat()), (1.1, mavgen.heartbeat()),
            (1.2, mavgen._src(av, 1, 1, False))]
    for k, (name, v) in enumerate({"FRAME_CLASS": 2, "FRAME_TYPE": 1, "MOT_THST_HOVER": 0.41}.items()):
        pv = mavgen.mav.MAVLink_param_value_message(name.encode(), v, 9, 3, k)
        recs.append((1.3 + k / 100, mavgen._src(pv, 1, 1, False)))
    # another system's parameter is not this vehicle's
    recs.append((1.4, mavgen._src(mavgen.mav.MAVLink_param_value_message(b"FRAME_CLASS", 1, 9, 3, 0),
                                  2, 1, False)))
    recs += [(1.5, mavgen.statustext("ArduCopter V4.5.5 (142aece2)")),
             (1.6, mavgen.statustext("Frame: HEXA/X")), (1.7, mavgen.statustext("Frame: HEXA/X"))]
    return recs


def test_vehicle_facts_from_real_messages_and_a_tlog(tmp_path):
    recs = _facts_records()
    live = VehicleFacts()
    from pymavlink.dialects.v20 import common as mav2

    parser = mav2.MAVLink(None)
    for _, m in recs:  # as the link delivers them: decoded from their bytes
        for msg in parser.parse_buffer(mavgen.frame_bytes(m)) or []:
            live.push(msg)
    assert live.sysid == 1 and live.params == {"FRAME_CLASS": 2.0, "FRAME_TYPE": 1.0,
                                               "MOT_THST_HOVER": pytest.approx(0.41)}
    assert live.msgs == ["ArduCopter V4.5.5 (142aece2)", "Frame: HEXA/X"]
    assert live.vehicle["version"] == "4.5.5" and live.vehicle["git"] == "142aece2"
    assert live.vehicle["uid"] == "6a08c2d9038448d8b5" and live.vehicle["vendor_product"] == "1209:5740"
    path = mavgen.write_tlog(tmp_path / "facts.tlog", recs)
    from_file = tlog_facts(path)
    assert (from_file.params, from_file.msgs, from_file.vehicle) == (live.params, live.msgs, live.vehicle)
    ident = identity_of(from_file)
    assert (ident["motors"], ident["frame"], ident["board_id"]) == (6, "HEXA/X", "6a08c2d9038448d8b5")


def test_a_tlog_series_carries_its_vehicle(tmp_path):
    recs = mavgen.flight_records(10.0, 20.0)
    pv = mavgen.mav.MAVLink_param_value_message(b"FRAME_CLASS", 1, 9, 2, 0)
    recs.insert(3, (recs[2][0], mavgen._src(pv, 1, 1, False)))
    recs.insert(4, (recs[2][0], mavgen.statustext("Frame: QUAD/X")))
    s = assemble_log(mavgen.write_tlog(tmp_path / "f.tlog", recs), Config().state)
    assert s.vehicle["frame_class"] == 1 and s.vehicle["frame"] == "QUAD/X" and s.vehicle["motors"] == 4
    assert identity_of(s) == s.vehicle


def _ids(folder: str, pattern: str = "*") -> dict[str, dict]:
    cfg = Config().state
    out = {}
    for p in sorted((SHARED / folder).glob(pattern)):
        if p.suffix.lower() in (".bin", ".ulg", ".tlog"):
            out[p.name] = assemble_log(p, cfg).vehicle
    return out


@needs_shared
def test_the_six_cuav_flights_are_one_vehicle():
    ids = _ids("logs/ardupilot_cuav")
    assert len(ids) == 6
    first = next(iter(ids.values()))
    assert first["board"] == "CUAVv5Nano" and first["board_id"] == "001A002F 30395113 33333539"
    assert first["firmware"] == "ArduCopter V4.1.3 (2fb939a1)" and first["frame"] == "QUAD/X"
    assert all(compare(first, v) == [] for v in ids.values())


@needs_shared
def test_erle_quads_differ_by_calibration_only():
    """No serial in 3.3 logs: the accelerometer calibration tells the PXF units apart; never the frame."""
    ids = _ids("logs/ardupilot_erle")
    assert len(ids) == 12
    assert all(v["board_id"] is None for v in ids.values())
    units = {tuple(sorted((v["calibration"] or {}).items())) for v in ids.values()}
    # four accelerometer calibrations (10-11, 5-12, 6-11, and 6-3 = 15-12 = 22-12) and the two October
    # flights with none at all (every offset 0: calibration None)
    assert len(units) == 5
    diffs = [d for a in ids.values() for b in ids.values() for d in compare(a, b)]
    assert diffs and all(d.level == "notice" for d in diffs)
    assert {d.field for d in diffs} <= {"firmware", "calibration", "pwm_min"}
    same = compare(ids["6-11-2014_GPS_issues1.BIN"], ids["6-11-2014_Loiter_RTL.bin"])
    assert same == []  # the same day, the same unit


@needs_shared
def test_sitl_quad_and_hexa_differ_in_frame():
    ids = _ids("logs/ardupilot_sitl")
    assert compare(ids["quad-x_m2.bin"], ids["quad-x_m4.bin"]) == []
    d = compare(ids["quad-x_m2.bin"], ids["hexa-x_m2.bin"])
    assert d[0].level == "error" and d[0].field == "frame" and "6 motors" in d[0].text
    assert compare(ids["quad-x_m2.bin"], ids["quad-plus_m1.bin"])[0].level == "error"  # X vs +


@needs_shared
def test_px4_and_tlogs_identities():
    px4 = _ids("logs/px4")
    assert px4["cubeorange_short.ulg"]["board"] == "CUBEPILOT_CUBEORANGE"
    assert px4["cubeorange_short.ulg"]["board_id"] == "000600000000383638393239510d0035002d"
    assert px4["sitl_px4_events.ulg"]["motors"] == 4
    tl = _ids("tlogs/real", "arducopter_sitl_sysid.tlog")["arducopter_sitl_sysid.tlog"]
    assert tl["firmware"] == "ArduCopter V4.7.0-dev (26920e3b)" and tl["frame"] == "QUAD/PLUS"
    assert tl["board_id"] == "6a08c2d9038448d8b500f7f62f12db8e"
    assert tl["hover_throttle"] == pytest.approx(0.39)
