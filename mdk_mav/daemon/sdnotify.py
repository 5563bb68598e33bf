"""systemd notify protocol (sd_notify) over $NOTIFY_SOCKET, without python-systemd.

A unit with Type=notify waits for READY=1; WatchdogSec= makes systemd set WATCHDOG_USEC and kill the
service unless WATCHDOG=1 arrives at least that often (we send at half the period, as sd_watchdog_enabled(3)
recommends). Outside systemd (no $NOTIFY_SOCKET) every call is a no-op, so the daemon need not care.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Mapping


def socket_address(value: str | None) -> str | None:
    """The AF_UNIX address for a $NOTIFY_SOCKET value; '@name' is Linux's abstract namespace ('\\0name')."""
    if not value:
        return None
    if value.startswith("@"):
        return "\0" + value[1:]
    if value.startswith("/"):
        return value
    return None  # vsock and other forms are not used by the systemd versions we target


def watchdog_interval_s(env: Mapping[str, str], pid: int | None = None) -> float | None:
    """Seconds between WATCHDOG=1 pings (half of WATCHDOG_USEC), or None when no watchdog is asked for.

    WATCHDOG_PID, when set, names the process the watchdog is meant for; a child must not ping for it.
    """
    usec = env.get("WATCHDOG_USEC")
    if not usec:
        return None
    wpid = env.get("WATCHDOG_PID")
    if wpid and wpid.strip() != str(os.getpid() if pid is None else pid):
        return None
    try:
        n = int(usec)
    except ValueError:
        return None
    if n <= 0:
        return None
    return n / 2e6


def format_state(**fields: object) -> bytes:
    """'KEY=value' lines; STATUS text is kept to one line (systemctl status shows one)."""
    lines = []
    for k, v in fields.items():
        text = str(v).replace("\n", " ")
        lines.append(f"{k}={text}")
    return "\n".join(lines).encode("utf-8")


class Notifier:
    def __init__(self, env: Mapping[str, str] | None = None):
        env = os.environ if env is None else env
        self.address = socket_address(env.get("NOTIFY_SOCKET"))
        self.watchdog_s = watchdog_interval_s(env) if self.address else None
        self._sock: socket.socket | None = None
        self._last_ping = -float("inf")
        self.errors = 0
        self.sent = 0

    @property
    def enabled(self) -> bool:
        return self.address is not None

    def notify(self, **fields: object) -> bool:
        """Send one datagram; False (and counted) if it could not be sent. Never raises: a missing or
        restarted systemd socket must not take the daemon down."""
        if self.address is None:
            return False
        try:
            if self._sock is None:
                self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.sendto(format_state(**fields), self.address)
            self.sent += 1
            return True
        except OSError:
            self.errors += 1
            return False

    def ready(self, status: str | None = None) -> bool:
        if status is None:
            return self.notify(READY=1)
        return self.notify(READY=1, STATUS=status)

    def status(self, text: str) -> bool:
        return self.notify(STATUS=text)

    def stopping(self, status: str | None = None) -> bool:
        if status is None:
            return self.notify(STOPPING=1)
        return self.notify(STOPPING=1, STATUS=status)

    def watchdog(self, now: float | None = None) -> bool:
        """Ping if half the watchdog period has passed since the last ping (call it from the main loop)."""
        if self.watchdog_s is None:
            return False
        now = time.monotonic() if now is None else now
        if now - self._last_ping < self.watchdog_s:
            return False
        self._last_ping = now
        return self.notify(WATCHDOG=1)

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
