"""Issue 23 cases 1-3 on 127.0.0.1: the link against one forged signed frame, a same-id spoofer and lock
capture. Real MAVLink frames (pymavlink), real UDP sockets; the daemon and the vehicle run as threads of the
test process (daemonkit.LiveDaemon, VehicleThread) to keep each test to a few seconds."""

from __future__ import annotations

import hashlib
import socket
import threading
import time

import mavgen
import pytest
from daemonkit import Gcs, LiveDaemon, VehicleThread, write_cfg
from mavgen import free_udp_port
from pymavlink import mavutil

from mdk_mav.sources.live import LiveSource, read_signing_key

WARNING = mavutil.mavlink.MAV_SEVERITY_WARNING


def _keyfile(tmp_path, secret: str = "fleet secret"):
    p = tmp_path / f"key-{hashlib.sha1(secret.encode()).hexdigest()[:6]}"
    p.write_text(secret + "\n")
    return p


def forged_heartbeats(sysid: int = 1, compid: int = 1, key: bytes = b"\x01" * 32) -> list[bytes]:
    """The probe's frame: a HEARTBEAT as the vehicle, signed with a wrong key and timestamp 2^48 - 2, once
    on each of the 256 link ids (so the vehicle's link id need not be known)."""
    mav = mavutil.mavlink.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    mav.signing.secret_key = key
    mav.signing.sign_outgoing = True
    out = []
    for link_id in range(256):
        mav.signing.link_id = link_id
        mav.signing.timestamp = 2**48 - 2
        out.append(bytes(mav.heartbeat_encode(2, 3, 0, 0, 4).pack(mav)))
    return out


def _spray(port: int, frames: list[bytes], chunk: int = 16) -> None:
    """Send in small bursts (a receiver's socket buffer holds ~150 small datagrams)."""
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for i in range(0, len(frames), chunk):
            for b in frames[i:i + chunk]:
                s.sendto(b, ("127.0.0.1", port))
            time.sleep(0.02)
    finally:
        s.close()


# ------------------------------------------------------------------ 1. signing


def test_one_forged_frame_on_every_link_id_does_not_black_out_the_vehicle(tmp_path):
    """Before (pymavlink's check_signature stores the timestamp first): 0 of the vehicle's next 50 frames
    got through, all refused as 'old timestamp'."""
    key = read_signing_key(_keyfile(tmp_path))
    port = free_udp_port()
    src = LiveSource(f"udpin:127.0.0.1:{port}", heartbeat_timeout_s=3, sysid=1, signing_key=key)
    good = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    good.setup_signing(key, sign_outgoing=True)
    got = []
    stop = threading.Event()

    def receive():
        while not stop.is_set():
            r = src.recv(0.05)
            if r is not None and r[1].get_type() == "ATTITUDE":
                got.append(r[1])

    mav = mavutil.mavlink
    try:
        good.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
        assert src.wait_heartbeat(2) == (1, 1)
        th = threading.Thread(target=receive, daemon=True)
        th.start()
        _spray(port, forged_heartbeats())
        time.sleep(0.2)
        for k in range(50):
            good.mav.attitude_send(1000 + 20 * k, 0.1, 0, 0, 0, 0, 0)
            time.sleep(0.002)
        time.sleep(0.3)
        stop.set()
        th.join(2)
    finally:
        src.close()
        good.close()
    assert len(got) == 50, f"{len(got)} of the vehicle's 50 frames after the forged one got through"
    assert src.signature_rejected == 256 and src.signing.reasons["bad_signature"] == 256
    assert src.rejected_ids[(1, 1)] == 256


def test_signed_daemon_keeps_the_vehicle_through_forged_frames_and_warns(tmp_path, synth):
    """Before: the twin stopped at the forged frame (the stream's timestamp set to 2^48 - 2); the GCS heard
    only "telemetry stale, twin paused" (INFO)."""
    tlog, ckpt = synth
    keyfile = _keyfile(tmp_path)
    dport, gport = free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", link={"signing_key_file": str(keyfile)},
                    gcs={"extra_output": f"udpout:127.0.0.1:{gport}"})
    g = Gcs(gport)
    sent = [0]
    attack = []

    def after_frame(msg, _buf):
        sent[0] += 1
        if sent[0] == 150:  # ~0.75 s of telemetry in: the twin is stepping
            th = threading.Thread(target=_spray, args=(dport, forged_heartbeats()), daemon=True)
            th.start()
            attack.append(th)

    try:
        with LiveDaemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt) as d:
            v = VehicleThread(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 4, "--end-at", 12,
                              "--signing-key", keyfile, "--start-delay", 0.2, on_frame=after_frame)
            v.wait_event("done", timeout=30)
            time.sleep(0.5)
            assert d.stop() == 0
            v.stop()
        st = d.stats()
    finally:
        g.close()
    assert attack, "the attack did not run"
    assert st["signature_rejected"] >= 32, st  # of 256 (a busy receiver's socket buffer drops some)
    assert st["steps"] > 450, st  # ~12 s at the 50 Hz grid; before: the steps stopped ~1 s in
    warn = [t for _, sev, t in g.texts() if sev == WARNING and "signature rejected" in t]
    assert warn, g.texts()
    assert any(e.get("event") == "signature_rejected" for e in d.events)


def test_a_vehicle_with_the_wrong_key_is_named_even_after_a_reopen(tmp_path, synth):
    """Before: the journal said only no_heartbeat, and the stats line signature_rejected 0 (read after the
    link was reopened); the GCS heard nothing about signing."""
    tlog, ckpt = synth
    dport, gport = free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state",
                    link={"signing_key_file": str(_keyfile(tmp_path)), "heartbeat_timeout_s": 1.0,
                          "retry_backoff_s": [0.2, 0.2]},
                    gcs={"extra_output": f"udpout:127.0.0.1:{gport}"})
    g = Gcs(gport)
    try:
        with LiveDaemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt) as d:
            v = VehicleThread(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 2, "--end-at", 6,
                              "--signing-key", _keyfile(tmp_path, "an old key"))
            # a wait that saw the vehicle's refused frames, then the reopen
            d.wait_event("no_heartbeat", timeout=20, where=lambda e: e.get("signature_rejected", 0) > 0)
            d.wait_event("link_connecting", timeout=10,
                         where=lambda _e: sum(x.get("event") == "link_connecting" for x in d.events) >= 2)
            time.sleep(0.5)
            assert d.stop() == 0
            v.stop()
        st = d.stats()
    finally:
        g.close()
    nohb = [e for e in d.events if e.get("event") == "no_heartbeat"]
    assert st["signature_rejected"] > 0, st  # read after the reopen: before, 0
    assert nohb[0].get("signature_rejected", 0) > 0 and "signing" in nohb[0].get("reason", ""), nohb[0]
    assert st["signature_rejected"] >= nohb[0]["signature_rejected"], st
    assert st["steps"] == 0
    texts = g.texts()
    named = [t for _, sev, t in texts if sev == WARNING and t.startswith("MDK: signature rejected: vehicle")]
    assert named, texts


# ------------------------------------------------------------------ 3. the lock


class Sender(threading.Thread):
    """A rogue on its own socket: ``frames()`` -> [(delay_s, bytes)] sent in a loop until stopped."""

    def __init__(self, port: int, frames):
        super().__init__(daemon=True)
        self.port, self.frames, self.sent = port, frames, 0
        self.halt = threading.Event()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def run(self):
        k = 0
        while not self.halt.is_set():
            for delay, b in self.frames(k):
                self.sock.sendto(b, ("127.0.0.1", self.port))
                self.sent += 1
                if delay:
                    time.sleep(delay)
            k += 1

    def stop(self):
        self.halt.set()
        self.join(5)
        self.sock.close()


def _follow(src: LiveSource, seconds: float) -> list:
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        r = src.recv(0.05)
        if r is not None:
            out.append(r[1])
    return out


@pytest.mark.parametrize("sysid", [0, 1])
def test_a_flood_of_identities_cannot_keep_the_lock_from_the_vehicle(synth, sysid):
    """100 fake autopilot identities (other systems, or other components of system 1 with link.sysid 1)
    heartbeat from 2 s before the vehicle and all flight. Before: they filled MAX_CANDIDATES = 16 and the
    vehicle was never a candidate - 0 frames all flight."""
    tlog, _ = synth
    port = free_udp_port()
    ids = [(1, c) for c in range(2, 102)] if sysid else [(s, 1) for s in range(100, 200)]
    flood = Sender(port, lambda k: [(0.003 if i % 10 == 9 else 0, mavgen.frame_bytes(
        mavgen.heartbeat(sysid=s, compid=c))) for i, (s, c) in enumerate(ids)])
    src = LiveSource(f"udpin:127.0.0.1:{port}", sysid=sysid, heartbeat_timeout_s=5)
    v = None
    try:
        flood.start()
        time.sleep(0.3)
        src.wait_heartbeat(3)  # provisional: one of the flood
        _follow(src, 1.7)
        v = VehicleThread(tlog, f"udpout:127.0.0.1:{port}", "--speed", 2, "--end-at", 6)
        got = _follow(src, 3.5)
    finally:
        flood.stop()
        if v is not None:
            v.stop()
        src.close()
    assert flood.sent > 1000
    assert src.lock.locked == (1, 1), src.lock.locked
    att = [m for m in got if m.get_type() == "ATTITUDE"]
    # 6 s of a 50 Hz stream (300 frames), less the first 10 that prove it and what a loaded machine's
    # socket buffer drops under the flood
    assert len(att) > 100, len(att)
    assert src.lock.evicted > 0


def test_a_trickle_neither_holds_nor_takes_the_lock(tmp_path, synth):
    """A rogue (77/1) sends a heartbeat and a 1 Hz ATTITUDE before the vehicle streams and all flight; the
    vehicle drops out for 3 s in the middle. Before: the rogue kept the lock all flight (0 steps), and
    after a dropout it took the lock for as long as it trickled."""
    tlog, ckpt = synth
    dport, gport = free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", log={"stats_every_s": 0.5},
                    link={"stale_s": 1.0}, gcs={"extra_output": f"udpout:127.0.0.1:{gport}"})
    g = Gcs(gport)

    def trickle(k):
        return [(0, mavgen.frame_bytes(mavgen.heartbeat(sysid=77))),
                (1.0, mavgen.frame_bytes(mavgen.attitude(5000 + 1000 * k, roll=0.5, sysid=77)))]

    rogue = Sender(dport, trickle)
    try:
        with LiveDaemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt) as d:
            d.wait_event("link_connecting", timeout=10)
            rogue.start()
            up = d.wait_event("link_up", timeout=10)
            assert up["sysid"] == 77  # the provisional lock
            time.sleep(1.5)  # two trickled ATTITUDEs: before, the rogue's lock was "confirmed" here
            v = VehicleThread(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 4, "--end-at", 14,
                              "--pause-at", 6, "--pause-for", 3)
            v.wait_event("done", timeout=30)
            time.sleep(0.5)
            assert d.stop() == 0
            v.stop()
    finally:
        rogue.stop()
        g.close()
    relocks = [e for e in d.events if e.get("event") == "vehicle_relocked"]
    assert [(e["sysid"], e["compid"]) for e in relocks] == [(1, 1)], relocks
    st = d.stats()
    assert st["steps"] > 400 and st["stale_events"] >= 1, st  # 11 s of the 50 Hz grid; the dropout seen
    resumed = v.wait_event("resumed", timeout=1)["wall"]
    after = [m for t, m in g.named() if t > resumed + 1.0]
    assert after and all(m.get_srcSystem() == 1 for m in after)


def test_link_sysid_and_vehicle_compid_are_a_hard_pin():
    from mdk_mav.sources.lock import VehicleLock

    class M:
        def __init__(self, kind, s, c):
            self.kind, self.s, self.c, self.autopilot, self.type = kind, s, c, 3, 2

        def get_type(self):
            return self.kind

        def get_srcSystem(self):
            return self.s

        def get_srcComponent(self):
            return self.c

    lk = VehicleLock(sysid=1, compid=1)
    for c in (2, 3, 4):  # other components of system 1, streaming at 50 Hz, heartbeats first
        lk.observe(0.0, M("HEARTBEAT", 1, c))
        for k in range(100):
            lk.observe(0.02 * k, M("ATTITUDE", 1, c))
    assert lk.locked is None
    lk.observe(2.0, M("HEARTBEAT", 1, 1))
    assert lk.locked == (1, 1)
    for k in range(200):  # a streaming impostor of another component never takes over, silent or not
        lk.observe(10.0 + 0.02 * k, M("ATTITUDE", 1, 2))
    assert lk.locked == (1, 1) and lk.changes == 1
    from mdk_mav import config
    from mdk_mav.errors import ConfigError

    with pytest.raises(ConfigError, match="vehicle_compid"):
        config.from_dict({"link": {"vehicle_compid": 1}})
