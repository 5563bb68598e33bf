"""A live MAVLink link locked onto one vehicle: ``LiveSource(url, sysid=0).messages()``.

URLs are pymavlink connection strings: ``udpin:0.0.0.0:14550``, ``udpout:host:port``, ``tcp:host:port``,
``tcpin:host:port`` or a serial device ``/dev/ttyACM0,115200`` (baud after a comma; 115200 if omitted).
The vehicle is locked with the same rule as a tlog (:func:`mdk_mav.sources.tlog.is_autopilot_heartbeat`):
the given sysid, else the first autopilot heartbeat. Frames from other systems and GCSs are dropped, so
the stream matches :func:`mdk_mav.sources.tlog.iter_tlog` and everything downstream is shared.
Times are the wall clock at receipt (``time.time()``; pass ``clock=time.monotonic`` for monotonic time).
``.conn`` is the pymavlink connection, for sending.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from pathlib import Path

from mdk_mav import log
from mdk_mav.errors import LinkError
from mdk_mav.sources.tlog import is_autopilot_heartbeat

logger = log.get(__name__)

_NET_PREFIXES = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcp:", "tcpin:")


def parse_url(url: str) -> tuple[str, int | None]:
    """``(device, baud)``: baud is None for network links. LinkError for a URL we cannot use."""
    if not isinstance(url, str) or not url.strip():
        raise LinkError("link: empty connection URL")
    url = url.strip()
    if url.startswith(_NET_PREFIXES):
        rest = url.split(":", 1)[1]
        host, sep, port = rest.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise LinkError(f"link: bad address in {url!r} (expected e.g. udpin:0.0.0.0:14550)")
        return url, None
    if url.startswith(("/", "COM", "com")):
        dev, _, baud = url.partition(",")
        if baud and not baud.isdigit():
            raise LinkError(f"link: bad baud rate {baud!r} in {url!r} (expected /dev/ttyX,115200)")
        return dev, int(baud) if baud else 115200
    raise LinkError(f"link: unsupported connection URL {url!r} "
                    "(use udpin:/udpout:/tcp:/tcpin:HOST:PORT or /dev/ttyX,BAUD)")


def open_link(url: str, source_system: int = 255, source_component: int = 191):
    """Open a pymavlink connection, turning the many ways it fails into one LinkError line."""
    from pymavlink import mavutil

    dev, baud = parse_url(url)
    if baud is not None and not Path(dev).exists() and dev.startswith("/"):
        raise LinkError(f"link: serial device {dev} does not exist")
    try:
        if baud is None:
            return mavutil.mavlink_connection(dev, source_system=source_system,
                                              source_component=source_component, retries=1)
        return mavutil.mavlink_connection(dev, baud=baud, source_system=source_system,
                                          source_component=source_component)
    except OSError as e:
        what = "address already in use" if getattr(e, "errno", None) == 98 else (e.strerror or str(e))
        raise LinkError(f"link: cannot open {url}: {what}") from None
    except Exception as e:  # pyserial's SerialException, socket.gaierror, pymavlink's own errors
        raise LinkError(f"link: cannot open {url}: {e}") from None


class LiveSource:
    """One vehicle's messages from a live link."""

    def __init__(self, url: str, sysid: int = 0, heartbeat_timeout_s: float = 30.0,
                 source_system: int = 255, source_component: int = 191,
                 clock: Callable[[], float] = time.time):
        self.url = url
        self.sysid = int(sysid)  # 0 until the autopilot heartbeat is seen
        self.compid: int | None = None
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.clock = clock
        self.bad_frames = 0
        self.ignored = 0  # frames from other systems
        self.vehicle_type: int | None = None
        self.autopilot: int | None = None
        self.conn = open_link(url, source_system, source_component)

    def wait_heartbeat(self, timeout: float | None = None) -> tuple[int, int]:
        """Block until the vehicle's autopilot heartbeat; ``(sysid, compid)``. LinkError on timeout."""
        timeout = self.heartbeat_timeout_s if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                who = f"sysid {self.sysid}" if self.sysid else "any autopilot"
                raise LinkError(f"link: no heartbeat from {who} on {self.url} within {timeout:g} s")
            msg = self._recv_raw(left)
            if msg is None or msg.get_type() != "HEARTBEAT" or not is_autopilot_heartbeat(msg):
                continue
            if self.sysid and msg.get_srcSystem() != self.sysid:
                continue
            self.sysid, self.compid = msg.get_srcSystem(), msg.get_srcComponent()
            self.vehicle_type, self.autopilot = msg.type, msg.autopilot
            logger.info("vehicle_locked", url=self.url, sysid=self.sysid, compid=self.compid,
                        mav_type=msg.type, autopilot=msg.autopilot)
            return self.sysid, self.compid

    def _recv_raw(self, timeout: float):
        try:
            msg = self.conn.recv_match(blocking=True, timeout=max(0.0, timeout))
        except OSError as e:
            raise LinkError(f"link: {self.url}: {e.strerror or e}") from None
        if msg is not None and msg.get_type() == "BAD_DATA":
            self.bad_frames += 1
            return None
        return msg

    def recv(self, timeout: float) -> tuple[float, object] | None:
        """The next message of the locked vehicle, or None when nothing arrives within ``timeout`` s."""
        if not self.sysid or self.compid is None:
            self.wait_heartbeat()
        deadline = time.monotonic() + timeout
        while True:
            msg = self._recv_raw(deadline - time.monotonic())
            if msg is not None:
                if msg.get_srcSystem() == self.sysid:
                    return self.clock(), msg
                self.ignored += 1
            if time.monotonic() >= deadline:
                return None

    def messages(self, idle_timeout: float | None = None) -> Iterator[tuple[float, object]]:
        """``(t, msg)`` forever; with ``idle_timeout`` the iterator ends after that long without a message."""
        while True:
            r = self.recv(1.0 if idle_timeout is None else idle_timeout)
            if r is None:
                if idle_timeout is not None:
                    return
                continue
            yield r

    def close(self) -> None:
        try:
            self.conn.close()
        except Exception:  # closing a dead link must not mask the reason it died
            pass

    def __enter__(self) -> LiveSource:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
