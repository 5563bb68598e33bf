"""sd_notify over a real unix datagram socket (path and abstract names)."""

from __future__ import annotations

import os
import socket
import uuid

import pytest

from mdk_mav.daemon import sdnotify
from mdk_mav.daemon.sdnotify import Notifier


def _recv_all(sock):
    out = []
    sock.settimeout(0.2)
    while True:
        try:
            out.append(sock.recv(4096).decode())
        except TimeoutError:
            return out


@pytest.fixture
def path_socket(tmp_path):
    p = tmp_path / "notify.sock"
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(p))
    yield str(p), s
    s.close()


def test_address_forms():
    assert sdnotify.socket_address("/run/systemd/notify") == "/run/systemd/notify"
    assert sdnotify.socket_address("@abc") == "\0abc"
    assert sdnotify.socket_address("") is None
    assert sdnotify.socket_address(None) is None


def test_watchdog_interval_is_half_and_respects_pid():
    assert sdnotify.watchdog_interval_s({"WATCHDOG_USEC": "10000000"}) == 5.0
    assert sdnotify.watchdog_interval_s({}) is None
    assert sdnotify.watchdog_interval_s({"WATCHDOG_USEC": "x"}) is None
    assert sdnotify.watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "1"}, pid=2) is None
    assert sdnotify.watchdog_interval_s({"WATCHDOG_USEC": "2000000", "WATCHDOG_PID": "2"}, pid=2) == 1.0


def test_ready_status_watchdog_stopping_on_path_socket(path_socket):
    path, sock = path_socket
    env = {"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "1000000", "WATCHDOG_PID": str(os.getpid())}
    n = Notifier(env)
    assert n.enabled and n.watchdog_s == 0.5
    assert n.ready("link up\nsysid 1")
    assert n.watchdog(now=100.0)
    assert not n.watchdog(now=100.2)  # not due yet
    assert n.watchdog(now=100.6)
    assert n.status("C=0.93")
    assert n.stopping()
    got = _recv_all(sock)
    want = ["READY=1\nSTATUS=link up sysid 1", "WATCHDOG=1", "WATCHDOG=1", "STATUS=C=0.93", "STOPPING=1"]
    assert got == want


def test_abstract_socket():
    name = "mdk-test-" + uuid.uuid4().hex
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind("\0" + name)
    try:
        n = Notifier({"NOTIFY_SOCKET": "@" + name})
        assert n.ready()
        assert _recv_all(s) == ["READY=1"]
    finally:
        s.close()


def test_disabled_and_unreachable_never_raise(tmp_path):
    off = Notifier({})
    assert not off.enabled and not off.ready() and not off.watchdog()
    gone = Notifier({"NOTIFY_SOCKET": str(tmp_path / "nobody-listens.sock")})
    assert not gone.ready()
    assert gone.errors == 1
