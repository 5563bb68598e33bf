"""The autopilot's own health records, as events on the state's clock (issue 22 item 2).

Placeholder of the contract: filled in by the health step."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass
class HealthEvent:
    t: float  # seconds, the clock of the state samples
    kind: str  # error event message mode failsafe ekf vibration clipping battery gps radio
    severity: int  # MAV_SEVERITY: 0 EMERGENCY .. 2 CRITICAL, 3 ERROR, 4 WARNING, 5 NOTICE, 6 INFO, 7 DEBUG
    text: str
    source: str  # the record / message it came from, e.g. "ERR", "XKF4.SV", "STATUSTEXT"
    value: float | None = None
