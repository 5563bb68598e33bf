"""Issue 14: the daemon against a hostile or broken link, on 127.0.0.1 with real sockets and processes.

Each test plays one attack or fault (bounded in datagrams and seconds) and checks what now holds."""

from __future__ import annotations

import hashlib
import socket
import threading
import time

import mavgen
import pytest
from daemonkit import Gcs, daemon, vehicle, write_cfg
from mavgen import free_udp_port
from pymavlink import mavutil

from mdk_mav.sources.live import LiveSource, read_signing_key
from mdk_mav.sources.tlog import iter_tlog, prescan


def _send(sock: socket.socket, port: int, msgs) -> None:
    for m in msgs:
        sock.sendto(mavgen.frame_bytes(m), ("127.0.0.1", port))


def _stats(d) -> dict:
    return [e for e in d.events() if e.get("event") == "stats"][-1]


# ------------------------------------------------------------------ 1. component ids and signing


def test_other_component_of_the_vehicles_system_never_reaches_the_twin():
    port = free_udp_port()
    src = LiveSource(f"udpin:127.0.0.1:{port}", heartbeat_timeout_s=3)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    spoof = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        _send(tx, port, [mavgen.heartbeat()])
        assert src.wait_heartbeat(2) == (1, 1)
        for k in range(40):
            _send(tx, port, [mavgen.attitude(1000 + 20 * k, roll=0.1)])
            _send(spoof, port, [mavgen.attitude(1000 + 20 * k, roll=1.5, compid=42)])
        got = []
        while (r := src.recv(0.3)) is not None:
            got.append(r[1])
        assert len(got) == 40 and all(m.roll == pytest.approx(0.1) for m in got)
        assert src.ignored == 40
    finally:
        src.close()
        tx.close()
        spoof.close()


def _spoofed_flight(tmp_path, synth, n_spoof: int, spoof_compid: int, link: dict | None = None,
                    vehicle_args: tuple = ()):
    """A nominal flight streamed to the daemon while a second socket sends ``n_spoof`` ATTITUDE frames with
    a wild 10 rad roll and a clock 100 s ahead under the vehicle's sysid (component ``spoof_compid``).
    Returns (stats line, the vehicle's done event, the GCS listener's NAMED_VALUE_FLOATs)."""
    tlog, ckpt = synth
    dport, gport = free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", link=link or {},
                    gcs={"extra_output": f"udpout:127.0.0.1:{gport}"}, log={"stats_every_s": 0.5})
    g = Gcs(gport)  # an unsigned listener still decodes signed frames (it cannot check them)
    d = daemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt)
    v = None
    spoof = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        d.wait_event("link_connecting", timeout=30)
        v = vehicle(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 4, "--start-delay", 0.3, *vehicle_args)
        d.wait_event("link_up", timeout=15)
        for k in range(n_spoof):
            _send(spoof, dport, [mavgen.attitude(200_000 + 20 * k, roll=10.0, compid=spoof_compid)])
            time.sleep(0.005)
        done = v.wait_event("done", which="out", timeout=30)
        time.sleep(0.6)
        assert d.stop() == 0
        named = g.named()
    finally:
        spoof.close()
        d.kill()
        if v is not None:
            v.kill()
        g.close()
    return _stats(d), done, named


def test_spoofed_component_in_a_flight_is_dropped_and_counted(tmp_path, synth):
    st, _, _ = _spoofed_flight(tmp_path, synth, 600, spoof_compid=42)  # 600 frames in ~3 s
    assert st["ignored"] >= 300 and st["steps"] > 300, st  # (the socket buffer may drop some)
    # not one spoofed 10 rad roll (implausible) or clock 100 s ahead (a new segment) reached the assembler
    # the spoofer moved nothing: no sample rejected, no message out of order, no clock reset (a segment
    # split from a datagram the socket dropped on a loaded machine is not its doing)
    assert st["rejected"] == 0 and st["out_of_order_msgs"] == 0 and st.get("reboots", 0) == 0, st


def _key(tmp_path, name: str, secret: str) -> tuple:
    p = tmp_path / name
    p.write_text(secret + "\n")
    return p, read_signing_key(p)


def test_signing_key_file_formats(tmp_path):
    _, k = _key(tmp_path, "pass", "correct horse")
    assert k == hashlib.sha256(b"correct horse").digest()
    _, k = _key(tmp_path, "hex", "ab" * 32)
    assert k == bytes.fromhex("ab" * 32)
    from mdk_mav.errors import ConfigError

    with pytest.raises(ConfigError, match="signing_key_file"):
        read_signing_key(tmp_path / "nope")
    (tmp_path / "empty").write_text("\n")
    with pytest.raises(ConfigError, match="empty"):
        read_signing_key(tmp_path / "empty")


def test_signing_drops_unsigned_and_wrongly_signed_and_signs_what_it_sends(tmp_path):
    _, key = _key(tmp_path, "k", "fleet secret")
    port = free_udp_port()
    src = LiveSource(f"udpin:127.0.0.1:{port}", heartbeat_timeout_s=3, source_system=1, signing_key=key)
    good = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    good.setup_signing(key, sign_outgoing=True)
    bad = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    bad.setup_signing(hashlib.sha256(b"guess").digest(), sign_outgoing=True)
    plain = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1)
    try:
        mav = mavutil.mavlink
        for c in (plain, bad, good):
            c.mav.heartbeat_send(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 4)
        assert src.wait_heartbeat(2) == (1, 1)
        for k in range(10):
            for c, roll in ((plain, 1.0), (bad, 2.0), (good, 0.1)):
                c.mav.attitude_send(1000 + k, roll, 0, 0, 0, 0, 0)
        got = []
        while (r := src.recv(0.3)) is not None:
            got.append(r[1])
        assert [m.get_type() for m in got] == ["ATTITUDE"] * 10
        assert all(m.roll == pytest.approx(0.1) for m in got)
        assert src.signature_rejected >= 20  # the 2 x 10 attitudes (+ the 2 heartbeats)
        src.conn.mav.heartbeat_send(mav.MAV_TYPE_ONBOARD_CONTROLLER, mav.MAV_AUTOPILOT_INVALID, 0, 0, 4)
        m = good.recv_match(type="HEARTBEAT", blocking=True, timeout=2)
        assert m is not None and m.get_signed()
    finally:
        for c in (src, good, bad, plain):
            c.close()


def test_signed_daemon_ignores_an_unsigned_spoofer(tmp_path, synth):
    keyfile, _ = _key(tmp_path, "k", "fleet secret")
    # the right ids, no signature
    st, done, named = _spoofed_flight(tmp_path, synth, 300, spoof_compid=1,
                                      link={"signing_key_file": str(keyfile)},
                                      vehicle_args=("--signing-key", keyfile))
    assert st["signature_rejected"] >= 100 and st["steps"] > 300, st  # (the socket buffer may drop some)
    # the spoofer moved nothing: no sample rejected, no message out of order, no clock reset (a segment
    # split from a datagram the socket dropped on a loaded machine is not its doing)
    assert st["rejected"] == 0 and st["out_of_order_msgs"] == 0 and st.get("reboots", 0) == 0, st
    assert done["signed_in"] > 5  # our heartbeats and stream requests reached the vehicle signed
    assert len(named) > 10  # the GCS output, signed, still decodes at a GCS that does not check


# ------------------------------------------------------------------ 2. the vehicle lock


def _rogue_heartbeats(n: int = 3, sysid: int = 77) -> list:
    return [mavgen.heartbeat(sysid=sysid) for _ in range(n)]


def test_rogue_first_heartbeat_does_not_hold_the_lock_live(tmp_path, synth):
    tlog, ckpt = synth
    dport, gport = free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", log={"stats_every_s": 0.5},
                    gcs={"extra_output": f"udpout:127.0.0.1:{gport}"})
    g = Gcs(gport)
    d = daemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt)
    v = None
    rogue = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        d.wait_event("link_connecting", timeout=30)
        _send(rogue, dport, _rogue_heartbeats())
        up = d.wait_event("link_up", timeout=15)
        assert up["sysid"] == 77  # the provisional lock ...
        v = vehicle(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 4)
        e = d.wait_event("vehicle_relocked", timeout=15)  # ... moves to the system that streams
        assert (e["sysid"], e["compid"]) == (1, 1)
        v.wait_event("done", which="out", timeout=30)
        time.sleep(0.6)
        assert d.stop() == 0
    finally:
        rogue.close()
        d.kill()
        if v is not None:
            v.kill()
        g.close()
    st = _stats(d)
    assert st["steps"] > 300 and st["relocks"] == 1, st
    cmds = [c for c in v.events("out") if c["event"] == "command"]
    assert {c["param1"] for c in cmds} >= {30.0, 32.0, 36.0}  # the streams were asked of vehicle 1
    cred = g.named()
    assert len(cred) > 10 and cred[-1][1].get_srcSystem() == 1


def test_rogue_first_heartbeat_offline_export_state(tmp_path, mdk_mav_exe):
    import subprocess

    recs = [(1_699_999_999.0 + 0.1 * i, m) for i, m in enumerate(_rogue_heartbeats())]
    p = mavgen.write_tlog(tmp_path / "f.tlog", recs + mavgen.flight_records(duration_s=10))
    st = iter_tlog(p)
    msgs = list(st)
    assert (st.sysid, st.compid) == (1, 1) and sum(m.get_type() == "ATTITUDE" for _, m in msgs) == 500
    assert prescan(p)[0] == 1
    out = tmp_path / "s.csv"
    r = subprocess.run([str(mdk_mav_exe), "export-state", str(p), "-o", str(out), "--no-progress"],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert len(out.read_text().splitlines()) > 400


def test_relock_when_the_locked_vehicle_falls_silent_and_another_streams():
    from mdk_mav.sources.lock import VehicleLock

    class M:
        def __init__(self, kind, s, c=1, autopilot=3, type=2):
            self.kind, self.s, self.c, self.autopilot, self.type = kind, s, c, autopilot, type

        def get_type(self):
            return self.kind

        def get_srcSystem(self):
            return self.s

        def get_srcComponent(self):
            return self.c

    lk = VehicleLock(relock_s=2.0)
    lk.observe(0.0, M("HEARTBEAT", 1))
    lk.observe(0.0, M("HEARTBEAT", 2))
    for k in range(10):  # a stream (issue 23: 2 Hz of ATTITUDE at least; a trickle never confirms)
        lk.observe(0.1 * k, M("ATTITUDE", 1))
    assert lk.locked == (1, 1) and lk.confirmed
    for k in range(10):
        lk.observe(1.0 + 0.01 * k, M("ATTITUDE", 2))  # both stream: the lock stays
        lk.observe(1.0 + 0.01 * k, M("ATTITUDE", 1, c=42))  # no heartbeat from (1, 42): never a candidate
    assert lk.locked == (1, 1)
    lk.observe(3.0, M("ATTITUDE", 2))  # 1 silent for 2.1 s
    assert lk.locked == (2, 1) and lk.changes == 2
    fixed = VehicleLock(sysid=1)
    fixed.observe(0.0, M("HEARTBEAT", 2))
    assert fixed.locked is None


# ------------------------------------------------------------------ 4. no amplification, local bind


def test_default_bind_is_local():
    from mdk_mav.config import Config

    assert Config().link.connect.startswith("udpin:127.0.0.1:")


def test_flood_from_many_sockets_buys_no_output(tmp_path, synth):
    tlog, ckpt = synth
    dport, gport = free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", log={"stats_every_s": 0.5},
                    gcs={"extra_output": f"udpout:127.0.0.1:{gport}"})
    g = Gcs(gport)
    d = daemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt)
    v = None
    socks = [socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for _ in range(200)]
    back = [0]

    def drain():
        end = time.monotonic() + 8
        while time.monotonic() < end:
            for s in socks:
                try:
                    while True:
                        s.recv(4096)
                        back[0] += 1
                except (BlockingIOError, OSError):
                    pass
            time.sleep(0.05)

    for s in socks:
        s.setblocking(False)
    try:
        d.wait_event("link_connecting", timeout=30)
        v = vehicle(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 4, "--start-delay", 0.3)
        d.wait_event("link_up", timeout=15)
        th = threading.Thread(target=drain, daemon=True)
        th.start()
        hb = mavgen.frame_bytes(mavgen.gcs_heartbeat())
        for _ in range(25):  # 200 sockets x 25 = 5000 datagrams in ~2.5 s
            for s in socks:
                s.sendto(hb, ("127.0.0.1", dport))
            time.sleep(0.1)
        th.join(10)
        v.wait_event("done", which="out", timeout=30)
        time.sleep(0.5)
        assert d.stop() == 0
    finally:
        for s in socks:
            s.close()
        d.kill()
        if v is not None:
            v.kill()
        g.close()
    assert back[0] == 0, f"{back[0]} datagrams sent to flood sockets"
    st = _stats(d)
    assert st["steps"] > 300, st
    assert len(g.named()) > 20  # the GCS output went on
    cmds = [c for c in v.events("out") if c["event"] == "command"]
    assert cmds  # and the vehicle still got what was meant for it


# ------------------------------------------------------------------ 1b. the poisoning guard


def _in_process(tmp_path, state=None, ref_s: float = 20.0, **persist):
    import torch
    from daemonkit import seed_reference

    from mdk_mav.config import Config
    from mdk_mav.daemon.run import Daemon
    from mdk_mav.model.checkpoint import default_model_path

    if not default_model_path().exists():
        pytest.skip("bundled model not generated yet")
    torch.set_num_threads(1)
    state = state or tmp_path / "state"
    cfg = Config().replace("persist", state_dir=str(state), save_every=1, **persist)
    cfg = cfg.replace("evolution", gamma=1.0, cooldown_s=1.0, trigger_after_s=0.0, probation_s=1.0, steps=20,
                      background=False)
    seed_reference(state, mavgen.sample_flight(tmp_path / "n.tlog", duration_s=ref_s, seed=1), cfg)
    return cfg, Daemon(cfg)


def _odd_flight(path):
    recs = mavgen.flight_records(duration_s=20, seed=2)
    t0 = recs[0][0]
    for t, m in recs:  # a stream the twin has not seen: evolutions, some kept by their probation ...
        if m.get_type() == "ATTITUDE":
            m.roll, m.pitch = 0.3 - 3 * m.roll, -3 * m.pitch
            if (t - t0) % 10.0 >= 5.0:
                # ... and some reverted: the odd attitude turns over every 5 s, so an evolution fitted just
                # before loses its probation (2026-12-23: the retrained bundled model kept all 11 decided
                # on the steady odd stream; with the turns 10 kept, 3 reverted of 14 accepted)
                m.roll, m.pitch = -m.roll, -m.pitch
        elif m.get_type() == "LOCAL_POSITION_NED":
            m.x, m.y = -2 * m.y, 2 * m.x
    return mavgen.write_tlog(path, recs)


def _drive(d, cfg, tlog) -> None:
    from mdk_mav.state.assembly import StateAssembler

    asm = StateAssembler(cfg.state, d.stage.rate_hz)
    for t, m in iter_tlog(tlog):
        for s in asm.push(t, m):
            d.stage.step(s, time.monotonic())


def _audit(state) -> list[dict]:
    import json

    p = state / "audit.jsonl"
    return [json.loads(x) for x in p.read_text().splitlines()] if p.exists() else []


def test_only_proven_evolutions_are_saved_and_at_most_n_per_hour(tmp_path):
    """Probation-kept evolutions only (reverted never), the hourly bound across a restart, all audited."""
    cfg, d = _in_process(tmp_path, max_saves_per_hour=1)
    _drive(d, cfg, _odd_flight(tmp_path / "odd.tlog"))
    d.saver.maybe_save(force=True)
    c = d.twin.counters
    assert c["accepted"] > c["kept"] >= 2 and c["reverted"] >= 1, c
    state = tmp_path / "state"
    audit = _audit(state)
    saved = [e for e in audit if e["event"] == "saved"]
    assert len(saved) == 1 and len(list(state.glob("evolved-*.pt"))) == 1, audit
    assert saved[0]["kept"] >= 1 and saved[0]["drift"] is not None
    assert any(e["event"] == "held" and e["reason"] == "hourly save limit" for e in audit), audit
    # a restart within the hour is still bound by it
    from mdk_mav.daemon.persist import CheckpointStore
    from mdk_mav.daemon.saver import Saver

    again = Saver(cfg, CheckpointStore(state), d.twin)
    assert len(again._recent_saves()) == 1 and again._ref is not None


def test_an_evolution_that_forgot_the_nominal_flight_is_not_saved(tmp_path):
    import copy

    import torch

    cfg, d = _in_process(tmp_path)
    poisoned = copy.deepcopy(d.twin.model)
    torch.manual_seed(0)
    with torch.no_grad():
        for p in poisoned.parameters():
            p.add_(0.3 * torch.randn_like(p))  # what a fine-tune on spoofed data leaves behind
    d.saver._candidate, d.saver._pending = poisoned, 1  # as if its probation had passed
    d.saver.maybe_save(force=True)
    state = tmp_path / "state"
    held = [e for e in _audit(state) if e["event"] == "held"]
    assert not list(state.glob("evolved-*.pt"))
    assert held and held[0]["reason"] == "drift bound", held
    assert held[0]["drift"] is None or held[0]["drift"] > 4, held


# ------------------------------------------------------------------ 6. a full state dir


def test_full_disk_backs_off_and_leaves_no_temp_files(tmp_path):
    import subprocess

    state = tmp_path / "full"
    state.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=96k", "tmpfs", str(state)],
                      capture_output=True).returncode != 0:
        pytest.skip("cannot mount a small tmpfs here (needs root)")
    try:
        cfg, d = _in_process(tmp_path, state=state, ref_s=4.0, retry_s=30.0, max_saves_per_hour=100)
        with open(state / "filler", "wb", buffering=0) as f:  # the rest of the file system
            try:
                while True:
                    f.write(b"\1" * 1024)
            except OSError:
                pass
        _drive(d, cfg, _odd_flight(tmp_path / "odd.tlog"))
        if d.saver._thread is not None:
            d.saver._thread.join(10)
        c = d.twin.counters
        assert c["kept"] >= 2, c
        # one attempt, then the 30 s backoff (it used to retry on every step: 778 failures in 12.6 s)
        assert d.saver.save_failures == 1 and d.saver.saves == 0
        left = sorted(p.name for p in state.iterdir() if p.name not in ("filler", "reference.npz", ".lock"))
        assert left == [] or left == ["audit.jsonl"], left  # no .evolved-*.tmp(.tmp) litter
    finally:
        subprocess.run(["umount", "-l", str(state)], capture_output=True)


# ------------------------------------------------------------------ 3. liveness


def test_a_dead_stream_stops_mdk_cred_and_is_named(tmp_path, synth):
    tlog, ckpt = synth
    dport, gport = free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", log={"stats_every_s": 0.5},
                    gcs={"extra_output": f"udpout:127.0.0.1:{gport}"})  # link.stale_s 1.0
    g = Gcs(gport)
    d = daemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt)
    v = None
    try:
        d.wait_event("link_connecting", timeout=30)
        # SERVO_OUTPUT_RAW stops 12 s into the flight; ATTITUDE and the positions go on for 20 s more
        v = vehicle(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 4, "--start-delay", 0.3,
                    "--servo-until", 12, "--mark-at", 12)
        d.wait_event("twin_stalled", timeout=30)
        v.wait_event("done", which="out", timeout=30)
        time.sleep(0.5)
        assert d.stop() == 0
    finally:
        d.kill()
        if v is not None:
            v.kill()
        g.close()
    mark = v.wait_event("mark", which="out", timeout=1)["wall"]
    cred = g.named()
    assert any(t < mark for t, _ in cred), "no MDK_CRED before the stream died"
    late = [t - mark for t, _ in cred if t > mark + 1.0 + 0.6]  # link.stale_s + slack
    assert not late, f"MDK_CRED still sent {late[-1]:.1f} s after SERVO_OUTPUT_RAW stopped"
    texts = [(sev, txt) for _, sev, txt in g.texts()]
    assert (mavutil.mavlink.MAV_SEVERITY_WARNING, "MDK: twin stalled: no SERVO_OUTPUT_RAW") in texts, texts
    assert d.wait_event("twin_stalled", timeout=1)["missing"] == ["SERVO_OUTPUT_RAW"]


# ------------------------------------------------------------------ 5. implausible values offline


def _poisoned_log(path, every: int, roll=None, x=None):
    """The synthetic flight with every ``every``-th attitude / position replaced (every=1: all of them)."""
    recs = mavgen.flight_records(duration_s=8)
    k = 0
    for _, m in recs:
        if m.get_type() == "ATTITUDE" and roll is not None:
            k += 1
            if k % every == 0:
                m.roll = roll
        elif m.get_type() == "LOCAL_POSITION_NED" and x is not None:
            if k % every == 0:
                m.x = x
    return mavgen.write_tlog(path, recs)


@pytest.mark.parametrize("cmd", ["replay", "train"])
@pytest.mark.parametrize("what", [{"roll": 1e30}, {"x": 3.4e38}])
def test_only_implausible_values_is_one_line_and_exit_2(tmp_path, mdk_mav_exe, cmd, what):
    import subprocess

    p = _poisoned_log(tmp_path / "bad.tlog", 1, **what)
    argv = [str(mdk_mav_exe), cmd, str(p)]
    argv += ["-o", str(tmp_path / "out"), "--no-plot", "-q"] if cmd == "replay" else \
        ["-o", str(tmp_path / "m.pt"), "--model", "constvel"]
    r = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    lines = [x for x in r.stderr.splitlines() if x.strip() and not x.startswith("{")]
    assert r.returncode == 2, r.stderr[-800:]
    assert len(lines) == 1, r.stderr[-800:]
    assert "implausible" in lines[0] and "nothing to assemble" in lines[0], lines


def test_some_implausible_values_are_counted_in_the_replay(tmp_path, mdk_mav_exe):
    import json
    import subprocess

    p = _poisoned_log(tmp_path / "some.tlog", 50, roll=1e30)
    out = tmp_path / "out"
    r = subprocess.run([str(mdk_mav_exe), "replay", str(p), "-o", str(out), "--no-plot", "-q", "--no-evolve"],
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stderr[-800:]
    summary = json.loads((out / "summary.json").read_text())
    assert "implausible" in json.dumps(summary), summary  # the count reaches the report


# ------------------------------------------------------------------ 8-9. error paths and signals


def _cli(*argv, timeout=60):
    import subprocess
    import sys

    from daemonkit import ROOT

    return subprocess.run([sys.executable, "-m", "mdk_mav", *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, cwd=str(ROOT))


@pytest.mark.parametrize("kind", ["latin1", "dir", "fifo", "devzero", "missing"])
def test_config_file_problems_are_one_line_exit_2(tmp_path, kind):
    import os

    p = tmp_path / "cfg.yaml"
    if kind == "latin1":
        p.write_bytes(b"link:\n  connect: \"udpin:127.0.0.1:14550\"  # caf\xe9\n")
    elif kind == "dir":
        p.mkdir()
    elif kind == "fifo":
        os.mkfifo(p)  # open() would block for ever
    elif kind == "devzero":
        p = "/dev/zero"
    r = _cli("run", "--config", p, timeout=30)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mdk-mav: error: config:") and str(p) in lines[0], lines
    if kind == "latin1":
        assert "UTF-8" in lines[0] and "line 2" in lines[0]


@pytest.mark.parametrize("delay", [0.4, 0.8, 1.2])
def test_sigterm_during_start_is_a_clean_stop(tmp_path, delay):
    import signal

    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", link={"heartbeat_timeout_s": 0.5})
    d = daemon(cfg, f"udpin:127.0.0.1:{free_udp_port()}")
    time.sleep(delay)
    rc = d.stop(signal.SIGTERM, timeout=60)
    assert rc == 0, (rc, d.err[-5:])


def test_sighup_saves_and_exits_0(tmp_path, synth):
    import signal

    tlog, ckpt = synth
    dport = free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state")
    d = daemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt)
    v = None
    try:
        d.wait_event("link_connecting", timeout=30)
        v = vehicle(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 4, "--start-delay", 0.3)
        d.wait_event("link_up", timeout=15)
        time.sleep(1.0)
        rc = d.stop(signal.SIGHUP, timeout=30)
    finally:
        d.kill()
        if v is not None:
            v.kill()
    assert rc == 0, d.err[-5:]
    e = d.wait_event("stopped", timeout=1)
    assert e["signal"] == "SIGHUP"
    assert any(x.get("event") == "stats" for x in d.events())  # the shutdown path ran (it saves there)


def test_run_as_an_argument_leaves_other_commands_killable(tmp_path):
    import signal

    from mdk_mav import cli

    before = signal.getsignal(signal.SIGTERM)
    # SIGINT untouched: Python's Ctrl-C handler, or SIG_IGN when pytest runs in the background (`cmd &`)
    sigint = signal.getsignal(signal.SIGINT)
    assert sigint in (signal.default_int_handler, signal.SIG_IGN)
    try:
        assert cli.main(["inspect", str(tmp_path / "run")]) == 2  # "run" is a file name here
        assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
        assert signal.getsignal(signal.SIGINT) is sigint
    finally:
        signal.signal(signal.SIGTERM, before)


# ------------------------------------------------------------------ 10. the unit's exposure


def test_systemd_unit_exposure_at_most_2(tmp_path):
    import re
    import shutil
    import subprocess

    from daemonkit import ROOT

    exe = shutil.which("systemd-analyze")
    if exe is None:
        pytest.skip("systemd-analyze not installed (apt-get install systemd)")
    unit = tmp_path / "mdk-mav.service"
    shutil.copy(ROOT / "systemd" / "mdk-mav.service", unit)
    r = subprocess.run([exe, "security", "--offline=yes", str(unit)], capture_output=True, text=True,
                       timeout=60)
    m = re.search(r"Overall exposure level for mdk-mav.service: ([0-9.]+)", r.stdout + r.stderr)
    assert m, (r.stdout + r.stderr)[-1500:]
    assert float(m.group(1)) <= 2.0, r.stdout[-3000:]
    text = unit.read_text()
    for key in ("SystemCallFilter=", "IPAddressDeny=any", "ProtectProc=", "UMask=0077"):
        assert key in text


def test_a_clock_jump_in_one_stream_stops_mdk_cred_and_warns(tmp_path, synth):
    """ATTITUDE's time_boot_ms jumps 1000 s ahead while the other streams go on: every stream still
    arrives, no sample can be assembled; MDK_CRED stops and a WARNING says why, instead of a frozen C.
    (A jump of the whole clock is a new segment: the twin steps on.)"""
    _, ckpt = synth
    recs = mavgen.flight_records(duration_s=24)
    t_jump = recs[0][0] + 10.0
    for t, m in recs:
        if t >= t_jump:
            if m.get_type() == "ATTITUDE":
                m.time_boot_ms += 1_000_000
    tlog = mavgen.write_tlog(tmp_path / "jump.tlog", recs)
    dport, gport = free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", log={"stats_every_s": 0.5},
                    gcs={"extra_output": f"udpout:127.0.0.1:{gport}"})
    g = Gcs(gport)
    d = daemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt)
    v = None
    try:
        d.wait_event("link_connecting", timeout=30)
        v = vehicle(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 2, "--start-delay", 0.3, "--mark-at", 10)
        v.wait_event("done", which="out", timeout=40)
        time.sleep(0.5)
        assert d.stop() == 0
    finally:
        d.kill()
        if v is not None:
            v.kill()
        g.close()
    mark = v.wait_event("mark", which="out", timeout=1)["wall"]
    e = d.wait_event("twin_stalled", timeout=1)
    assert e["missing"] == []  # everything arrives; the clocks do not fit
    assert any(sev == mavutil.mavlink.MAV_SEVERITY_WARNING and txt.startswith("MDK: twin stalled: telemetry")
               for _, sev, txt in g.texts()), g.texts()
    assert any(t < mark for t, _ in g.named())
    late = [t - mark for t, _ in g.named() if t > mark + 1.0 + 0.6]
    assert not late, f"MDK_CRED still sent {late[-1]:.1f} s after the jump"
