"""Issue 23 cases 2 and 4 (the runtime half) on 127.0.0.1: a spoofer with the vehicle's own (sysid,
compid) - from a second address, or behind a router with a clock of its own - and a twin that stops
scoring. The daemon and the vehicle run in this process (daemonkit.LiveDaemon, VehicleThread)."""

from __future__ import annotations

import socket
import time

import mavgen
from daemonkit import Gcs, LiveDaemon, VehicleThread, write_cfg
from mavgen import free_udp_port
from pymavlink import mavutil

WARNING = mavutil.mavlink.MAV_SEVERITY_WARNING
EVOLVE_ALWAYS = {"gamma": 1.0, "trigger_after_s": 0.0, "cooldown_s": 1.0, "probation_s": 1.0,
                 "background": False}


def _udp(port: int) -> str:
    return f"udpout:127.0.0.1:{port}"


def _texts(g: Gcs, words: str, severity: int = WARNING) -> list[str]:
    return [t for _, sev, t in g.texts() if sev == severity and words in t]


def test_a_same_id_spoofer_from_another_address_is_dropped_named_and_gets_nothing(tmp_path, synth):
    """After each real ATTITUDE a biased copy (roll + 0.12 rad, 1 ms later) as 1/1 from another socket.
    Before: both streams reached the twin (4 evolutions kept, one saved at drift 1.41 in the probe), the
    udpin peer followed the last sender so the spoofer received the twin's output, and nothing was said."""
    tlog, ckpt = synth
    dport, gport = free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", gcs={"extra_output": _udp(gport)},
                    evolution=EVOLVE_ALWAYS, persist={"save_every": 1, "max_saves_per_hour": 100})
    g = Gcs(gport)
    spoof = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    spoof.setblocking(False)
    sent = [0]

    def echo(msg, _buf):
        if msg.get_type() == "ATTITUDE":
            m = mavgen.attitude(msg.time_boot_ms + 1, roll=msg.roll + 0.12, pitch=msg.pitch, yaw=msg.yaw)
            spoof.sendto(mavgen.frame_bytes(m), ("127.0.0.1", dport))
            sent[0] += 1

    try:
        with LiveDaemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt) as d:
            v = VehicleThread(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 4, "--end-at", 14, on_frame=echo)
            v.wait_event("done", timeout=30)
            time.sleep(0.5)
            assert d.stop() == 0
            v.stop()
            twin = d.daemon.twin
        got_back = 0
        try:
            while True:
                spoof.recv(4096)
                got_back += 1
        except BlockingIOError:
            pass
    finally:
        spoof.close()
        g.close()
    st = d.stats()
    assert sent[0] > 500
    assert got_back == 0, f"the spoofer received {got_back} datagrams of the twin's output"
    assert twin.counters.get("triggers", 0) == 0, twin.counters  # evolution held all along
    assert _texts(g, "spoofer as 1:1: two addresses"), g.texts()
    # (a loaded machine's socket buffer drops some of the spoofer's frames before anyone counts them)
    assert st.get("same_id_events", 0) >= 1 and st.get("same_id_frames", 0) >= 0.3 * sent[0], st
    assert st["steps"] > 500 and st["out_of_order_msgs"] == 0, st
    assert not list((tmp_path / "state").glob("evolved-*.pt"))
    assert any(e.get("event") == "evolution_suspended" for e in d.events)


def test_a_spoofed_clock_behind_one_address_is_no_reboot_storm(tmp_path, synth):
    """Behind mavlink-router (one address): one ATTITUDE per second as 1/1 with time_boot_ms + 100 s. Before:
    one "autopilot reboot" per spoofed frame (120 in 120 s), MDK_CRED never sent, and the stall watch
    silent because the twin still stepped."""
    tlog, ckpt = synth
    dport, gport = free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", gcs={"extra_output": _udp(gport)},
                    evolution=EVOLVE_ALWAYS)
    g = Gcs(gport)
    n = [0, 0]
    hooks = []

    def storm(msg, _buf):
        if msg.get_type() == "ATTITUDE":
            n[0] += 1
            if n[0] % 100 == 50:  # the tlog's 50 Hz at speed 2: once per wall second
                hooks[0].send(mavgen.frame_bytes(mavgen.attitude(msg.time_boot_ms + 100_000, roll=msg.roll)))
                n[1] += 1

    try:
        with LiveDaemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt) as d:
            v = VehicleThread(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 2, "--end-at", 16, on_frame=storm)
            hooks.append(v.hooks)
            v.wait_event("done", timeout=30)
            end = v.wait_event("done", timeout=1)["wall"]
            time.sleep(0.5)
            assert d.stop() == 0
            v.stop()
            twin = d.daemon.twin
            reboots = d.daemon.stage.asm.counters["reboots"]
    finally:
        g.close()
    st = d.stats()
    assert n[1] >= 7
    assert reboots <= 2, reboots  # before: one per spoofed frame
    assert st.get("same_id_events", 0) >= 1 and st.get("same_id_frames", 0) >= 3, st
    assert _texts(g, "spoofer as 1:1: two clocks"), g.texts()
    late = [t for t, _ in g.named() if t > end - 2.0]
    assert late, "no MDK_CRED in the last 2 s of the flight"
    assert st.get("not_scoring_alerts") == 0, st
    assert twin.counters.get("accepted", 0) == 0


def _reboot_loop(path, every_s: float = 1.5, duration_s: float = 16.0):
    """A flight whose autopilot restarts its clock every ``every_s`` (every stream at once)."""
    recs = mavgen.flight_records(duration_s=duration_s)
    t0 = recs[0][0]
    for t, m in recs:
        boot = 0.05 + (t - t0) % every_s
        if hasattr(m, "time_boot_ms"):
            m.time_boot_ms = int(boot * 1000)
        elif hasattr(m, "time_usec") and m.get_type() == "SERVO_OUTPUT_RAW":
            m.time_usec = int(boot * 1e6)
    return mavgen.write_tlog(path, recs)


def test_a_twin_that_stops_scoring_says_why(tmp_path):
    """The vehicle's clock restarts every 1.5 s (a reboot storm of the autopilot itself, not a spoofer):
    every stream arrives, the twin steps, but no C can form - the bundled model needs a 2 s history (61
    samples at 30 Hz) after each new segment. Before: MDK_CRED absent, no WARNING (the stall watch sees
    steps, the link sees telemetry)."""
    tlog = _reboot_loop(tmp_path / "loop.tlog", every_s=1.5, duration_s=10.0)
    dport, gport = free_udp_port(), free_udp_port()
    # a short credibility window and horizon: the watch's limit is then its 5 s floor (a test of seconds);
    # calibration off: the bundled model is calibrated under window 80 / horizon 15 since 2026-12-23 and
    # refuses other values (credibility/scales.settle), which this test of the scoring watch does not need
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", gcs={"extra_output": _udp(gport)},
                    credibility={"window": 10, "horizon": 5, "calibration": "off"})
    g = Gcs(gport)
    try:
        with LiveDaemon(cfg, f"udpin:127.0.0.1:{dport}") as d:  # the bundled model
            v = VehicleThread(tlog, f"udpout:127.0.0.1:{dport}", "--end-at", 9)
            d.wait_event("twin_not_scoring", timeout=20)
            time.sleep(0.3)  # the STATUSTEXT's way to the GCS listener
            assert d.stop() == 0
            v.stop()
    finally:
        g.close()
    st = d.stats()
    assert st["steps"] > 100 and st["reboots"] >= 3 and st["same_id_events"] == 0, st
    said = _texts(g, "twin not scoring")
    assert said and "clock resets" in said[0], g.texts()
    assert "autopilot clock resets" in d.wait_event("twin_not_scoring", timeout=1)["reason"]
    assert not g.named(), "MDK_CRED sent without a C"


def test_same_id_watch_rules():
    """The two rules on hand-made frames (sources/sameid.py): a single jump or a reboot is followed; turns
    between two clocks are a spoofer, after which the vehicle's (first) clock alone passes."""
    from mdk_mav.sources.sameid import SameIdWatch

    class M:
        def __init__(self, ms):
            self.time_boot_ms = ms

        def get_type(self):
            return "ATTITUDE"

    w = SameIdWatch()
    for k in range(100):  # 2 s at 50 Hz, then the clock jumps 1000 s ahead and stays there
        assert w.accept(M(1000 + 20 * k), 100 + 0.02 * k)
    for k in range(100):
        assert w.accept(M(1_002_000 + 20 * k), 102 + 0.02 * k)
    for k in range(100):  # a reboot: back near zero
        assert w.accept(M(50 + 20 * k), 104 + 0.02 * k)
    assert not w.active
    passed = []
    for k in range(300):  # a spoofer 100 s ahead once a second
        now = 106 + 0.02 * k
        passed.append(w.accept(M(2050 + 20 * k), now))
        if k % 50 == 10:
            assert not w.accept(M(100_000 + 2050 + 20 * k), now) or k < 70
    assert w.active and w.reason == "two interleaved clocks" and all(passed), (w.active, w.reason)
    assert w.tick(106 + 6 + 10.1) and not w.active  # no evidence for QUIET_S: over
    a = SameIdWatch()
    assert a.accept(M(1000), 1.0, ("127.0.0.1", 5000))
    assert not a.accept(M(1001), 1.001, ("127.0.0.1", 6000)) and a.active
    assert a.peer == ("127.0.0.1", 5000)
    assert a.accept(M(5000), 5.0, ("127.0.0.1", 6000))  # the first address silent > relock_s: a new one
    assert a.peer == ("127.0.0.1", 6000)


# ------------------------------------------------------------------ 2b. the poisoning guard's reference


def _biased(path, bias: float = 0.12, duration_s: float = 12.0):
    recs = mavgen.flight_records(duration_s=duration_s)
    for _, m in recs:
        if m.get_type() == "ATTITUDE":
            m.roll += bias
    return mavgen.write_tlog(path, recs)


def test_the_reference_is_the_checkpoints_held_out_data_not_the_link(tmp_path, synth):
    """A spoofer present from the start (every ATTITUDE 0.12 rad off). Before: the guard's reference set
    was collected from that stream (its mean roll 0.0997 rad in the probe) and stored as reference.npz;
    now it is the held-out samples stored in the checkpoint by `train`, and nothing is collected."""
    import numpy as np

    from mdk_mav.model import checkpoint

    _, ckpt = synth
    model = checkpoint.load(ckpt)
    held_out = mavgen.sample_flight(tmp_path / "held_out.tlog", duration_s=12, seed=5)
    from mdk_mav.config import Config
    from mdk_mav.state.logs import assemble_log

    assert checkpoint.store_reference(model, assemble_log(held_out, Config().state).segments) >= 500
    with_ref = checkpoint.save(model, tmp_path / "with_ref.pt")
    ref = checkpoint.stored_reference(checkpoint.load(with_ref))
    roll = model.n_motors + 3
    dport = free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", persist={"reference_samples": 100})
    with LiveDaemon(cfg, f"udpin:127.0.0.1:{dport}", with_ref) as d:
        v = VehicleThread(_biased(tmp_path / "biased.tlog"), f"udpout:127.0.0.1:{dport}", "--speed", 4)
        v.wait_event("done", timeout=30)
        time.sleep(0.3)
        assert d.stop() == 0
        v.stop()
        saver = d.daemon.saver
    assert not (tmp_path / "state" / "reference.npz").exists()
    assert saver.reference_source == "checkpoint"
    assert abs(np.mean(np.concatenate(saver._ref)[:, roll]) - np.mean(np.concatenate(ref)[:, roll])) < 1e-12


def test_train_stores_the_reference_and_an_older_checkpoint_falls_back_with_one_line(tmp_path):
    from daemonkit import _Capture

    from mdk_mav.config import Config
    from mdk_mav.daemon.persist import CheckpointStore
    from mdk_mav.daemon.saver import Saver
    from mdk_mav.model import checkpoint
    from mdk_mav.training.pipeline import train_files

    a = mavgen.sample_flight(tmp_path / "a.tlog", duration_s=12, seed=1)
    b = mavgen.sample_flight(tmp_path / "b.tlog", duration_s=12, seed=2)
    model, _ = train_files([str(a), str(b)], Config(), kind="constvel", progress=False)
    wins = checkpoint.stored_reference(model)
    assert wins and sum(len(w) for w in wins) >= 500  # from the held-out flight (train.val_split flights)
    old = checkpoint.load(checkpoint.save(model, tmp_path / "m.pt"))
    del old.meta[checkpoint.REFERENCE_KEY]
    twin = type("T", (), {"model": old, "counters": {}})()
    with _Capture() as cap:
        s = Saver(Config(), CheckpointStore(tmp_path / "state"), twin, old)
    assert s.reference_source == "live" and s._ref is None
    assert [e["event"] for e in cap.events].count("reference_from_live_telemetry") == 1


def test_the_guard_holds_an_evolution_that_costs_nominal_credibility(tmp_path):
    """The twin check on the stored reference (persist.max_below_increase): with the one-step bound out of
    the way (max_drift 100), an evolution whose frozen twin has more of the held-out samples below gamma
    is held ("credibility bound"); the base model itself passes. Before: only the one-step ratio was
    checked, and bench/poison_bound.py measured evolutions at ratio 1.008 that put clean flights 43 %
    below gamma."""
    import copy
    import json

    import torch

    from mdk_mav.config import Config
    from mdk_mav.daemon.persist import CheckpointStore
    from mdk_mav.daemon.saver import Saver
    from mdk_mav.model import checkpoint

    torch.set_num_threads(1)
    base = checkpoint.load(checkpoint.default_model_path())
    worse = copy.deepcopy(base)
    torch.manual_seed(0)
    with torch.no_grad():
        for p in worse.parameters():
            # ratio 1.57, 62 % below gamma (base 1.5 %) on the 8-epoch bundled model (2026-12-23; 0.2 x the
            # mean weight, which gave ratio 1.34 and 25 % on the older model, gives this one 1.04 and 1.7 %)
            p.add_(0.5 * p.abs().mean() * torch.randn_like(p))
    cfg = Config().replace("persist", state_dir=str(tmp_path / "state"), save_every=1, max_drift=100.0)
    twin = type("T", (), {"model": base, "counters": {"kept": 1, "accepted": 1}})()
    s = Saver(cfg, CheckpointStore(tmp_path / "state"), twin, base, rate_hz=float(base.meta["rate_hz"]))
    assert s.reference_source == "checkpoint"
    s._candidate, s._pending = worse, 1
    s.maybe_save(force=True)
    s._candidate, s._pending = copy.deepcopy(base), 1
    s.maybe_save(force=True)
    audit = [json.loads(x) for x in (tmp_path / "state" / "audit.jsonl").read_text().splitlines()]
    assert [e["event"] for e in audit] == ["held", "saved"], audit
    held = audit[0]
    assert held["reason"] == "credibility bound" and held["below_gamma"] > held["base_below_gamma"] + 0.05
    assert audit[1]["below_gamma"] == held["base_below_gamma"]
