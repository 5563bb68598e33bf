"""The autopilot's own health records as :class:`HealthEvent` s on the state's clock (issue 22 item 2).

Two entry points: :func:`events_from_log` for an onboard log (DataFlash ERR / EV / MSG / MODE, EKF4 / NKF4 /
XKF4 variances, VIBE, BAT / CURR, GPS, RAD; ULog estimator_status, battery_status, GPS, vehicle_status,
logged messages: :mod:`mdk_mav.state.health_log`) and the streaming :class:`HealthMonitor` for MAVLink
(tlog and live: STATUSTEXT, HEARTBEAT mode / arming / system status, SYS_STATUS sensor health,
EKF_STATUS_REPORT, VIBRATION, BATTERY_STATUS, GPS_RAW_INT). Both use the same small detectors, with the
thresholds ArduPilot itself uses:

* EKF variances: ``FS_EKF_THRESH`` (default 0.8; ArduCopter ekf_check.cpp: the EKF failsafe when two of the
  compass, velocity and position variances are at or above it for 1 s - ten 10 Hz checks); a log's own
  FS_EKF_THRESH wins;
* vibration: 30 m/s/s (WARNING) and 60 m/s/s (CRITICAL), ArduPilot's "Measuring Vibration" page ("below 30
  normally acceptable, above 60 nearly always problems with position or altitude hold"); any clipping
  (an accelerometer at its range; "ideally zero for the whole flight");
* GPS: a 3D fix lost after having one; HDOP above ``GPS_HDOP_GOOD`` (default 140 = 1.4, the arming check's
  value; the log's own parameter wins) and fewer than 6 satellites (``AHRS_GPS_MINSATS`` default) as NOTICEs;
* battery: the log's ``BATT_LOW_VOLT`` / ``BATT_CRT_VOLT`` (``FS_BATT_VOLTAGE`` on 3.x) where set, and the
  autopilot's own BATTERY_STATUS.charge_state (LOW and worse);
* failsafes: what the autopilot logged or sent (ERR FAILSAFE_*, mode changes for a failsafe reason,
  HEARTBEAT MAV_STATE_CRITICAL / EMERGENCY, which ArduCopter sets while any failsafe is active).

Times: for MAVLink the receive time the assembler maps the samples onto (tlog timestamp, live wall clock);
for onboard logs the autopilot clock (seconds since boot), the samples' clock there.
"""

from __future__ import annotations

from dataclasses import dataclass

from mdk_mav.record import ALERT, CRITICAL, DEBUG, EMERGENCY, ERROR, INFO, NOTICE, WARNING  # noqa: F401

SEVERITY_NAMES = {0: "EMERGENCY", 1: "ALERT", 2: "CRITICAL", 3: "ERROR", 4: "WARNING", 5: "NOTICE", 6: "INFO",
                  7: "DEBUG"}
KINDS = ("error", "event", "message", "mode", "failsafe", "ekf", "vibration", "clipping", "battery", "gps",
         "radio")

FS_EKF_THRESH = 0.8  # ArduCopter default (ekf_check.cpp)
EKF_FAILSAFE_S = 1.0  # EKF_CHECK_ITERATIONS_MAX 10 at 10 Hz
VIBE_WARN, VIBE_BAD = 30.0, 60.0  # m/s/s, ArduPilot wiki "Measuring Vibration"
GPS_HDOP_GOOD = 1.4  # AP_GPS GPS_HDOP_GOOD default 140 (HDOP x 100)
GPS_MIN_SATS = 6  # AHRS_GPS_MINSATS default
CLIP_QUIET_S = 5.0  # a clipping episode: increases closer than this are one event
HYSTERESIS = 0.8  # a level re-arms once the value is back below 0.8 x its threshold


@dataclass
class HealthEvent:
    t: float  # seconds, the clock of the state samples
    kind: str  # one of KINDS
    severity: int  # MAV_SEVERITY: 0 EMERGENCY .. 2 CRITICAL, 3 ERROR, 4 WARNING, 5 NOTICE, 6 INFO, 7 DEBUG
    text: str
    source: str  # the record / message it came from, e.g. "ERR", "XKF4.SV", "STATUSTEXT"
    value: float | None = None


class Level:
    """Rising through thresholds ``[(limit, severity, what)]`` (ascending) gives one event per level reached;
    a level re-arms when the value is back below ``HYSTERESIS`` x its limit, and coming back below the first
    one gives an INFO "back to normal"."""

    def __init__(self, kind: str, source: str, levels: list[tuple[float, int, str]], unit: str = ""):
        self.kind, self.source, self.levels, self.unit = kind, source, levels, unit
        self.at = 0  # levels reached and not re-armed

    def update(self, t: float, v: float, out: list[HealthEvent]) -> None:
        if v != v:
            return
        n = sum(1 for limit, _, _ in self.levels if v >= limit)
        if n > self.at:
            limit, sev, what = self.levels[n - 1]
            out.append(HealthEvent(t, self.kind, sev, f"{what} {v:.3g}{self.unit} >= {limit:g}{self.unit}",
                                   self.source, float(v)))
            self.at = n
            return
        while self.at and v < self.levels[self.at - 1][0] * HYSTERESIS:
            self.at -= 1
            if not self.at:
                what = self.levels[0][2]
                out.append(HealthEvent(t, self.kind, INFO, f"{what} back to {v:.3g}{self.unit}", self.source,
                                       float(v)))


class Counter:
    """A counter that should stay put (accelerometer clipping): an increase after ``CLIP_QUIET_S`` without
    one is an event with the increase as its value."""

    def __init__(self, kind: str, source: str, what: str, severity: int = WARNING):
        self.kind, self.source, self.what, self.severity = kind, source, what, severity
        self.last: float | None = None
        self.last_rise = -1e18

    def update(self, t: float, v: float, out: list[HealthEvent]) -> None:
        if v != v:
            return
        if self.last is not None and v > self.last:
            if t - self.last_rise > CLIP_QUIET_S:
                d = v - self.last
                out.append(HealthEvent(t, self.kind, self.severity, f"{self.what} +{d:g}", self.source,
                                       float(d)))
            self.last_rise = t
        self.last = v


class EkfCheck:
    """ArduCopter's EKF check on (velocity, position, height, compass) variances: each at or above the
    threshold is a WARNING; two of compass / velocity / position for EKF_FAILSAFE_S is the failsafe rule
    (CRITICAL), cleared after as long below."""

    def __init__(self, source: str, thresh: float = FS_EKF_THRESH, rule: bool = True, what: str = "variance"):
        self.thresh, self.rule = thresh, rule
        self.levels = {k: Level("ekf", f"{source}.{k}", [(thresh, WARNING, f"EKF {name} {what}")])
                       for k, name in (("vel", "velocity"), ("pos", "position"), ("hgt", "height"),
                                       ("mag", "compass"))}
        self.source = source
        self.bad = False
        self._since: float | None = None  # when the rule's state started to differ from ``bad``

    def update(self, t: float, vel: float, pos: float, hgt: float, mag: float,
               out: list[HealthEvent]) -> None:
        for k, v in (("vel", vel), ("pos", pos), ("hgt", hgt), ("mag", mag)):
            self.levels[k].update(t, v, out)
        if not self.rule:
            return
        over = sum(1 for v in (mag, vel, pos) if v >= self.thresh) >= 2  # NaN compares False
        if over == self.bad:
            self._since = None
            return
        if self._since is None:
            self._since = t
        if t - self._since >= EKF_FAILSAFE_S - 1e-9:
            self.bad = over
            self._since = None
            if over:
                text = (f"EKF failsafe rule: 2 of compass/velocity/position variance >= {self.thresh:g} "
                        f"for {EKF_FAILSAFE_S:g} s")
                out.append(HealthEvent(t, "ekf", CRITICAL, text, self.source))
            else:
                out.append(HealthEvent(t, "ekf", INFO, "EKF variances back below the failsafe rule",
                                       self.source))


class GpsCheck:
    """A 3D fix (type 3 and above) lost after having one, and back; HDOP and satellites against ArduPilot's
    defaults while there is a fix."""

    def __init__(self, source: str, hdop_good: float = GPS_HDOP_GOOD, min_sats: int = GPS_MIN_SATS):
        self.source = source
        self.had_fix = False
        self.fix: bool | None = None
        self.hdop = Level("gps", f"{source} HDOP", [(hdop_good, NOTICE, "GPS HDOP")])
        self.min_sats = min_sats
        self.low_sats = False

    def update(self, t: float, fix_type: float, hdop: float, sats: float, out: list[HealthEvent]) -> None:
        fix = fix_type >= 3
        if self.fix is not None and fix != self.fix and self.had_fix:  # the first fix is not news
            if fix:
                out.append(HealthEvent(t, "gps", INFO, f"GPS 3D fix back (type {int(fix_type)})", self.source,
                                       float(fix_type)))
            else:
                out.append(HealthEvent(t, "gps", WARNING, f"GPS fix lost (type {int(fix_type)})", self.source,
                                       float(fix_type)))
        self.fix = fix
        self.had_fix |= fix
        if not fix:
            return
        self.hdop.update(t, hdop, out)
        if sats != sats:
            return
        if not self.low_sats and sats < self.min_sats:
            self.low_sats = True
            out.append(HealthEvent(t, "gps", NOTICE, f"GPS satellites {int(sats)} < {self.min_sats}",
                                   f"{self.source} satellites", float(sats)))
        elif self.low_sats and sats > self.min_sats:
            self.low_sats = False
            out.append(HealthEvent(t, "gps", INFO, f"GPS satellites back to {int(sats)}",
                                   f"{self.source} satellites", float(sats)))


def summary(events: list[HealthEvent]) -> str:
    """One line: how many events of each kind, and the worst."""
    if not events:
        return "no autopilot health events"
    by: dict[str, int] = {}
    for e in events:
        by[e.kind] = by.get(e.kind, 0) + 1
    worst = min(events, key=lambda e: (e.severity, e.t))
    return (", ".join(f"{k} {n}" for k, n in sorted(by.items()))
            + f"; worst {SEVERITY_NAMES[worst.severity]}: {worst.text}")

