"""The "clear" rules a generic, uncalibrated twin may WARN on (issue 22 item 1).

A generic twin knows no vehicle, so it has no healthy level to compare with; these rules need none. Each
looks at the state (N motors as 0..1 fractions, x y z, roll pitch yaw, mdk_mav.layout) and, for the last
one, the autopilot's attitude setpoint, and holds its condition for a time in seconds before it fires:

- ``Tumble``: |roll| or |pitch| beyond ``limit_deg`` (60: the "upset" of issue 22; ArduPilot's ANGLE_MAX
  is 30-45 deg) while the motors run (the largest output above ``running``), for ``hold_s``.
- ``MotorLimit``: one motor at its minimum while another is high - ArduCopter never commands a motor below
  MOT_SPIN_MIN (about 1150 us) in flight, so an output <= ``low`` (0.01 = 1010 us on a 1000-2000 range)
  while another is above ``high`` (0.4 = 1400 us) is a motor switched off (ESC, passthrough, failsafe) -
  if it ran before in this flight (above ``high``): a channel that never runs is not a motor (a VTOL's);
  or one motor saturated (>= ``sat``) while the others' mean is ``sat_gap`` below it: the autopilot asks a
  motor for all it has and the others are not at their limit - it is losing that motor.
- ``SetpointNotFollowed``: the desired attitude (roll_des / pitch_des, the extras) more than ``bound_deg``
  from the achieved one for ``hold_s``. ArduCopter's crash check disarms at 30 deg for 2 s
  (CRASH_CHECK_ANGLE_DEVIATION_DEG, CRASH_CHECK_TRIGGER_SEC); this warns at the same bound in half the time.

Each is a detector (credibility.finding): ``update(t, x[, roll_des, pitch_des]) -> bool``, ``evidence``,
``reset()``, ``finding()``. A sample more than ``gap_s`` after the previous one restarts the hold.
``EventRules`` runs the three and keeps the first finding.

Three findings that are not rules on a sample but on a whole pass (issue 22 item 3), each with when it
started and its numbers: :func:`envelope_finding` (the first judged sample with a flight condition outside
the training envelope, credibility/envelope.py), :func:`estimator_finding` (the autopilot's own EKF / GPS
records of WARNING or worse, state/health.py) and :func:`gap_finding` (the gaps between the assembled
segments: link or logging).
"""

from __future__ import annotations

import math

import numpy as np

from mdk_mav.credibility.finding import make_finding
from mdk_mav.geometry import FrameGeometry

GAP_S = 1.0
DEG = 180.0 / math.pi


class _Held:
    """A condition that must hold ``hold_s`` seconds: ``step(t, cond) -> on``; ``since`` = first sample."""

    def __init__(self, hold_s: float, gap_s: float = GAP_S) -> None:
        self.hold_s, self.gap_s = float(hold_s), float(gap_s)
        self.reset()

    def reset(self) -> None:
        self.since: float | None = None
        self.t_prev: float | None = None

    def step(self, t: float, cond: bool) -> bool:
        if self.t_prev is not None and t - self.t_prev > self.gap_s:
            self.since = None
        self.t_prev = t
        if not cond:
            self.since = None
            return False
        if self.since is None:
            self.since = t
        return t - self.since >= self.hold_s - 0.02  # 20 ms: clock jitter of a 10 Hz log


class _Rule:
    kind = ""

    def __init__(self, hold_s: float, gap_s: float) -> None:
        self.held = _Held(hold_s, gap_s)
        self.reset()

    def reset(self) -> None:
        self.held.reset()
        self.evidence = 0.0
        self.on = False
        self._finding = None

    def finding(self) -> dict | None:
        return self._finding

    def _fire(self, on: bool, text: str, numbers: dict) -> bool:
        if on and (not self.on or self._finding is None):
            self._finding = make_finding(self.kind, text, self.held.since, numbers)
        self.on = on
        return on


def _motors(x) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    return x[: len(x) - 6]


class Tumble(_Rule):
    kind = "tumble"

    def __init__(self, limit_deg: float = 60.0, hold_s: float = 0.2, running: float = 0.12,
                 gap_s: float = GAP_S) -> None:
        super().__init__(hold_s, gap_s)
        self.limit, self.running = math.radians(limit_deg), float(running)

    def update(self, t: float, x) -> bool:
        v = x.tolist() if isinstance(x, np.ndarray) else list(x)
        roll, pitch = float(v[-3]), float(v[-2])
        worst = max(abs(roll), abs(pitch))
        running = max(v[:-6]) > self.running
        self.evidence = worst / self.limit if running else 0.0
        on = self.held.step(float(t), running and worst > self.limit)
        if not on:
            return self._fire(False, "", {})
        axis = "roll" if abs(roll) >= abs(pitch) else "pitch"
        ang = roll if axis == "roll" else pitch
        return self._fire(on, f"tumble: {axis} {ang * DEG:+.0f} deg", {
            "roll_deg": roll * DEG, "pitch_deg": pitch * DEG, "limit_deg": self.limit * DEG})


class MotorLimit(_Rule):
    kind = "motor_limit"

    def __init__(self, geom: FrameGeometry | None = None, low: float = 0.01, high: float = 0.40,
                 sat: float = 0.98, sat_gap: float = 0.25, hold_s: float = 0.2, gap_s: float = GAP_S) -> None:
        self.geom, self.low, self.high, self.sat, self.sat_gap = geom, low, high, sat, sat_gap
        super().__init__(hold_s, gap_s)

    def reset(self) -> None:
        super().reset()
        self.motor: int | None = None
        self.ran: list[bool] | None = None  # per motor: above ``high`` at some sample since the reset

    def _name(self, i: int) -> str:
        if self.geom is None or i >= self.geom.n_motors:
            return f"motor {i + 1}"
        return f"motor {i + 1} ({self.geom.motors[i].position})"

    def update(self, t: float, x) -> bool:
        u = _motors(x).tolist()
        n = len(u)
        if self.ran is None or len(self.ran) != n:
            self.ran = [False] * n
        self.ran = [r or v > self.high for r, v in zip(self.ran, u, strict=True)]
        lo = min(range(n), key=u.__getitem__)
        hi = max(range(n), key=u.__getitem__)
        top_other = max(v for i, v in enumerate(u) if i != lo)
        mean_other = (sum(u) - u[hi]) / (n - 1)
        stopped = u[lo] <= self.low and self.ran[lo] and top_other > self.high
        saturated = u[hi] >= self.sat and mean_other <= u[hi] - self.sat_gap
        which = lo if stopped else hi
        ev_stop = top_other / self.high if u[lo] <= self.low else 0.0
        ev_sat = (u[hi] - mean_other) / self.sat_gap if u[hi] >= self.sat else 0.0
        self.evidence = max(ev_stop, ev_sat)
        cond = stopped or saturated
        if cond and self.held.since is not None and self.motor is not None and which != self.motor:
            self.held.since = None  # another motor: the hold starts again
        on = self.held.step(float(t), cond)
        self.motor = which if cond else None
        if not on:
            return self._fire(False, "", {})
        what = "stopped" if stopped else "at max"
        return self._fire(on, f"{self._name(which)} {what}", {
            "motor": which + 1, "state": "stopped" if stopped else "saturated", "outputs": u})


class SetpointNotFollowed(_Rule):
    kind = "setpoint_not_followed"

    def __init__(self, bound_deg: float = 30.0, hold_s: float = 1.0, gap_s: float = GAP_S) -> None:
        super().__init__(hold_s, gap_s)
        self.bound = math.radians(bound_deg)

    def update(self, t: float, x, roll_des: float | None = None, pitch_des: float | None = None) -> bool:
        err = []
        for des, got in ((roll_des, x[-3]), (pitch_des, x[-2])):
            ok = des is not None and math.isfinite(des)
            err.append(abs(math.remainder(float(des) - float(got), 2 * math.pi)) if ok else float("nan"))
        if not any(math.isfinite(e) for e in err):
            self.held.reset()  # no setpoint: no evidence either way
            self.evidence = 0.0
            return self._fire(False, "", {})
        e = [v if math.isfinite(v) else -1.0 for v in err]
        worst = max(e)
        self.evidence = worst / self.bound
        on = self.held.step(float(t), worst > self.bound)
        if not on:
            return self._fire(False, "", {})
        axis = "roll" if e[0] >= e[1] else "pitch"
        return self._fire(on, f"setpoint not followed: {axis} {worst * DEG:.0f} deg", {
            "roll_error_deg": err[0] * DEG, "pitch_error_deg": err[1] * DEG, "bound_deg": self.bound * DEG})


class EventRules:
    """The three rules together: ``update(t, x, roll_des, pitch_des) -> bool`` (any on); ``finding()`` =
    the first rule that fired in this flight (a tumble after a motor stopped is the consequence, not the
    news), ``findings()`` all of them."""

    def __init__(self, geom: FrameGeometry | None = None, **kw) -> None:
        self.rules = [MotorLimit(geom), Tumble(), SetpointNotFollowed()]
        self.reset()

    def reset(self) -> None:
        for r in self.rules:
            r.reset()
        self._first: dict | None = None

    @property
    def evidence(self) -> float:
        return max(r.evidence for r in self.rules)

    def update(self, t: float, x, roll_des: float | None = None, pitch_des: float | None = None) -> bool:
        on = [self.rules[0].update(t, x), self.rules[1].update(t, x),
              self.rules[2].update(t, x, roll_des, pitch_des)]
        if self._first is None:
            for r, o in zip(self.rules, on, strict=True):
                if o:
                    self._first = r.finding()
                    break
        return any(on)

    def finding(self) -> dict | None:
        return self._first

    def findings(self) -> list[dict]:
        return [f for f in (r.finding() for r in self.rules) if f is not None]


# ---- findings of a whole pass --------------------------------------------------------------------------

ESTIMATOR_KINDS = ("ekf", "gps")
WARNING_SEVERITY = 4  # MAV_SEVERITY WARNING


def envelope_finding(t, envelopes) -> dict | None:
    """The first judged sample (``envelopes``: StepResult.envelope per sample, None = not judged) with a
    flight condition outside the training envelope, with the worst excess of each feature over the pass."""
    from mdk_mav.credibility.envelope import conditions

    first, worst, n = None, {}, 0
    for tk, e in zip(t, envelopes, strict=True):
        out = conditions(e) if e is not None else ()
        if not out:
            continue
        n += 1
        if first is None:
            first = (float(tk), out[0])
        for o in out:
            w = worst.get(o.name)
            if w is None or abs(o.value - o.limit) > abs(w.value - w.limit):
                worst[o.name] = o
    if first is None:
        return None
    return make_finding("envelope", "beyond envelope: " + first[1].text(short=True), first[0], {
        "samples_outside": n, "first": first[1].text(),
        "worst": {k: {"value": float(o.value), "limit": float(o.limit), "text": o.text()}
                  for k, o in worst.items()}})


def estimator_finding(events) -> dict | None:
    """The autopilot's EKF / GPS records of WARNING or worse (HealthEvents, time order): when the first
    came, the worst, how many, from which records."""
    bad = [e for e in events if e.kind in ESTIMATOR_KINDS and e.severity <= WARNING_SEVERITY]
    if not bad:
        return None
    worst = min(bad, key=lambda e: (e.severity, e.t))
    first = bad[0]
    what = "EKF" if first.kind == "ekf" else "GPS"
    return make_finding("estimator", f"estimator: {what}: {first.text}", first.t, {
        "events": len(bad), "first": first.text, "first_source": first.source, "worst": worst.text,
        "worst_severity": int(worst.severity), "sources": sorted({e.source for e in bad}),
        "value": first.value})


def gap_finding(segments, rate_hz: float, gap_s: float) -> dict | None:
    """The gaps between assembled segments longer than ``gap_s`` (state.gap_s: the link or the log lost
    the stream; the twin restarts after each): when the first began, how many, the longest."""
    gaps = []
    for a, b in zip(segments, segments[1:], strict=False):
        if len(a) and len(b):
            d = float(b.t[0]) - float(a.t[-1]) - 1.0 / float(rate_hz)
            if d >= gap_s:
                gaps.append((float(a.t[-1]), d))
    if not gaps:
        return None
    longest = max(d for _, d in gaps)
    return make_finding("link_gap", f"stream gap {gaps[0][1]:.1f} s ({len(gaps)} in all)", gaps[0][0], {
        "gaps": len(gaps), "longest_s": longest, "total_s": sum(d for _, d in gaps),
        "first_gap_s": gaps[0][1]})
