"""Two sources of the locked vehicle's own (sysid, compid) on one link: a same-id spoofer, found by what it
cannot hide without the signing key.

* **Two addresses** (a udpin link): the vehicle's frames come from one UDP address, the first one its
  telemetry came from (or ``link.peer``). Frames of its ids from any other address are dropped and counted;
  the address may change (a restarted router) only after the pinned one has sent nothing for ``relock_s``.
  Behind mavlink-router every frame comes from the router's one address, so this rule cannot apply there.
* **Two interleaved clocks**: each state stream's autopilot time (``time_boot_ms``; SERVO_OUTPUT_RAW's
  ``time_usec``, modulo its 71.6-minute wrap) moves on by its own period from one frame to the next. A
  frame more than ``TOLERANCE_S`` from the last one starts a new clock (a reboot, a jump, a link gap: the
  rule follows it); a frame that then fits the *previous* clock again is a return - two senders taking
  turns. Only autopilot times are compared, never the receive time, so a link that delivers late or in
  bursts (or a tlog played faster than real time) is no evidence. ``RETURNS`` returns within ``WINDOW_S``
  mark a spoofer; from then on frames off the vehicle's clock (the one that was there first) are dropped,
  so the twin's stream stays whole - one spoofed ``time_boot_ms`` jump per second no longer makes one
  "autopilot reboot" per second. A spoofer that copies the vehicle's clock to within the tolerance, from
  the router's address, is not seen here: only signing stops it (docs/DEPLOY.md).

``active`` holds while evidence keeps coming (``QUIET_S``); ``events`` counts the episodes, ``frames`` the
frames dropped or seen as the spoofer's. The caller (the daemon's link) says so and suspends evolution.
"""

from __future__ import annotations

from mdk_mav import log

logger = log.get(__name__)

TOLERANCE_S = 3.0  # autopilot time since the stream's last frame: a period, or a short gap, stays within
RETURNS = 2
WINDOW_S = 10.0
QUIET_S = 10.0  # no evidence this long: the episode ends
_WRAP_S = 4294.967296  # SERVO_OUTPUT_RAW.time_usec is uint32 microseconds
_CLOCKED = {"ATTITUDE": "time_boot_ms", "LOCAL_POSITION_NED": "time_boot_ms",
            "GLOBAL_POSITION_INT": "time_boot_ms", "SERVO_OUTPUT_RAW": "time_usec"}


def vehicle_time(msg) -> float | None:
    """The autopilot time of a state message in seconds (None for others, or a time of 0)."""
    field = _CLOCKED.get(msg.get_type())
    if field is None:
        return None
    v = getattr(msg, field, 0) or 0
    return v * (1e-6 if field == "time_usec" else 1e-3) or None


def offset(tv: float, anchor: tuple, wraps: bool) -> float:
    """How far autopilot time ``tv`` is from the last time of the clock ``anchor`` (tv0, receive time,
    first seen)."""
    d = tv - anchor[0]
    if wraps:  # the shortest way round the uint32 microsecond wrap
        d = (d + _WRAP_S / 2) % _WRAP_S - _WRAP_S / 2
    return d


class _Clock:
    """One stream's clocks: the current one and the one before it (for returns). An anchor is (last
    autopilot time, its receive time, when that clock was first seen): the oldest clock is the vehicle's."""

    __slots__ = ("cur", "prev", "trusted")

    def __init__(self):
        self.cur: tuple[float, float, float] | None = None
        self.prev: tuple[float, float, float] | None = None
        self.trusted: tuple[float, float, float] | None = None  # the vehicle's clock while a spoofer is on

    def oldest(self) -> tuple[float, float, float] | None:
        return min((a for a in (self.cur, self.prev) if a is not None), key=lambda a: a[2], default=None)


class SameIdWatch:
    def __init__(self, relock_s: float = 2.0, peer: tuple[str, int] | None = None):
        self.relock_s = float(relock_s)
        self.fixed_peer = peer  # link.peer: never moves
        self.peer = peer  # where the vehicle's frames come from and our output goes (udpin)
        self._peer_seen: float | None = None
        self._clocks: dict[str, _Clock] = {}
        self._returns: list[float] = []
        self._evidence: float | None = None  # the last time evidence came
        self.active = False
        self.reason: str | None = None
        self.events = 0
        self.frames = 0

    def reset(self) -> None:
        """A relock to another vehicle: its own address and clocks."""
        self.peer, self._peer_seen = self.fixed_peer, None
        self._clocks.clear()

    # ------------------------------------------------------------------------------------- evidence
    def _flag(self, now: float, why: str) -> None:
        self._evidence = now
        self.frames += 1
        if not self.active:
            self.active, self.reason = True, why
            self.events += 1
            logger.warning("same_id_source", reason=why, peer=list(self.peer) if self.peer else None)

    def tick(self, now: float) -> bool:
        """End an episode after QUIET_S without evidence; True when it just ended."""
        if self.active and self._evidence is not None and now - self._evidence >= QUIET_S:
            self.active = False
            logger.info("same_id_source_gone", reason=self.reason, frames=self.frames)
            for c in self._clocks.values():
                c.trusted = None
            return True
        return False

    # --------------------------------------------------------------------------------------- frames
    def accept(self, msg, now: float, addr=None) -> bool:
        """One frame of the locked vehicle's ids (``addr``: its UDP address on a udpin link); False =
        drop it (the other source's)."""
        if addr is not None and not self._address_ok(addr, now):
            return False
        tv = vehicle_time(msg)
        if tv is None:
            return True
        return self._clock_ok(msg.get_type(), tv, now)

    def _address_ok(self, addr, now: float) -> bool:
        if self.peer is None:
            self.peer, self._peer_seen = addr, now
            return True
        if addr == self.peer:
            self._peer_seen = now
            return True
        if self.fixed_peer is None and (self._peer_seen is None or now - self._peer_seen >= self.relock_s):
            logger.warning("vehicle_address_changed", previous=list(self.peer), now=list(addr),
                           silent_s=None if self._peer_seen is None else round(now - self._peer_seen, 2))
            self.peer, self._peer_seen = addr, now
            return True
        self._flag(now, f"two addresses ({self.peer[0]}:{self.peer[1]} and {addr[0]}:{addr[1]})")
        return False

    def _clock_ok(self, kind: str, tv: float, now: float) -> bool:
        c = self._clocks.get(kind)
        if c is None:
            c = self._clocks[kind] = _Clock()
        wraps = kind == "SERVO_OUTPUT_RAW"
        if c.trusted is not None:  # a spoofer is active: only the vehicle's clock passes
            if abs(offset(tv, c.trusted, wraps)) <= TOLERANCE_S:
                c.trusted = c.cur = (tv, now, c.trusted[2])
                return True
            if now - c.trusted[1] >= self.relock_s:  # the vehicle's clock went silent: follow this one
                logger.warning("vehicle_clock_changed", stream=kind, silent_s=round(now - c.trusted[1], 2))
                c.trusted = c.cur = (tv, now, now)
                return True
            self._flag(now, "two interleaved clocks")
            return False
        if c.cur is None or abs(offset(tv, c.cur, wraps)) <= TOLERANCE_S:
            c.cur = (tv, now, now if c.cur is None else c.cur[2])
            return True
        if c.prev is not None and abs(offset(tv, c.prev, wraps)) <= TOLERANCE_S:
            # back on the clock before the last jump: two senders take turns
            c.prev, c.cur = c.cur, (tv, now, c.prev[2])
            self._returns = [t for t in self._returns if now - t <= WINDOW_S] + [now]
            if len(self._returns) >= RETURNS:
                for other in self._clocks.values():  # the clock that was there first is the vehicle's
                    other.trusted = other.oldest()
                self._flag(now, "two interleaved clocks")
                return c.cur[2] == c.trusted[2]
            return True
        c.prev, c.cur = c.cur, (tv, now, now)  # a new clock (a reboot, a jump): followed
        return True
