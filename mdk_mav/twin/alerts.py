"""What the twin tells the operator: the STATUSTEXT decisions (severity and text), made in the twin.

``AlertPolicy`` is a pure state machine over (time, C, evolution events, envelope, the detector's alarm)
that returns ``(severity, text)`` pairs; the Twin owns one and puts each step's pairs in
``StepResult.alerts``; the daemon asks it about the link (start, stale, recovered, stall). The sinks only
encode the pairs as STATUSTEXT and send them (sinks/gcs.py). ``replay_policy`` runs a fresh policy over
per-sample columns: what a twin would have said with another C or another alarm (calibration, benches).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from mdk_mav.credibility.envelope import conditions
from mdk_mav.credibility.finding import MAX_TEXT_BYTES
from mdk_mav.record import CRITICAL, INFO, NOTICE, WARNING

CLEAR_EVENTS = ("tumble", "motor_limit", "setpoint_not_followed")  # credibility/events.py's kinds
ENV_NOTE = " (outside envelope)"  # on a WARNING / CRITICAL while the twin is outside, where it fits
# the autopilot's own records a WARNING cites (state/health.py): its WARNING or worse within this many
# seconds before the twin's (issue 22: the autopilot flagged a GPS glitch 27.9 s before an upset)
AUTOPILOT_LOOKBACK_S = 30.0
AUTOPILOT_SEVERITY = 4  # MAV_SEVERITY WARNING and worse
_AP_LABEL = {"ekf": "EKF", "gps": "GPS", "failsafe": "failsafe", "vibration": "vibration",
             "clipping": "IMU clipping", "battery": "battery", "radio": "radio", "error": "error",
             "message": "message", "mode": "mode", "event": "event"}
LINES_KEPT = 100  # the full lines of the WARNINGs said, for summary.json (live: the last ones)


def with_note(text: str, note: str) -> str:
    """A WARNING's text with the envelope note when both fit the STATUSTEXT (the finding comes first)."""
    return text + note if len((text + note).encode("utf-8")) <= MAX_TEXT_BYTES else text


def _fits(text: str) -> bool:
    return len(text.encode("utf-8")) <= MAX_TEXT_BYTES


def autopilot_note(events, times, t: float, lookback_s: float = AUTOPILOT_LOOKBACK_S):
    """The autopilot's record a WARNING at ``t`` cites: the most severe of its WARNING-or-worse events in
    the ``lookback_s`` before (the latest of equals), as (event, seconds before); None without one.
    ``events`` in time order, ``times`` their t (bisect: nothing after ``t`` is seen)."""
    import bisect

    hi = bisect.bisect_right(times, t)
    lo = bisect.bisect_left(times, t - lookback_s, 0, hi)
    best = None
    for e in events[lo:hi]:
        if e.severity <= AUTOPILOT_SEVERITY and (best is None or e.severity <= best.severity):
            best = e
    return None if best is None else (best, float(t - best.t))


def note_texts(ev, dt: float, room: int | None = None) -> tuple[list[str], str]:
    """(the short notes, longest first, the first that fits is appended; the full note). ``room``: the bytes
    left after the finding, for a last note of the record's first words."""
    label = _AP_LABEL.get(ev.kind, ev.kind)
    full = f"autopilot: {ev.text} ({ev.source}) {dt:.1f} s earlier"
    notes = [f"; autopilot: {ev.text} {dt:.1f} s earlier", f"; AP: {ev.text} {dt:.0f}s ago",
             f"; AP: {ev.text}"]
    if room is not None:
        words, cut = ev.text.split(), ""
        for w in words:  # the record's first words that fit ("EKF variance ..." -> "EKF")
            if len(f"; AP: {cut} {w}".encode()) > room:
                break
            cut = f"{cut} {w}".strip()
        if cut:
            notes.append(f"; AP: {cut}")
    notes += [f"; AP {label} {dt:.0f}s ago", f"; AP {label}"]
    return notes, full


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
    - WARNING once per episode in which C stays below gamma for ``alert_after_s`` ("credibility low
      C=0.50": the window rule, the paper preset), or, with the twin's detectors (credibility.detector
      cusum), at once when one alarms, in the words of its finding: "dynamics changed: H-step error
      3.1x" (the CUSUM), "thrust low motor 1 (front-right) 97%", "tumble: roll +75 deg", "motor 3
      (rear-left) stopped", "setpoint not followed: roll 32 deg" - each kind once per episode, so a
      later, more specific finding (the motor behind a change) is said too. The CUSUM and the tests are
      their own evidence accumulators; C stays what the GCS plots (MDK_CRED), never in a detector's text;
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

    cfg: object  # the Config: gcs.alert_after_s, critical_after_failures, statustext_min_interval_s and
    # evolution.gamma, the one threshold (the evolution trigger's and the window rule's)
    label: str = ""  # what the twin is when it is not this vehicle's ("generic: not a twin of this vehicle")
    _kinds: dict = field(default_factory=dict)
    _below_since: float | None = None
    _above_since: float | None = None
    _warned: bool = False
    _said: set = field(default_factory=set)  # the finding kinds warned about in this episode
    _critical_sent: bool = False
    _failures: int = 0
    _pending_accepted: bool = False
    _evolved_since_warning: bool = False
    _env_out: bool = False
    _env_in_since: float | None = None
    autopilot: list = field(default_factory=list)  # the autopilot's health events (state/health.py), t order
    _ap_times: list = field(default_factory=list)
    lines: list = field(default_factory=list)  # per WARNING said: its full line and what it cites

    def note_autopilot(self, events) -> None:
        """Events the autopilot reported (HealthEvents, on the samples' clock, in time order): live one by
        one as they arrive, in replay the whole log's at once - a WARNING only sees those before it."""
        for e in events:
            if self._ap_times and e.t < self._ap_times[-1]:  # out of order: keep the list sorted
                import bisect

                i = bisect.bisect_right(self._ap_times, e.t)
                self._ap_times.insert(i, e.t)
                self.autopilot.insert(i, e)
            else:
                self._ap_times.append(e.t)
                self.autopilot.append(e)

    def _warning_text(self, t: float, kind: str, text: str, note: str) -> str:
        """The finding first, the autopilot's note if it fits, the envelope note if it fits; the whole line
        goes to ``lines``."""
        cited = autopilot_note(self.autopilot, self._ap_times, t) if self.autopilot else None
        sent, full, ap = text, text, None
        if cited is not None:
            ev, dt = cited
            shorts, note_full = note_texts(ev, dt, MAX_TEXT_BYTES - len(text.encode("utf-8")))
            full = f"{text}; {note_full}"
            sent = next((text + n for n in shorts if _fits(text + n)), text)
            ap = {"kind": ev.kind, "severity": ev.severity, "text": ev.text, "source": ev.source,
                  "t": ev.t, "seconds_before": dt}
        sent = with_note(sent, note)
        full += note
        self.lines.append({"t": float(t), "kind": kind, "text": sent, "line": full, "autopilot": ap})
        del self.lines[:-LINES_KEPT]
        return sent

    @property
    def threshold(self) -> float:
        return float(self.cfg.evolution.gamma)

    def _emit(self, kind: str, t: float, severity: int, text: str) -> list[tuple[int, str]]:
        k = self._kinds.setdefault(kind, _Kind())
        if t - k.last_sent < float(self.cfg.gcs.statustext_min_interval_s):
            return []
        k.last_sent = t
        return [(severity, text)]

    def on_start(self, t: float) -> list[tuple[int, str]]:
        """INFO "twin started"; a twin that is not this vehicle's says what it is, as a NOTICE (spoken)."""
        out = self._emit("start", t, INFO, "twin started")
        if self.label:
            out += self._emit("label", t, NOTICE, self.label)
        return out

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
        if t - self._env_in_since < float(self.cfg.gcs.alert_after_s):
            return []
        sent = self._emit("env_in", t, INFO, "back inside training envelope")
        self._env_out = not sent
        return sent

    def update(self, t: float, C, evolution_event: str | None = None, envelope=None,
               alarm: bool | None = None, findings: tuple = ()) -> list[tuple[int, str]]:
        """``alarm``: the twin's CUSUM verdict (StepResult.alarm); None = the window rule on C.
        ``findings``: the findings of the twin's detectors whose alarm is on (twin/detectors.py: clear
        events, thrust asymmetry, the CUSUM's, most specific first); each kind is said once per episode,
        one WARNING a step, the text the finding's own. A finding needs no C: a tumble is news while the
        twin's gate holds the sample out of scoring."""
        out: list[tuple[int, str]] = self._envelope(t, envelope)
        note = ENV_NOTE if conditions(envelope) else ""
        undefined = C is None or not math.isfinite(float(C))
        cusum = alarm is not None
        if cusum:
            below, wait, back_text = bool(alarm) and not undefined, 0.0, "residual back"
        else:
            below = not undefined and float(C) < self.threshold
            wait, back_text = float(self.cfg.gcs.alert_after_s), "C back"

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

        if undefined and not findings:
            return out  # window not full (start, after a gap), nothing alarming: no verdict either way

        if below:
            if self._below_since is None:
                self._below_since = t
        elif not undefined:
            self._below_since = None
        say = [(f["kind"], f["text"], tuple((f.get("numbers") or {}).get("covers", ()))) for f in findings]
        if below and t - self._below_since >= wait:
            if not cusum:
                say.append(("credibility_low", f"credibility low C={float(C):.2f}", ()))
            elif all(k != "dynamics_changed" and "dynamics_changed" not in c for k, _, c in say):
                say.append(("dynamics_changed", "dynamics changed", ()))  # a caller without the finding
        if below or say:
            self._above_since = None
            for kind, text, covers in say:
                if kind in self._said:
                    continue
                # a clear event (tumble, a motor stopped, a setpoint not followed) has its own rate limit:
                # behind a CUSUM WARNING sent a second earlier it was held for the interval and, being
                # short, often lost (2026-12-23: "setpoint not followed" gone behind "dynamics changed")
                lane = "warning_event" if kind in CLEAR_EVENTS else "warning"
                k = self._kinds.get(lane)
                if k is not None and t - k.last_sent < float(self.cfg.gcs.statustext_min_interval_s):
                    break  # rate-limited: said later if it still holds
                sent = self._emit(lane, t, WARNING, self._warning_text(t, kind, text, note))
                if sent:
                    self._said.update((kind, *covers))
                    self._warned = True
                    self._evolved_since_warning = False
                    out += sent
                break  # one WARNING a step: the next finding after the rate limit
            if below and not self._critical_sent and \
                    self._failures >= int(self.cfg.gcs.critical_after_failures):
                text = f"{self._failures} evolutions failed C={float(C):.2f}{note}"
                sent = self._emit("critical", t, CRITICAL, text)
                if sent:
                    self._critical_sent = True
                    out += sent
        else:
            if self._above_since is None:
                self._above_since = t
            if self._warned and t - self._above_since < float(self.cfg.gcs.alert_after_s):
                return out  # debounce: C hovering at the threshold must not flap WARNING/NOTICE
            if self._warned:
                how = f"evolved, {back_text}" if self._evolved_since_warning else back_text
                out += self._emit("back", t, NOTICE, f"{how} {float(C):.2f}")
            self._below_since = None
            self._warned = False
            self._said = set()
            self._critical_sent = False
            self._failures = 0
            self._pending_accepted = False
            self._evolved_since_warning = False
        return out

    def reset_episode(self) -> None:
        """After a telemetry gap: the below/above clocks restart (a gap is neither)."""
        self._below_since = None
        self._above_since = None


def replay_policy(t, C, cfg, events=None, envelope=None, alarm=None, new_segment=None,
                  start: bool = False, findings=None) -> list[tuple[float, int, str]]:
    """(t, severity, text) of every STATUSTEXT a fresh policy says over per-sample columns, as a twin
    would (a new segment restarts the episode clocks). ``alarm`` None: the window rule on C.
    ``findings``: per sample the active findings (a tuple, or one finding / None as in
    ``StepResult.finding``)."""
    pol = AlertPolicy(cfg)
    n = len(t)
    out = []
    if start and n:
        out += [(float(t[0]), s, x) for s, x in pol.on_start(float(t[0]))]
    for k in range(n):
        tk = float(t[k])
        if new_segment is not None and new_segment[k] and k > 0:
            pol.reset_episode()
        c = float(C[k])
        a = None if alarm is None else (bool(alarm[k]) if math.isfinite(float(alarm[k])) else False)
        ev = None if events is None else events[k]
        env = None if envelope is None else envelope[k]
        fs = () if findings is None or findings[k] is None else findings[k]
        fs = (fs,) if isinstance(fs, dict) else tuple(fs)
        for sev, text in pol.update(tk, c if math.isfinite(c) else None, ev, env, a, fs):
            out.append((tk, sev, text))
    return out
