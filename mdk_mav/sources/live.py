"""A live MAVLink link locked onto one vehicle: ``LiveSource(url, sysid=0).messages()``.

URLs are pymavlink connection strings: ``udpin:127.0.0.1:14550``, ``udpout:host:port``, ``tcp:host:port``,
``tcpin:host:port`` or a serial device ``/dev/ttyACM0,115200`` (baud after a comma; 115200 if omitted).
The vehicle is locked with the same rule as a tlog (:mod:`mdk_mav.sources.lock`): one (sysid, compid),
the autopilot component whose heartbeat came and whose telemetry streams, re-locked when it falls silent
while another streams. Every other frame (other systems, GCSs, other components of the vehicle's system)
is dropped, so the stream matches :func:`mdk_mav.sources.tlog.iter_tlog` and everything downstream is
shared. ``lock.changes`` grows at each re-lock (the caller restarts its stream then).

MAVLink 2 signing (``signing_key``): frames that are unsigned, signed with another key or replayed are
dropped and counted (``signature_rejected``; by reason in ``signing``, by claimed ids in ``rejected_ids``),
checked by :mod:`mdk_mav.sources.signing` before any stream timestamp moves; everything sent is signed.

A second source of the locked vehicle's own ids (two addresses, two interleaved clocks) is found by
:mod:`mdk_mav.sources.sameid` (``sameid``): its frames are dropped and counted, ``sameid.active`` tells.

A UDP server link (``udpin:``) answers one peer only: pymavlink's own socket sends every message to every
address that ever sent it a datagram, so a flood from many sockets would be amplified. Here the peer is
the address the locked vehicle's frames first came from, or ``peer`` (link.peer) when given (before the
lock: the last sender, for our heartbeat).

Times are the wall clock at receipt (``time.time()``; pass ``clock=time.monotonic`` for monotonic time).
``.conn`` is the pymavlink connection, for sending.
"""

from __future__ import annotations

import hashlib
import ipaddress
import time
from collections import Counter
from collections.abc import Callable, Iterator
from pathlib import Path

from mdk_mav import log
from mdk_mav.errors import ConfigError, LinkError
from mdk_mav.sources import signing
from mdk_mav.sources.lock import VehicleLock
from mdk_mav.sources.sameid import SameIdWatch

logger = log.get(__name__)

_NET_PREFIXES = ("udpin:", "udpout:", "udp:", "udpbcast:", "tcp:", "tcpin:")


def host_problem(host: str) -> str | None:
    """Why ``host`` cannot be connected to (a typo), or None: an IPv4 address or an RFC 1123 host name.
    Syntax only, no DNS lookup: the daemon may start before the network (a name resolves later)."""
    if host.startswith("[") or ":" in host:
        return "IPv6 addresses are not supported by pymavlink's links (use an IPv4 address or a name)"
    if all(c.isdigit() or c == "." for c in host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            return "not an IPv4 address"
        return None
    if len(host) > 253:
        return "a host name of more than 253 characters"
    for label in host.rstrip(".").split("."):
        if not label or len(label) > 63 or label[0] == "-" or label[-1] == "-" \
                or not all(c.isascii() and (c.isalnum() or c == "-") for c in label):
            return "not a valid host name"
    return None


def parse_url(url: str) -> tuple[str, int | None]:
    """``(device, baud)``: baud is None for network links. LinkError for a URL we cannot use, checked so
    that nothing fails later on it (a bad host name made pymavlink raise UnicodeError at the first send)."""
    if not isinstance(url, str) or not url.strip():
        raise LinkError("link: empty connection URL")
    url = url.strip()
    if url.startswith(_NET_PREFIXES):
        rest = url.split(":", 1)[1]
        host, sep, port = rest.rpartition(":")
        # a port of thousands of digits would make int() itself fail (Python's 4300-digit limit)
        if not sep or not host or not port.isdigit() or len(port) > 5 or not 0 < int(port) < 65536:
            raise LinkError(f"link: bad address in {url!r} (expected e.g. udpin:127.0.0.1:14550)")
        why = host_problem(host)
        if why:
            raise LinkError(f"link: bad host {host!r} in {url!r}: {why}")
        return url, None
    if url.startswith(("/", "COM", "com")):
        dev, _, baud = url.partition(",")
        if baud and (not baud.isdigit() or len(baud) > 8 or int(baud) == 0):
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


def read_signing_key(path: str | Path) -> bytes:
    """The 32-byte MAVLink 2 signing key in ``path``: 64 hex digits, else a passphrase whose SHA-256 is the
    key (what MAVProxy's ``signing setup PASSPHRASE`` and Mission Planner derive). ConfigError otherwise."""
    p = Path(path).expanduser()
    try:
        if not p.is_file():
            raise ConfigError(f"config: link.signing_key_file: {p} is not a file")
        raw = p.read_bytes()[:4096]
    except OSError as e:
        raise ConfigError(f"config: link.signing_key_file: cannot read {p}: {e.strerror or e}") from None
    text = raw.strip()
    if not text:
        raise ConfigError(f"config: link.signing_key_file: {p} is empty")
    try:
        s = text.decode("ascii")
        if len(s) == 64:
            return bytes.fromhex(s)
    except (UnicodeDecodeError, ValueError):
        pass
    return hashlib.sha256(text).digest()


def parse_peer(text: str) -> tuple[str, int]:
    """``link.peer`` "IPv4:PORT" -> the (address, port) a UDP datagram from it carries."""
    host, sep, port = text.strip().rpartition(":")
    try:
        ipaddress.IPv4Address(host)
        ok = sep and port.isdigit() and len(port) <= 5 and 0 < int(port) < 65536
    except ValueError:
        ok = False
    if not ok:
        raise LinkError(f"link: bad peer {text!r} (expected the vehicle's or router's IPv4:PORT, e.g. "
                        "127.0.0.1:14555)")
    return host, int(port)


def frame_ids(data) -> tuple[int, int] | None:
    """(sysid, compid) from the header of a raw MAVLink frame (a BAD_DATA's bytes), None if too short."""
    try:
        b = bytes(data)
    except TypeError:
        return None
    if len(b) >= 7 and b[0] == 0xFD:
        return b[5], b[6]
    if len(b) >= 5 and b[0] == 0xFE:
        return b[3], b[4]
    return None


def _pin_udp_peer(conn) -> None:
    """Make a udpin connection receive from anyone but send to one peer (module docstring).

    Each decoded frame's datagram address is kept in ``conn._mdk_from``; ``conn._mdk_peer`` (set by
    LiveSource when the locked vehicle's frame arrives) is where everything goes."""
    conn._mdk_from = None
    conn._mdk_peer = None

    def recv_msg():
        conn.pre_message()
        # Finish the frames of the last datagram before reading the next, so each frame's address is
        # that of the datagram it came in.
        m = conn.mav.parse_char(b"") if conn.mav.buf_len() else None
        if m is None:
            try:
                data, addr = conn.port.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return None
            except ConnectionRefusedError:
                return None
            conn._mdk_from = addr
            m = conn.mav.parse_char(data)
        if m is not None:
            conn.post_message(m)
        return m

    def write(buf) -> None:
        peer = conn._mdk_peer or conn._mdk_from
        if peer is None:
            return
        try:
            conn.port.sendto(buf, peer)
        except OSError:  # a peer that went away; the next frame may bring a new address
            pass

    conn.recv_msg = recv_msg
    conn.write = write


class LiveSource:
    """One vehicle's messages from a live link."""

    def __init__(self, url: str, sysid: int = 0, heartbeat_timeout_s: float = 30.0,
                 source_system: int = 255, source_component: int = 191,
                 clock: Callable[[], float] = time.time, relock_s: float = 2.0,
                 signing_key: bytes | None = None, signing_link_id: int | None = None, compid: int = 0,
                 peer: str = ""):
        self.url = url
        self.lock = VehicleLock(sysid, relock_s, source=url, compid=compid)
        self.sameid = SameIdWatch(relock_s, parse_peer(peer) if peer else None)
        self.same_id_dropped = 0  # frames of the vehicle's ids from the other source
        self.heartbeat_timeout_s = float(heartbeat_timeout_s)
        self.clock = clock
        self.bad_frames = 0
        self.ignored = 0  # frames of other systems and components
        self.signature_rejected = 0
        self.vehicle_type: int | None = None
        self.autopilot: int | None = None
        self.conn = open_link(url, source_system, source_component)
        self._udp_server = bool(getattr(self.conn, "udp_server", False)) and hasattr(self.conn, "port")
        if self._udp_server:
            _pin_udp_peer(self.conn)
            self.conn._mdk_peer = self.sameid.fixed_peer
        self.signing = None  # SigningCounters with a key
        self.rejected_ids: Counter = Counter()  # (sysid, compid) the refused signed/unsigned frames claim
        if signing_key is not None:
            # Unsigned frames are refused; the signature is checked before any stream timestamp moves
            # (sources/signing.py: pymavlink's own check let one forged frame black out the vehicle).
            self.conn.setup_signing(signing_key, sign_outgoing=True,
                                    allow_unsigned_callback=lambda _mav, _msgid: False,
                                    link_id=signing_link_id)
            self.signing = signing.install(self.conn.mav)

    @property
    def sysid(self) -> int:
        return self.lock.sysid or self.lock.want

    @property
    def compid(self) -> int | None:
        return self.lock.compid

    @property
    def peer(self):
        """The UDP address we answer (udpin only), else None."""
        return getattr(self.conn, "_mdk_peer", None)

    def wait_heartbeat(self, timeout: float | None = None) -> tuple[int, int]:
        """Block until an autopilot heartbeat gives a lock; ``(sysid, compid)``. LinkError on timeout."""
        timeout = self.heartbeat_timeout_s if timeout is None else timeout
        deadline = time.monotonic() + timeout
        while self.lock.locked is None:
            left = deadline - time.monotonic()
            if left <= 0:
                who = f"sysid {self.lock.want}" if self.lock.want else "any autopilot"
                raise LinkError(f"link: no heartbeat from {who} on {self.url} within {timeout:g} s")
            msg = self._recv_raw(left)
            if msg is not None:
                self._observe(msg)
        return self.lock.locked

    def _observe(self, msg) -> bool:
        """Feed the lock; True when ``msg`` is the locked vehicle's (from its address, on its clock)."""
        now = time.monotonic()
        fixed = self.sameid.fixed_peer
        if fixed is not None and self._udp_server and self.conn._mdk_from != fixed:
            self.ignored += 1  # link.peer: nothing from anywhere else counts, not even for the lock
            return False
        if self.lock.observe(now, msg):
            self.sameid.reset()  # another vehicle: its own address and clocks
        if not self.lock.accepts(msg):
            self.ignored += 1
            return False
        if not self.sameid.accept(msg, now, self.conn._mdk_from if self._udp_server else None):
            self.same_id_dropped += 1
            return False
        if self._udp_server:
            # our output goes to the vehicle's (first, or link.peer) address only, never to a spoofer's
            self.conn._mdk_peer = self.sameid.peer
        if msg.get_type() == "HEARTBEAT":
            self.vehicle_type, self.autopilot = msg.type, msg.autopilot
        return True

    def _recv_raw(self, timeout: float):
        try:
            msg = self.conn.recv_match(blocking=True, timeout=max(0.0, timeout))
        except OSError as e:
            raise LinkError(f"link: {self.url}: {e.strerror or e}") from None
        if msg is not None and msg.get_type() == "BAD_DATA":
            if "signature" in str(getattr(msg, "reason", "")):
                self.signature_rejected += 1
                ids = frame_ids(getattr(msg, "data", b""))
                if ids is not None and (ids in self.rejected_ids or len(self.rejected_ids) < 64):
                    self.rejected_ids[ids] += 1
            else:
                self.bad_frames += 1
            return None
        return msg

    def recv(self, timeout: float) -> tuple[float, object] | None:
        """The next message of the locked vehicle, or None when nothing arrives within ``timeout`` s."""
        if self.lock.locked is None:
            self.wait_heartbeat()
        deadline = time.monotonic() + timeout
        self.sameid.tick(time.monotonic())
        while True:
            msg = self._recv_raw(deadline - time.monotonic())
            if msg is not None and self._observe(msg):
                return self.clock(), msg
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
