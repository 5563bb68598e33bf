"""The daemon's parts, in MAVProxy's module style: each part owns its state and is driven by hooks.

``Daemon`` (run.py) calls every part's hook in turn; a part never reaches into another part's state, it
reads what it needs through the few attributes the others publish (``link.state``, ``stage.twin`` ...).
``now`` is always the daemon's monotonic clock; the twin's own time (the vehicle's clock) travels in the
sample.
"""

from __future__ import annotations


class Part:
    def on_message(self, msg, now: float) -> None:
        """Every message of the locked vehicle (other systems' frames never get here)."""

    def on_step(self, sample, r, lat_ms: float, now: float) -> None:
        """One twin step: the assembled ``sample``, its StepResult ``r`` and how long the step took."""

    def on_tick(self, now: float) -> None:
        """Once per loop pass (every ~0.05 s, and after each message)."""

    def on_link_up(self, now: float, first: bool) -> None:
        """The vehicle's heartbeat was seen on a fresh link; ``first`` for the first link since start."""

    def on_stale(self, now: float) -> None:
        """Telemetry stopped for link.stale_s (the link may still be open)."""

    def on_recovered(self, now: float) -> None:
        """Telemetry is back after a stale period."""

    def on_reset(self, why: str) -> None:
        """The sample stream broke (stale telemetry, a reopened link): no window may span it."""

    def on_spoof(self, now: float, active: bool, why: str | None) -> None:
        """A second source of the vehicle's own ids appeared (``active``) or went (sources/sameid.py):
        nothing learned from the stream may be kept while it lasts."""
