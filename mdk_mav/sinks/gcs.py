"""What the GCS sees: the twin's record as NAMED_VALUE_FLOAT telemetry and its alerts as STATUSTEXT.

Encoding and pacing only - what to say is the twin's decision (twin/alerts.py, ``StepResult.alerts``).
``TwinMessages`` only builds pymavlink messages (no I/O) so the live daemon and the annotated-tlog writer
share one encoding; ``values`` turns a step's record into (name, value) pairs, one per field that
mdk_mav/record.py sends (``Field.gcs``); ``SendSchedule`` paces them.
"""

from __future__ import annotations

import math

from mdk_mav import record
from mdk_mav.record import ALERT, CRITICAL, DEBUG, EMERGENCY, ERROR, INFO, NOTICE, WARNING  # noqa: F401

PREFIX = "MDK: "
STATUSTEXT_LEN = 50  # bytes in STATUSTEXT.text (MAVLink 1 and 2 without chunking)
NAME_LEN = 10  # bytes in NAMED_VALUE_FLOAT.name
# Names as they appear in the GCS (Mission Planner shows them as MAV_<name>), in the record's order
_SENT = tuple(f for f in record.FIELDS if f.gcs)
NAMES = tuple(f.gcs for f in _SENT)


def clip_text(text: str, limit: int = STATUSTEXT_LEN) -> bytes:
    """UTF-8 bytes of ``text`` cut to ``limit`` without splitting a multi-byte character."""
    raw = text.encode("utf-8", errors="replace")
    if len(raw) <= limit:
        return raw
    return raw[:limit].decode("utf-8", errors="ignore").encode("utf-8")


def as_sent(text: str) -> str:
    """A STATUSTEXT's text as the GCS shows it: prefixed, cut to the 50 bytes."""
    return clip_text(PREFIX + text).decode("utf-8")


def env_value(envelope) -> float | None:
    """MDK_ENV of a StepResult.envelope: None (not judged) -> not sent, else ``envelope.verdict``: 0.0
    inside, 1.0 a flight condition outside, 2.0 only motor levels outside."""
    from mdk_mav.credibility.envelope import verdict

    v = verdict(envelope)
    return None if v is None else float(v)


_ENCODE = {"envelope": env_value}


def values(r, **given) -> list[tuple[str, float]]:
    """(NAMED_VALUE_FLOAT name, value) of step result ``r`` (any object with the record's attributes), the
    fields mdk_mav/record.py sends, in its order; ``given`` replaces fields the sender knows better (the
    daemon's slowest step since its last send). A value that is undefined (None, NaN: the window not full
    yet) is left out rather than sent as NaN, which several GCS charts cannot draw."""
    out = []
    for f in _SENT:
        v = given[f.name] if f.name in given else getattr(r, f.name, None)
        v = _ENCODE[f.name](v) if f.name in _ENCODE else v
        if v is None:
            continue
        v = float(v)
        if math.isfinite(v):
            out.append((f.gcs, v))
    return out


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

    def named_values(self, time_boot_ms: int, pairs) -> list:
        """One NAMED_VALUE_FLOAT per (name, value) pair (``values``)."""
        ms = int(time_boot_ms) & 0xFFFFFFFF
        return [self.mav.named_value_float_encode(ms, name.encode(), float(v)) for name, v in pairs]

    def statustext(self, severity: int, text: str):
        return self.mav.statustext_encode(int(severity), clip_text(PREFIX + text))
