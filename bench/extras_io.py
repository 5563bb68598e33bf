"""Research-side reader of the control loop's signals ("extras", docs/../helpers LAYOUT.md contract) for the
issue-21 benches: NOT the product's reader (helper "data" builds ``Segment.E``). It reads the logs directly
(pymavlink ``DFReader`` for DataFlash, ``mavutil`` for tlogs) and puts the extras on the grid of a
``StateSeries`` the product assembled from the same file, by zero-order hold (the newest record at or
before each grid time, as the assembler holds the state), NaN where a group has no record within
``STALE_S``. Columns, in the contract's order (EXTRA_FIELDS):

    roll_des pitch_des yaw_des (rad; yaw_des unwrapped next to the state's yaw) | p q r (rad/s, FRD) |
    p_des q_des r_des (rad/s) | vn ve vd (m/s, NED)

Sources: DataFlash ATT.DesRoll/DesPitch/DesYaw (deg), RATE.R/P/Y and RDes/PDes/YDes (deg/s; 3.3-era logs
without RATE: IMU.GyrX/Y/Z, rad/s), XKF1 / NKF1 / EKF1 VN VE VD (core 0); tlog ATTITUDE_TARGET (q -> Euler,
body rates = the rate setpoint), NAV_CONTROLLER_OUTPUT nav_roll / nav_pitch / nav_bearing (deg) when there
is no ATTITUDE_TARGET, ATTITUDE rollspeed / pitchspeed / yawspeed, LOCAL_POSITION_NED vx vy vz.

Clocks: DataFlash grid times are TimeUS / 1e6 (the product's onboard reader); tlog grid times are
``time_boot_ms / 1000 + offset`` with the offset the assembler fixes at the first timed message. Both are
checked: ``attach`` compares the roll it would hold with the state's roll and raises when they disagree.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

GROUPS = {"att_target": ("roll_des", "pitch_des", "yaw_des"), "rates": ("p", "q", "r"),
          "rates_target": ("p_des", "q_des", "r_des"), "velocity": ("vn", "ve", "vd")}
FIELDS = tuple(f for g in GROUPS.values() for f in g)
COLS = {g: slice(3 * i, 3 * i + 3) for i, g in enumerate(GROUPS)}
STALE_S = 0.5
DEG = math.pi / 180.0


def _hold(t_rec: np.ndarray, v_rec: np.ndarray, t_grid: np.ndarray, stale: float = STALE_S) -> np.ndarray:
    """Zero-order hold of records (t sorted) onto grid times; NaN before the first / when stale."""
    out = np.full((len(t_grid), v_rec.shape[1]), np.nan)
    if len(t_rec) == 0:
        return out
    j = np.searchsorted(t_rec, t_grid + 1e-9, side="right") - 1
    ok = (j >= 0)
    ok[ok] &= (t_grid[ok] - t_rec[j[ok]]) <= stale
    out[ok] = v_rec[j[ok]]
    return out


# ------------------------------------------------------------------------------------------- DataFlash
def _df_records(path: Path) -> dict[str, np.ndarray]:
    """{group: (t, values)} plus "roll" for the clock check, from a DataFlash log."""
    from pymavlink import DFReader

    r = DFReader.DFReader_binary(str(path), zero_time_base=False)
    rows: dict[str, list] = {"ATT": [], "RATE": [], "IMU": [], "VEL": []}
    vel_type = next((n for n in ("XKF1", "NKF1", "EKF1") if n in r.name_to_id), None)
    want = {"ATT", "RATE", "IMU"} | ({vel_type} if vel_type else set())
    while True:
        m = r.recv_match(type=list(want))
        if m is None:
            break
        d = m.to_dict()
        t = d["TimeUS"] * 1e-6 if "TimeUS" in d else d.get("TimeMS", 0) * 1e-3
        typ = m.get_type()
        if typ == "ATT":
            rows["ATT"].append((t, d["DesRoll"] * DEG, d["DesPitch"] * DEG, d["DesYaw"] * DEG,
                                d["Roll"] * DEG))
        elif typ == "RATE":
            rows["RATE"].append((t, d["R"] * DEG, d["P"] * DEG, d["Y"] * DEG,
                                 d["RDes"] * DEG, d["PDes"] * DEG, d["YDes"] * DEG))
        elif typ == "IMU":
            if d.get("I", 0) == 0:
                rows["IMU"].append((t, d["GyrX"], d["GyrY"], d["GyrZ"]))
        elif typ == vel_type and d.get("C", 0) == 0:
            rows["VEL"].append((t, d["VN"], d["VE"], d["VD"]))
    arr = {k: np.array(v, dtype=float).reshape(-1, {"ATT": 5, "RATE": 7, "IMU": 4, "VEL": 4}[k])
           for k, v in rows.items()}
    out = {}
    a = arr["ATT"]
    out["att_target"] = (a[:, 0], a[:, 1:4])
    out["roll"] = (a[:, 0], a[:, 4:5])
    if len(arr["RATE"]):
        out["rates"] = (arr["RATE"][:, 0], arr["RATE"][:, 1:4])
        out["rates_target"] = (arr["RATE"][:, 0], arr["RATE"][:, 4:7])
    elif len(arr["IMU"]):
        im = arr["IMU"]  # 50 Hz gyro: the mean over the last 0.1 s, what a 10 Hz RATE.R would say
        k = max(1, int(round(0.1 / max(np.median(np.diff(im[:, 0])), 1e-3))))
        c = np.cumsum(np.vstack([np.zeros((1, 3)), im[:, 1:4]]), axis=0)
        mean = (c[k:] - c[:-k]) / k
        out["rates"] = (im[k - 1:, 0], mean)
    if len(arr["VEL"]):
        out["velocity"] = (arr["VEL"][:, 0], arr["VEL"][:, 1:4])
    return out


# ----------------------------------------------------------------------------------------------- tlog
def _tlog_records(path: Path) -> tuple[dict[str, tuple], float]:
    """({group: (boot t, values)} plus "roll", the assembler's clock offset) from a tlog."""
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(path), dialect="ardupilotmega", robust_parsing=True)
    rows: dict[str, list] = {"ATT": [], "POS": [], "AT": [], "NAV": []}
    offset = None
    while True:
        m = mlog.recv_match(type=["ATTITUDE", "LOCAL_POSITION_NED", "ATTITUDE_TARGET",
                                  "NAV_CONTROLLER_OUTPUT", "SERVO_OUTPUT_RAW", "GLOBAL_POSITION_INT"])
        if m is None:
            break
        typ = m.get_type()
        boot = getattr(m, "time_boot_ms", None)
        if boot is not None and offset is None and typ in ("ATTITUDE", "LOCAL_POSITION_NED",
                                                           "GLOBAL_POSITION_INT"):
            offset = m._timestamp - boot * 1e-3
        if typ == "ATTITUDE":
            rows["ATT"].append((boot * 1e-3, m.rollspeed, m.pitchspeed, m.yawspeed, m.roll))
        elif typ == "LOCAL_POSITION_NED":
            rows["POS"].append((boot * 1e-3, m.vx, m.vy, m.vz))
        elif typ == "ATTITUDE_TARGET":
            w, x, y, z = m.q
            roll = math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
            pitch = math.asin(max(-1.0, min(1.0, 2 * (w * y - z * x))))
            yaw = math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
            rows["AT"].append((boot * 1e-3, roll, pitch, yaw, m.body_roll_rate, m.body_pitch_rate,
                               m.body_yaw_rate))
        elif typ == "NAV_CONTROLLER_OUTPUT":  # no time field: the reception time, mapped back to boot time
            rows["NAV"].append((m._timestamp, m.nav_roll * DEG, m.nav_pitch * DEG, m.nav_bearing * DEG))
    arr = {k: np.array(v, dtype=float).reshape(-1, {"ATT": 5, "POS": 4, "AT": 7, "NAV": 4}[k])
           for k, v in rows.items()}
    out = {"rates": (arr["ATT"][:, 0], arr["ATT"][:, 1:4]), "roll": (arr["ATT"][:, 0], arr["ATT"][:, 4:5])}
    if len(arr["POS"]):
        out["velocity"] = (arr["POS"][:, 0], arr["POS"][:, 1:4])
    if len(arr["AT"]):
        out["att_target"] = (arr["AT"][:, 0], arr["AT"][:, 1:4])
        out["rates_target"] = (arr["AT"][:, 0], arr["AT"][:, 4:7])
    elif len(arr["NAV"]) and offset is not None:
        out["att_target"] = (arr["NAV"][:, 0] - offset, arr["NAV"][:, 1:4])
    return out, float(offset or 0.0)


_CACHE: dict = {}


def attach(path: str | Path, series, groups=tuple(GROUPS)) -> list[np.ndarray]:
    """E (n, 12) per segment of ``series`` (assembled by the product from ``path``): the extras held onto
    its grid, NaN where a group is absent or stale. Raises ValueError when the clocks do not line up."""
    path = Path(path)
    key = (str(path), path.stat().st_size)
    if key not in _CACHE:
        if path.suffix.lower() == ".tlog":
            rec, offset = _tlog_records(path)
        else:
            rec, offset = _df_records(path), 0.0
        _CACHE[key] = (rec, offset)
    rec, offset = _CACHE[key]
    out = []
    tr, roll = rec["roll"]

    def mismatch(seg, t):
        held = _hold(tr, roll, t)[:, 0]
        ok = np.isfinite(held)
        return float(np.mean(np.abs(held[ok] - seg.X[ok, -3]) > 1e-3)) if ok.sum() > 10 else 0.0

    for seg in series.segments:
        t = np.asarray(seg.t, dtype=float) - offset
        if path.suffix.lower() == ".tlog":  # the assembler's offset rests on one message's latency: the
            # shift (within 0.1 s) at which the held roll is the state's, middle of the best plateau
            shifts = np.arange(-0.1, 0.1001, 0.001)
            bad_at = np.array([mismatch(seg, t + d) for d in shifts])
            best = np.flatnonzero(bad_at <= bad_at.min() + 1e-9)
            t = t + shifts[best[len(best) // 2]]
        E = np.full((len(t), len(FIELDS)), np.nan)
        bad = mismatch(seg, t)
        if bad > 0.05:
            raise ValueError(f"{path.name}: the extras' clock does not match the state's "
                             f"({100 * bad:.0f} % of the rolls differ)")
        for g in groups:
            if g in rec:
                E[:, COLS[g]] = _hold(rec[g][0], rec[g][1], t)
        yd = E[:, 2]  # yaw_des unwrapped next to the state's (unwrapped) yaw
        yaw = seg.X[:, -1]
        E[:, 2] = yaw + np.arctan2(np.sin(yd - yaw), np.cos(yd - yaw))
        out.append(E)
    return out


def available(E: np.ndarray) -> tuple[str, ...]:
    """Groups with data in most of E's rows."""
    return tuple(g for g, c in COLS.items() if np.isfinite(E[:, c]).all(axis=1).mean() > 0.5)


def airborne_with_extras(path: str | Path, cfg, rate_hz: float | None = None):
    """(whole segments, nominal airborne parts) of a log, each as (t, X + E) with the 12 extras appended
    (n, D + 12), and the grid rate: the product's assembly and training cut
    (``twin.train.airborne_parts``)."""
    import dataclasses

    from mdk_mav.state.logs import assemble_log
    from mdk_mav.training.pipeline import airborne_parts

    scfg = cfg.state if rate_hz is None else dataclasses.replace(cfg.state, rate_hz=float(rate_hz))
    s = assemble_log(path, scfg)
    E = attach(path, s)
    full = [(seg.t, np.hstack([seg.X, e])) for seg, e in zip(s.segments, E, strict=True)]
    parts, _ = airborne_parts(s, cfg)
    out = []
    for pt in parts:
        for seg, e in zip(s.segments, E, strict=True):
            i0 = int(np.searchsorted(seg.t, pt.t[0] - 1e-9))
            if i0 < len(seg.t) and abs(seg.t[i0] - pt.t[0]) < 1e-9:
                out.append((pt.t, np.hstack([pt.X, e[i0:i0 + len(pt.t)]])))
                break
    return full, out, float(s.rate_hz)
