"""What the GCS sees: NAMED_VALUE_FLOAT telemetry of the twin and rate-limited STATUSTEXT alerts.

``TwinMessages`` only builds pymavlink messages (no I/O) so the live daemon and the annotated-tlog writer
share one encoding. ``AlertPolicy`` is a pure state machine over (time, C, evolution events) that returns
``(severity, text)`` pairs; the caller turns them into STATUSTEXTs with ``TwinMessages.statustext``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mdk_mav.credibility.envelope import conditions

# Real MAV_SEVERITY values (common.xml), re-exported so callers need not import a dialect.
EMERGENCY = mavlink2.MAV_SEVERITY_EMERGENCY
ALERT = mavlink2.MAV_SEVERITY_ALERT
CRITICAL = mavlink2.MAV_SEVERITY_CRITICAL
ERROR = mavlink2.MAV_SEVERITY_ERROR
WARNING = mavlink2.MAV_SEVERITY_WARNING
NOTICE = mavlink2.MAV_SEVERITY_NOTICE
INFO = mavlink2.MAV_SEVERITY_INFO
DEBUG = mavlink2.MAV_SEVERITY_DEBUG

PREFIX = "MDK: "
STATUSTEXT_LEN = 50  # bytes in STATUSTEXT.text (MAVLink 1 and 2 without chunking)
NAME_LEN = 10  # bytes in NAMED_VALUE_FLOAT.name

# Names as they appear in the GCS (Mission Planner shows them as MAV_<name>).
CRED = "MDK_CRED"
ERR = "MDK_ERR"
SEQ = "MDK_SEQ"
EVO = "MDK_EVO"
LAT = "MDK_LAT"
ERRH = "MDK_ERRH"  # the window H-step error (credibility.horizon > 1), sent after the paper's five
ENV = "MDK_ENV"  # training envelope: 0 inside, 1 a flight condition outside, 2 motor levels only
ALRM = "MDK_ALRM"  # credibility.detector cusum: the CUSUM statistic / its threshold (WARNING at 1)
NAMES = (CRED, ERR, SEQ, EVO, LAT, ERRH, ENV, ALRM)
ENV_NOTE = " (outside envelope)"  # on a WARNING / CRITICAL while the twin is outside: fits the 50 bytes


def clip_text(text: str, limit: int = STATUSTEXT_LEN) -> bytes:
    """UTF-8 bytes of ``text`` cut to ``limit`` without splitting a multi-byte character."""
    raw = text.encode("utf-8", errors="replace")
    if len(raw) <= limit:
        return raw
    return raw[:limit].decode("utf-8", errors="ignore").encode("utf-8")


def env_value(envelope) -> float | None:
    """MDK_ENV of a StepResult.envelope: None (not judged) -> not sent, else ``envelope.verdict``: 0.0
    inside, 1.0 a flight condition outside, 2.0 only motor levels outside."""
    from mdk_mav.credibility.envelope import verdict

    v = verdict(envelope)
    return None if v is None else float(v)


def alarm_level(cusum, params: dict | None) -> float | None:
    """MDK_ALRM: the CUSUM statistic over its threshold (the WARNING comes at 1); None (not sent) without a
    CUSUM verdict. ``params``: the twin's ``cusum_params``."""
    if params is None or cusum is None:
        return None
    v = float(cusum)
    return v / float(params["h"]) if math.isfinite(v) else None


def boot_ms(uptime_s: float) -> int:
    """time_boot_ms field (uint32) from the daemon's uptime, wrapping like an autopilot clock would."""
    return int(max(uptime_s, 0.0) * 1000.0) & 0xFFFFFFFF


class SendSchedule:
    """When the twin's NAMED_VALUE_FLOATs go out at ``send_hz``: the daemon asks on its monotonic clock, a
    replay's annotated.tlog on the sample clock; one rule for both.

    Due times are one period apart (so the mean rate is ``send_hz`` even when the sample step does not
    divide the period - 30.3 Hz samples sent "every >= 0.2 s" would give 4.3 Hz), with a microsecond of
    tolerance for float grids; the schedule restarts after ``restart()`` and after falling a period behind.
    """

    def __init__(self, send_hz: float) -> None:
        self.period = 1.0 / float(send_hz)
        self._due = -math.inf

    def restart(self) -> None:
        self._due = -math.inf

    def due(self, t: float) -> bool:
        if t < self._due - 1e-6:
            return False
        late = self._due == -math.inf or self._due + self.period <= t
        self._due = t + self.period if late else self._due + self.period
        return True


class TwinMessages:
    """Builds the twin's MAVLink messages from (sysid, compid); the caller sends them."""

    def __init__(self, mav, sysid: int, compid: int = 191):
        # Packing uses the MAVLink instance's source ids, so they are set here once: every message
        # the daemon emits must appear to come from the vehicle's system, component 191.
        self.mav = mav
        self.sysid = int(sysid)
        self.compid = int(compid)
        mav.srcSystem = self.sysid
        mav.srcComponent = self.compid

    def named_values(self, time_boot_ms: int, cred, err, seq, evo, lat_ms, err_h=None, env=None,
                     alarm_level=None) -> list:
        """One NAMED_VALUE_FLOAT per finite value; an undefined value (window not full yet) is left out
        rather than sent as NaN, which several GCS charts cannot draw."""
        out = []
        for name, value in zip(NAMES, (cred, err, seq, evo, lat_ms, err_h, env, alarm_level), strict=True):
            if value is None:
                continue
            v = float(value)
            if not math.isfinite(v):
                continue
            out.append(self.mav.named_value_float_encode(int(time_boot_ms) & 0xFFFFFFFF, name.encode(), v))
        return out

    def statustext(self, severity: int, text: str):
        return self.mav.statustext_encode(int(severity), clip_text(PREFIX + text))


@dataclass
class _Kind:
    last_sent: float = -math.inf


@dataclass
class AlertPolicy:
    """Decides which STATUSTEXTs to send.

    Severities follow what GCSs do with them: QGroundControl reads NOTICE and worse aloud and flags
    ERROR and worse as critical, so only what the operator should hear is NOTICE or worse.

    - INFO on start, when the link goes stale and when it recovers (logged, not spoken);
- WARNING when the link is up but the twin has not stepped for link.stale_s (``on_stall``: a stream
  stopped, or the vehicle's clock jumped), INFO when it steps again;
    - WARNING once per episode in which C stays below ``alert_threshold`` for ``alert_after_s``, or, when
      the twin's CUSUM decides (``alarm`` given: credibility.detector cusum), at once when it alarms - the
      CUSUM is its own evidence accumulator, and C stays what the GCS plots;
    - NOTICE when C is back above the threshold (the alarm off) for ``alert_after_s`` (so C hovering at the
      threshold does not flap) after a WARNING: the all-clear is spoken like the warning was; the text says
      whether an accepted evolution preceded it;
    - CRITICAL once per episode when ``critical_after_failures`` evolutions in a row fail to bring C back:
      a rolled-back evolution fails at once, an accepted one fails when another evolution event arrives
      while C is still below; an evolution event while a flight condition is outside the training
      envelope is not counted (a twin that cannot learn what it has never seen is no news).
    - NOTICE when a flight condition leaves the training envelope (``envelope``: StepResult.envelope;
      credibility/envelope.py) naming the first one, INFO when they have been back inside for
      ``alert_after_s``:
      not a vehicle fault, but C means less there; a WARNING / CRITICAL sent while one is outside says so
      (ENV_NOTE), so "never seen this" is told from "not behaving like itself". Motor levels alone beyond
      the training range say nothing here: that is what a motor fault looks like;
    Every kind is rate-limited to one per ``statustext_min_interval_s``; a WARNING/CRITICAL held back by
    the limit is sent later if its condition still holds.
    """

    gcs_cfg: object
    _kinds: dict = field(default_factory=dict)
    _below_since: float | None = None
    _above_since: float | None = None
    _warned: bool = False
    _critical_sent: bool = False
    _failures: int = 0
    _pending_accepted: bool = False
    _evolved_since_warning: bool = False
    _env_out: bool = False
    _env_in_since: float | None = None

    @property
    def threshold(self) -> float:
        return float(self.gcs_cfg.alert_threshold)

    def _emit(self, kind: str, t: float, severity: int, text: str) -> list[tuple[int, str]]:
        k = self._kinds.setdefault(kind, _Kind())
        if t - k.last_sent < float(self.gcs_cfg.statustext_min_interval_s):
            return []
        k.last_sent = t
        return [(severity, text)]

    def on_start(self, t: float) -> list[tuple[int, str]]:
        return self._emit("start", t, INFO, "twin started")

    def on_link(self, t: float, state: str) -> list[tuple[int, str]]:
        if state == "stale":
            return self._emit("stale", t, INFO, "telemetry stale, twin paused")
        if state == "recovered":
            return self._emit("recovered", t, INFO, "telemetry back, twin resumed")
        raise ValueError(f"unknown link state {state!r}")

    def on_stall(self, t: float, what: str) -> list[tuple[int, str]]:
        """The link is up but the twin stopped stepping (a stream died, the vehicle's clock jumped):
        the GCS must not take silence for a steady C."""
        return self._emit("stall", t, WARNING, f"twin stalled: {what}")

    def on_unstall(self, t: float) -> list[tuple[int, str]]:
        return self._emit("unstall", t, INFO, "twin stepping again")

    @property
    def failures(self) -> int:
        return self._failures

    def _envelope(self, t: float, envelope) -> list[tuple[int, str]]:
        if envelope is None:  # not judged (ground, no envelope): no change either way
            return []
        envelope = conditions(envelope)
        if envelope:
            self._env_in_since = None
            if self._env_out:
                return []
            sent = self._emit("env_out", t, NOTICE, "outside envelope: " + envelope[0].text(short=True))
            self._env_out = bool(sent)
            return sent
        if not self._env_out:
            return []
        if self._env_in_since is None:
            self._env_in_since = t
        if t - self._env_in_since < float(self.gcs_cfg.alert_after_s):
            return []
        sent = self._emit("env_in", t, INFO, "back inside training envelope")
        self._env_out = not sent
        return sent

    def update(self, t: float, C, evolution_event: str | None = None, envelope=None,
               alarm: bool | None = None) -> list[tuple[int, str]]:
        """``alarm``: the twin's detector verdict (StepResult.alarm); None = the window rule on C."""
        out: list[tuple[int, str]] = self._envelope(t, envelope)
        note = ENV_NOTE if conditions(envelope) else ""
        undefined = C is None or not math.isfinite(float(C))
        cusum = alarm is not None
        if cusum:
            below, wait = bool(alarm) and not undefined, 0.0
            low_text, back_text = "dynamics changed", "residual back"
        else:
            below, wait = not undefined and float(C) < self.threshold, float(self.gcs_cfg.alert_after_s)
            low_text, back_text = "credibility low", "C back"

        if evolution_event is not None:
            if evolution_event not in ("accepted", "rolled_back", "reverted"):
                raise ValueError(f"unknown evolution event {evolution_event!r}")
            # outside the training envelope an evolution that fails says nothing about the vehicle (the
            # twin has never seen this): not counted towards CRITICAL
            if below and not note:
                if self._pending_accepted:
                    self._failures += 1  # the previous accepted evolution did not bring C back
                    self._pending_accepted = False
                if evolution_event in ("rolled_back", "reverted"):  # reverted: undone by its probation
                    self._failures += 1
                else:
                    self._pending_accepted = True
            if evolution_event == "accepted":
                self._evolved_since_warning = True

        if undefined:
            return out  # window not full (start, after a gap): no verdict either way

        if below:
            self._above_since = None
            if self._below_since is None:
                self._below_since = t
            if not self._warned and t - self._below_since >= wait:
                sent = self._emit("warning", t, WARNING, f"{low_text} C={float(C):.2f}{note}")
                if sent:
                    self._warned = True
                    self._evolved_since_warning = False
                    out += sent
            if not self._critical_sent and self._failures >= int(self.gcs_cfg.critical_after_failures):
                text = f"{self._failures} evolutions failed C={float(C):.2f}{note}"
                sent = self._emit("critical", t, CRITICAL, text)
                if sent:
                    self._critical_sent = True
                    out += sent
        else:
            if self._above_since is None:
                self._above_since = t
            if self._warned and t - self._above_since < float(self.gcs_cfg.alert_after_s):
                return out  # debounce: C hovering at the threshold must not flap WARNING/NOTICE
            if self._warned:
                how = f"evolved, {back_text}" if self._evolved_since_warning else back_text
                out += self._emit("back", t, NOTICE, f"{how} {float(C):.2f}")
            self._below_since = None
            self._warned = False
            self._critical_sent = False
            self._failures = 0
            self._pending_accepted = False
            self._evolved_since_warning = False
        return out

    def reset_episode(self) -> None:
        """After a telemetry gap: the below/above clocks restart (a gap is neither)."""
        self._below_since = None
        self._above_since = None
