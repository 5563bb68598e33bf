"""Which vehicle a stream follows: one rule for the live link, a tlog and its header pre-scan.

A vehicle is a (sysid, compid) pair taken from an autopilot HEARTBEAT (``is_autopilot_heartbeat``); only
that component's frames are the vehicle's, so another component of the same system (or a sender that
spoofs the sysid with another compid) never reaches the twin.

The first autopilot heartbeat gives a *provisional* lock (the live link needs one at once, to ask for the
streams). Heartbeats are cheap to forge, telemetry at 50 Hz is not what a stray or rogue sender usually
does, so the lock follows the telemetry: a candidate (a source with an autopilot heartbeat) whose
telemetry arrives takes the lock while the locked one has sent none for ``relock_s``, which covers a
rogue first heartbeat (nothing ever streams from it) and a vehicle that went silent while another
streams. A given ``sysid`` limits the candidates to that system. ``confirmed`` tells whether the locked
vehicle has streamed yet; a tlog reader buffers until then so nothing of the right vehicle is lost.

Times are whatever clock the caller has (the tlog's, the daemon's monotonic one); only differences count.
"""

from __future__ import annotations

from mdk_mav import log

logger = log.get(__name__)

MAV_AUTOPILOT_INVALID = 8
# MAV_TYPE values that are never "the vehicle": GCS, onboard controller, gimbal, ADSB, camera, servo,
# ODID, battery, log, OSD, IMU, GPS, winch, generic (MAVLink common.xml).
NON_VEHICLE_TYPES = frozenset({6, 18, 26, 27, 30, 31, 34, 35, 36, 37, 38, 39, 40, 41, 42})
TELEMETRY = frozenset({"ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW", "GLOBAL_POSITION_INT"})
TELEMETRY_IDS = frozenset({30, 32, 33, 36})  # the same messages by id, for the header-only pre-scan
MAX_CANDIDATES = 16  # a flood of fake heartbeats from many sysids must not grow the table without end


def is_autopilot(mav_type: int, autopilot: int) -> bool:
    return autopilot != MAV_AUTOPILOT_INVALID and mav_type not in NON_VEHICLE_TYPES


def is_autopilot_heartbeat(msg) -> bool:
    return is_autopilot(msg.type, msg.autopilot)


class VehicleLock:
    def __init__(self, sysid: int = 0, relock_s: float = 2.0, source: str = "", quiet: bool = False):
        self.want = int(sysid)
        self.quiet = quiet  # offline readers: the first lock is a debug line, not one per file read
        self.relock_s = float(relock_s)
        self.source = source  # for the log lines: a url or a file name
        self.locked: tuple[int, int] | None = None
        self.changes = 0  # every lock and re-lock
        self._hb: set[tuple[int, int]] = set()
        self._last_tel: dict[tuple[int, int], float] = {}

    @property
    def sysid(self) -> int:
        return self.locked[0] if self.locked else 0

    @property
    def compid(self) -> int | None:
        return self.locked[1] if self.locked else None

    @property
    def confirmed(self) -> bool:
        return self.locked is not None and self.locked in self._last_tel

    def heartbeat(self, t: float, src: tuple[int, int], autopilot: bool) -> bool:
        """An autopilot heartbeat from ``src``; True when it made the (first, provisional) lock."""
        if not autopilot or (self.want and src[0] != self.want):
            return False
        if src not in self._hb:
            if len(self._hb) >= MAX_CANDIDATES:
                return False
            self._hb.add(src)
        if self.locked is None:
            return self._lock(src, "heartbeat")
        return False

    def telemetry(self, t: float, src: tuple[int, int]) -> bool:
        """A telemetry frame from ``src``; True when it moved the lock there."""
        if src not in self._hb:
            return False
        self._last_tel[src] = t
        if src == self.locked:
            return False
        cur = self._last_tel.get(self.locked)
        if cur is None or t - cur >= self.relock_s:
            return self._lock(src, "telemetry" if cur is None else f"locked vehicle silent {t - cur:.1f} s")
        return False

    def observe(self, t: float, msg) -> bool:
        """Feed one decoded frame; True when the lock changed."""
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            return self.heartbeat(t, src, is_autopilot_heartbeat(msg))
        if kind in TELEMETRY:
            return self.telemetry(t, src)
        return False

    def accepts(self, msg) -> bool:
        return self.locked is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == self.locked

    def force(self, src: tuple[int, int], why: str) -> None:
        """Lock without a heartbeat (a log whose autopilot never sent one): the caller's fallback."""
        self._hb.add(src)
        self._lock(src, why)

    def _lock(self, src: tuple[int, int], why: str) -> bool:
        prev, self.locked = self.locked, src
        self.changes += 1
        if prev is None:
            emit = logger.debug if self.quiet else logger.info
            emit("vehicle_locked", source=self.source, sysid=src[0], compid=src[1], reason=why)
        else:
            logger.warning("vehicle_relocked", source=self.source, sysid=src[0], compid=src[1],
                           previous=list(prev), reason=why)
        return True
