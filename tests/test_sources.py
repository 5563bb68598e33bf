"""tlog reading (vehicle lock, damage accounting) and the live link over real UDP sockets."""

from __future__ import annotations

import socket
import threading
import time

import mavgen
import pytest
from mavgen import free_udp_port

from mdk_mav.errors import InputError, LinkError, MdkError
from mdk_mav.sources.live import LiveSource, parse_url
from mdk_mav.sources.tlog import iter_tlog


def two_vehicles(first_hb_sysid=1, heartbeats=True):
    recs = []
    for k in range(20):
        t = 100.0 + 0.1 * k
        recs.append((t, mavgen.gcs_heartbeat()))
        if heartbeats:
            recs.append((t, mavgen.heartbeat(sysid=first_hb_sysid)))
            recs.append((t, mavgen.heartbeat(mavgen.mav.MAV_TYPE_FIXED_WING, sysid=3 - first_hb_sysid)))
        recs.append((t, mavgen.attitude(1000 + 100 * k, roll=0.1, sysid=2)))
        recs.append((t, mavgen.attitude(1000 + 100 * k, roll=0.2, sysid=1, mavlink1=True)))
    return recs


def test_locks_onto_first_autopilot(tmp_path):
    p = mavgen.write_tlog(tmp_path / "a.tlog", two_vehicles(first_hb_sysid=2))
    st = iter_tlog(p)
    msgs = list(st)
    assert st.sysid == 2 and {m.get_srcSystem() for _, m in msgs} == {2}
    assert [m.roll for _, m in msgs if m.get_type() == "ATTITUDE"] == pytest.approx([0.1] * 20)
    assert st.bytes_bad == 0 and st.damage_warning() is None
    assert (255, 190) in st.sources and st.heartbeats[(255, 190)][0] == mavgen.mav.MAV_TYPE_GCS
    assert msgs[0][0] == pytest.approx(100.0)


def test_configured_sysid_and_mavlink1_frames(tmp_path):
    p = mavgen.write_tlog(tmp_path / "a.tlog", two_vehicles())
    msgs = list(iter_tlog(p, sysid=1))
    att = [m for _, m in msgs if m.get_type() == "ATTITUDE"]
    assert len(att) == 20 and all(m.roll == pytest.approx(0.2) for m in att)
    assert all(m.get_header().mlen > 0 for m in att)


def test_without_heartbeat_falls_back_to_attitude_sender(tmp_path):
    recs = [r for r in two_vehicles(heartbeats=False)]
    recs.sort(key=lambda r: (r[0], -r[1].get_srcSystem()))  # sysid 2 sends ATTITUDE first
    p = mavgen.write_tlog(tmp_path / "a.tlog", recs)
    st = iter_tlog(p)
    msgs = list(st)
    assert st.sysid == 2 and len(msgs) == 20


def test_garbage_bytes_are_counted(tmp_path):
    good = mavgen.tlog_bytes(two_vehicles())
    cut = len(mavgen.tlog_bytes(two_vehicles()[:30]))
    junk = bytes(range(7, 207))  # 200 bytes without a start-of-frame byte (0xFD / 0xFE)
    p = tmp_path / "d.tlog"
    p.write_bytes(good[:cut] + junk + good[cut:])
    st = iter_tlog(p)
    n = len(list(st))
    assert n == len(list(iter_tlog(mavgen.write_tlog(tmp_path / "g.tlog", two_vehicles()))))
    assert st.bytes_bad == 200 and "200 of" in st.damage_warning()


@pytest.mark.parametrize("kind", ["missing", "dir", "empty"])
def test_file_problems(tmp_path, kind):
    p = tmp_path / "x.tlog"
    if kind == "dir":
        p.mkdir()
    elif kind == "empty":
        p.write_bytes(b"")
    words = {"missing": "no such file", "dir": "directory", "empty": "empty"}[kind]
    with pytest.raises(InputError, match=words):
        iter_tlog(p)


def test_not_a_tlog(tmp_path):
    p = tmp_path / "notes.tlog"
    p.write_text("this is a text file, not telemetry\n" * 50)
    st = iter_tlog(p)
    assert list(st) == []
    with pytest.raises(InputError, match="no MAVLink messages"):
        st.require_messages()


# ---- live link -------------------------------------------------------------------------------------

def sender(port, stop, first_sysid=1):
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    k = 0
    while not stop.is_set():
        frames = [mavgen.gcs_heartbeat(), mavgen.heartbeat(sysid=first_sysid),
                  mavgen.attitude(1000 + k, roll=0.1 * first_sysid, sysid=first_sysid),
                  mavgen.heartbeat(sysid=3 - first_sysid),
                  mavgen.attitude(1000 + k, roll=0.1 * (3 - first_sysid), sysid=3 - first_sysid)]
        for m in frames:
            sock.sendto(mavgen.frame_bytes(m), ("127.0.0.1", port))
        k += 20
        time.sleep(0.02)
    sock.close()


@pytest.mark.parametrize("want", [0, 2])
def test_live_udp_locks_one_vehicle(want):
    port = free_udp_port()
    src = LiveSource(f"udpin:127.0.0.1:{port}", sysid=want, heartbeat_timeout_s=5.0)
    stop = threading.Event()
    th = threading.Thread(target=sender, args=(port, stop), daemon=True)
    th.start()
    try:
        got = []
        for t, msg in src.messages(idle_timeout=2.0):
            got.append((t, msg))
            if len(got) >= 20:
                break
    finally:
        stop.set()
        th.join()
        src.close()
    expect = want or 1
    assert src.sysid == expect and src.compid == 1
    assert len(got) == 20 and {m.get_srcSystem() for _, m in got} == {expect}
    att = [m for _, m in got if m.get_type() == "ATTITUDE"]
    assert att and all(m.roll == pytest.approx(0.1 * expect) for m in att)
    assert src.ignored > 0
    assert abs(got[-1][0] - time.time()) < 5
    assert src.conn is not None and hasattr(src.conn, "mav")


def test_live_heartbeat_timeout():
    src = LiveSource(f"udpin:127.0.0.1:{free_udp_port()}", heartbeat_timeout_s=0.3)
    try:
        with pytest.raises(LinkError, match="no heartbeat"):
            src.wait_heartbeat()
    finally:
        src.close()


def test_live_link_errors():
    with pytest.raises(MdkError, match="unsupported connection URL"):
        LiveSource("carrier-pigeon://x")
    with pytest.raises(MdkError, match="bad address"):
        parse_url("udpin:localhost")
    with pytest.raises(MdkError, match="does not exist"):
        LiveSource("/dev/ttyDOESNOTEXIST0,57600")
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    try:
        with pytest.raises(MdkError, match="cannot open"):
            LiveSource(f"udpin:127.0.0.1:{s.getsockname()[1]}")
    finally:
        s.close()
