"""Which vehicle a stream follows: one rule for the live link, a tlog and its header pre-scan.

A vehicle is a (sysid, compid) pair taken from an autopilot HEARTBEAT (``is_autopilot_heartbeat``); only
that component's frames are the vehicle's, so another component of the same system (or a sender that
spoofs the sysid with another compid) never reaches the twin.

The first autopilot heartbeat gives a *provisional* lock (the live link needs one at once, to ask for the
streams). Heartbeats are cheap to forge, and so is a trickle of telemetry; a vehicle *streams* the state
messages. So the lock follows the stream:

* a source **streams** while it sends at least ``STREAM_MIN`` ATTITUDE frames in ``WINDOW_S`` (2 Hz; real
  GCS tlogs carry 4 Hz, the daemon asks for 50 Hz; a rogue's 1 Hz trickle does not count);
* the lock is **confirmed** once the locked source has streamed; a tlog reader buffers until then, so
  nothing of the right vehicle is lost;
* a streaming candidate (a source with an autopilot heartbeat) takes the lock from a locked source that has
  never streamed (a rogue first heartbeat, a trickle), or that has sent no telemetry for ``relock_s`` (a
  vehicle that went silent). A confirmed vehicle is never taken over while it sends, and a trickle never
  takes over at all (issue 23: 16 fake identities, or a heartbeat plus a 1 Hz ATTITUDE, held the lock).

Sources are kept in a bounded table (``MAX_SOURCES``); when it is full the weakest entry goes (never the
locked one; first those that do not stream, then those without a heartbeat, oldest first), so a flood of
fake identities cannot crowd out a vehicle that streams.

``sysid`` limits the candidates to one system, ``compid`` (with a sysid) to one component: a hard pin,
nothing else is ever locked.

Times are whatever clock the caller has (the tlog's, the daemon's monotonic one); only differences count.
"""

from __future__ import annotations

from collections import deque

from mdk_mav import log

logger = log.get(__name__)

MAV_AUTOPILOT_INVALID = 8
# MAV_TYPE values that are never "the vehicle": GCS, onboard controller, gimbal, ADSB, camera, servo,
# ODID, battery, log, OSD, IMU, GPS, winch, generic (MAVLink common.xml).
NON_VEHICLE_TYPES = frozenset({6, 18, 26, 27, 30, 31, 34, 35, 36, 37, 38, 39, 40, 41, 42})
TELEMETRY = frozenset({"ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW", "GLOBAL_POSITION_INT"})
TELEMETRY_IDS = frozenset({30, 32, 33, 36})  # the same messages by id, for the header-only pre-scan
MAX_SOURCES = 64  # a flood of identities must not grow the table without end (nor fill it for good)
MAX_CANDIDATES = MAX_SOURCES  # the name before issue 23
WINDOW_S = 5.0
STREAM_MIN = 10  # ATTITUDE frames within WINDOW_S: 2 Hz


def is_autopilot(mav_type: int, autopilot: int) -> bool:
    return autopilot != MAV_AUTOPILOT_INVALID and mav_type not in NON_VEHICLE_TYPES


def is_autopilot_heartbeat(msg) -> bool:
    return is_autopilot(msg.type, msg.autopilot)


class _Source:
    __slots__ = ("hb", "tel", "seen", "att", "streamed")

    def __init__(self, t: float):
        self.hb = False  # an autopilot heartbeat came from it: a candidate
        self.tel: float | None = None  # last telemetry frame
        self.seen = t  # last frame of either kind
        self.att: deque[float] = deque(maxlen=STREAM_MIN)  # the last ATTITUDE times
        self.streamed = False  # it has streamed at some time

    def streams(self, t: float) -> bool:
        return len(self.att) == STREAM_MIN and t - self.att[0] <= WINDOW_S


class VehicleLock:
    def __init__(self, sysid: int = 0, relock_s: float = 2.0, source: str = "", quiet: bool = False,
                 compid: int = 0):
        self.want = int(sysid)
        self.want_comp = int(compid) if sysid else 0  # a component pin needs the system
        self.quiet = quiet  # offline readers: the first lock is a debug line, not one per file read
        self.relock_s = float(relock_s)
        self.source = source  # for the log lines: a url or a file name
        self.locked: tuple[int, int] | None = None
        self.changes = 0  # every lock and re-lock
        self.evicted = 0  # table entries dropped to make room (a flood of identities)
        self._src: dict[tuple[int, int], _Source] = {}

    @property
    def sysid(self) -> int:
        return self.locked[0] if self.locked else 0

    @property
    def compid(self) -> int | None:
        return self.locked[1] if self.locked else None

    @property
    def confirmed(self) -> bool:
        s = self._src.get(self.locked) if self.locked else None
        return s is not None and s.streamed

    def pinned(self, src: tuple[int, int]) -> bool:
        """``src`` may be the vehicle (within link.sysid / the component pin)."""
        return (not self.want or src[0] == self.want) and (not self.want_comp or src[1] == self.want_comp)

    def _entry(self, t: float, src: tuple[int, int]) -> _Source | None:
        s = self._src.get(src)
        if s is None:
            if len(self._src) >= MAX_SOURCES and not self._evict(t):
                return None
            s = self._src[src] = _Source(t)
        s.seen = t
        return s

    def _evict(self, t: float) -> bool:
        """Drop the weakest entry (never the locked one); False when only the locked one is left."""
        def worth(item):
            src, s = item
            return (s.streams(t), s.hb and s.tel is not None, s.hb, s.seen)

        victims = [(src, s) for src, s in self._src.items() if src != self.locked]
        if not victims:
            return False
        del self._src[min(victims, key=worth)[0]]
        self.evicted += 1
        return True

    def heartbeat(self, t: float, src: tuple[int, int], autopilot: bool) -> bool:
        """An autopilot heartbeat from ``src``; True when it made the (first, provisional) lock."""
        if not autopilot or not self.pinned(src):
            return False
        s = self._entry(t, src)
        if s is None:
            return False
        s.hb = True
        if self.locked is None:
            return self._lock(src, "heartbeat")
        return False

    def telemetry(self, t: float, src: tuple[int, int], attitude: bool = False) -> bool:
        """A telemetry frame from ``src`` (``attitude``: an ATTITUDE); True when it moved the lock there."""
        if not self.pinned(src):
            return False
        s = self._entry(t, src)
        if s is None:
            return False
        s.tel = t
        if attitude:
            s.att.append(t)
            if not s.streamed and s.streams(t):
                s.streamed = True
        if src == self.locked or not s.hb or not s.streams(t):
            return False
        cur = self._src.get(self.locked) if self.locked else None
        if cur is None or not cur.streamed:
            return self._lock(src, "streams" if cur is None or cur.tel is None else
                              "streams; the locked source never did (a trickle)")
        if t - cur.tel >= self.relock_s:
            return self._lock(src, f"locked vehicle silent {t - cur.tel:.1f} s")
        return False

    def telemetry_many(self, times: list[float], src: tuple[int, int], attitude: list[bool]) -> None:
        """The locked source's own frames in a row (the tlog fast path): they cannot move the lock."""
        for t, a in zip(times, attitude, strict=True):
            self.telemetry(t, src, a)

    def observe(self, t: float, msg) -> bool:
        """Feed one decoded frame; True when the lock changed."""
        kind = msg.get_type()
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if kind == "HEARTBEAT":
            return self.heartbeat(t, src, is_autopilot_heartbeat(msg))
        if kind in TELEMETRY:
            return self.telemetry(t, src, kind == "ATTITUDE")
        return False

    def accepts(self, msg) -> bool:
        return self.locked is not None and (msg.get_srcSystem(), msg.get_srcComponent()) == self.locked

    def force(self, src: tuple[int, int], why: str) -> None:
        """Lock without a heartbeat (a log whose autopilot never sent one): the caller's fallback."""
        s = self._src.get(src)
        if s is None:
            if len(self._src) >= MAX_SOURCES:
                self._evict(0.0)
            s = self._src[src] = _Source(0.0)
        s.hb = True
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
