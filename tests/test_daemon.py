"""End-to-end: `python -m mdk_mav run` as a subprocess, tests/fake_vehicle.py as the vehicle (and as
mavlink-router), a GCS listener on a real UDP socket, sd_notify on a real unix datagram socket."""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import mavgen
import pytest
from daemonkit import ROOT, TLOGS, Gcs, Proc, daemon, fly, seed_reference, vehicle, write_cfg
from mavgen import free_udp_port
from pymavlink import mavutil  # MAVLink 2: conftest.py configures the process as the CLI does

WARNING, INFO = mavutil.mavlink.MAV_SEVERITY_WARNING, mavutil.mavlink.MAV_SEVERITY_INFO


def test_link_drop_stale_recovered_sdnotify_and_sigterm(tmp_path, synth):
    tlog, ckpt = synth
    dport, gport, rport = free_udp_port(), free_udp_port(), free_udp_port()
    sock_path = tmp_path / "notify.sock"
    ns = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    ns.bind(str(sock_path))
    ns.settimeout(0.1)
    notes: list[str] = []

    def collect():
        while True:
            try:
                notes.append(ns.recv(4096).decode())
            except TimeoutError:
                continue
            except OSError:
                return

    threading.Thread(target=collect, daemon=True).start()
    extra = {"extra_output": f"udpout:127.0.0.1:{gport}"}
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", gcs=extra, log={"stats_every_s": 0.5})
    gcs_extra, gcs_router = Gcs(gport), Gcs(rport)
    d = daemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt,
               env={"NOTIFY_SOCKET": str(sock_path), "WATCHDOG_USEC": "1000000"})
    v = None
    try:
        d.wait_event("link_connecting", timeout=30)
        # 32 s flight at 6x; telemetry stops 12 s into the flight for 5 s of wall time.
        v = vehicle(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 6, "--pause-at", 12, "--pause-for", 5,
                    "--forward", f"udpout:127.0.0.1:{rport}", "--start-delay", 0.3)
        d.wait_event("link_up", timeout=15)
        d.wait_event("link_stale", timeout=20)
        d.wait_event("link_recovered", timeout=15)
        v.wait_event("done", which="out", timeout=30)
        time.sleep(0.5)
        rc = d.stop(signal.SIGTERM)
    finally:
        d.kill()
        if v is not None:
            v.kill()
        gcs_extra.close()
        gcs_router.close()
        ns.close()
    assert rc == 0, d.err[-10:]
    d.wait_event("stopped", timeout=1)

    for g in (gcs_extra, gcs_router):  # the second output and the path through the "router"
        cred = g.named("MDK_CRED")
        assert len(cred) > 20, f"only {len(cred)} MDK_CRED"
        assert all(m.get_srcSystem() == 1 and m.get_srcComponent() == 191 for _, m in cred)
        assert all(0.0 <= m.value <= 1.0 for _, m in cred)
        for name in ("MDK_ERR", "MDK_SEQ", "MDK_EVO", "MDK_LAT"):
            assert g.named(name), name
        texts = [(sev, txt) for _, sev, txt in g.texts()]
        assert (INFO, "MDK: twin started") in texts  # INFO: not read aloud by QGroundControl
        stale = [i for i, (sev, txt) in enumerate(texts) if sev == INFO and "stale" in txt]
        back = [i for i, (sev, txt) in enumerate(texts) if sev == INFO and "back" in txt]
        assert stale and back and stale[0] < back[0], texts
        assert not any("stalled" in txt for _, txt in texts), texts  # a silent link is "stale", not a stall
    # our HEARTBEAT reaches the GCS through the router as an onboard controller with the vehicle's sysid
    for g in (gcs_router, gcs_extra):
        hb = [m for _, m in g.msgs if m.get_type() == "HEARTBEAT" and m.get_srcComponent() == 191]
        assert hb and hb[-1].get_srcSystem() == 1
        assert hb[-1].type == mavutil.mavlink.MAV_TYPE_ONBOARD_CONTROLLER
    # streams were asked for with SET_MESSAGE_INTERVAL, and the ACKs were accepted
    cmds = [e for e in v.events("out") if e["event"] == "command"]
    assert {c["param1"] for c in cmds} >= {30.0, 32.0, 36.0} and all(c["src"] == [1, 191] for c in cmds)
    assert d.wait_event("streams_requested", timeout=1)["method"] == "SET_MESSAGE_INTERVAL"

    assert any(n.startswith("READY=1") for n in notes), notes
    assert sum(n == "WATCHDOG=1" for n in notes) >= 5
    assert any("STATUS=" in n for n in notes)
    assert any(n.startswith("STOPPING=1") for n in notes)
    assert notes.index(next(n for n in notes if n.startswith("READY=1"))) < len(notes) - 1


def corrupted_flight(path: Path) -> Path:
    """The synthetic flight with NaN attitudes, infinite and 1000 km positions and a roll of 10 rad."""
    recs = mavgen.flight_records(duration_s=16)
    out, k = [], 0
    for t, m in recs:
        if m.get_type() == "ATTITUDE":
            k += 1
            if k % 97 == 0:
                m.roll = float("nan")
            elif k % 89 == 0:
                m.roll = 10.0
        elif m.get_type() == "LOCAL_POSITION_NED" and k % 83 == 0:
            m.x = float("inf") if k % 2 else 1e6
        out.append((t, m))
    return mavgen.write_tlog(path, out)


def test_port_in_use_retries_then_falls_back_and_rejects_bad_samples(tmp_path, synth):
    _, ckpt = synth
    tlog = corrupted_flight(tmp_path / "bad.tlog")
    dport, gport = free_udp_port(), free_udp_port()
    blocker = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    blocker.bind(("127.0.0.1", dport))
    extra = {"extra_output": f"udpout:127.0.0.1:{gport}"}
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", gcs=extra, log={"stats_every_s": 0.5})
    g = Gcs(gport)
    d = daemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt)
    v = None
    try:
        err = d.wait_event("link_error", timeout=30)
        assert "in use" in err["error"] and str(dport) in err["error"]
        d.wait_event("link_retry", timeout=5)
        assert d.p.poll() is None  # still running: retrying, not exiting
        blocker.close()
        v = vehicle(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 4, "--no-ack", "--start-delay", 0.3)
        d.wait_event("link_up", timeout=15)
        e = d.wait_event("streams_requested", timeout=5)
        assert e["method"] == "REQUEST_DATA_STREAM"
        v.wait_event("request_data_stream", which="out", timeout=5)
        v.wait_event("done", which="out", timeout=20)
        time.sleep(0.6)
        assert d.stop() == 0
    finally:
        blocker.close()
        d.kill()
        if v is not None:
            v.kill()
        g.close()
    stats = [e for e in d.events() if e.get("event") == "stats"][-1]
    assert stats["nonfinite_msgs"] > 0, stats  # NaN/inf fields: dropped by the assembler
    assert stats["rejected"] > 0, stats  # finite but impossible (1000 km, 10 rad): dropped by the assembler
    assert stats["steps"] > 300
    cred = g.named()
    assert cred and all(0.0 <= m.value <= 1.0 for _, m in cred)


def test_pure_helpers():
    from mdk_mav.daemon.link import Backoff

    b = Backoff(1.0, 5.0)
    assert [b.next() for _ in range(5)] == [1.0, 2.0, 4.0, 5.0, 5.0]
    b.reset()
    assert b.next() == 1.0


def test_bad_config_and_missing_model_are_one_line_exit_2(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("link: {stale_s: -1}\n")
    r = subprocess.run([sys.executable, "-m", "mdk_mav", "run", "--config", str(bad)], capture_output=True,
                       text=True, timeout=60, cwd=str(ROOT))
    assert r.returncode == 2 and r.stderr.strip().count("\n") == 0 and "link.stale_s" in r.stderr
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state")
    r = subprocess.run([sys.executable, "-m", "mdk_mav", "run", "--config", str(cfg), "--model",
                        str(tmp_path / "nope.pt")], capture_output=True, text=True, timeout=60, cwd=str(ROOT))
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("mdk-mav: error:") and "nope.pt" in r.stderr


# ------------------------------------------------------------------ the sample flights and bundled model


def _sample_data():
    from mdk_mav.model.checkpoint import default_model_path

    # MDK_MAV_TEST_MODEL: run this test with another checkpoint than the bundled one
    model = Path(os.environ.get("MDK_MAV_TEST_MODEL") or default_model_path())
    need = [TLOGS / "val_nominal.tlog", TLOGS / "fault_motor.tlog", TLOGS / "fault_motor.json", model]
    missing = [str(p) for p in need if not p.exists()]
    if missing:
        pytest.skip(f"sample flights / bundled model not generated yet: {', '.join(missing)}")
    return need


def _onset_s(sidecar: Path) -> float:
    meta = json.loads(sidecar.read_text())
    for key in ("onset_s", "fault_onset_s", "onset_rel_s", "onset"):
        if key in meta:
            return float(meta[key])
    fault = meta.get("fault") or {}
    for key in ("onset_s", "onset", "t_onset_s"):
        if key in fault:
            return float(fault[key])
    raise AssertionError(f"no fault onset in {sidecar}: keys {sorted(meta)}")


SPEED = 4
BEFORE_S, AFTER_S = 40.0, 40.0  # of each flight, stream this much around the fault onset (nominal: same span)


def test_warning_on_fault_flight_not_on_nominal_and_sigterm_saves(tmp_path):
    nominal, fault, sidecar, model = _sample_data()
    onset = _onset_s(sidecar)
    # Streaming whole 4-minute flights would take minutes; a window around the onset (and a same-length
    # window of the nominal flight, from after take-off) keeps the test short.
    start = max(0.0, onset - BEFORE_S)
    spans = {"nominal": (20.0, 20.0 + BEFORE_S + AFTER_S), "fault": (start, onset + AFTER_S)}
    runs = {}
    try:
        for name, tlog in (("nominal", nominal), ("fault", fault)):
            dport, gport = free_udp_port(), free_udp_port()
            sd = tmp_path / name
            cfg = write_cfg(tmp_path / f"{name}.yaml", sd / "state",
                            # the guard's credibility bound has its own tests (test_attacks_spoof.py)
                            persist={"save_every": 1000, "max_below_increase": 1.0},
                            gcs={"extra_output": f"udpout:127.0.0.1:{gport}"})
            g = Gcs(gport)
            d = daemon(cfg, f"udpin:127.0.0.1:{dport}", model)
            runs[name] = [d, None, g, sd / "state", tlog, dport]
        for name, r in runs.items():
            r[0].wait_event("link_connecting", timeout=40)
            a, b = spans[name]
            r[1] = vehicle(r[4], f"udpout:127.0.0.1:{r[5]}", "--speed", SPEED, "--start-delay", 0.3,
                           "--mark-at", onset, "--start-at", a, "--end-at", b)
        for r in runs.values():
            r[1].wait_event("done", which="out", timeout=120)
        time.sleep(0.5)
        for r in runs.values():
            assert r[0].stop() == 0, r[0].err[-10:]
    finally:
        for r in runs.values():
            r[0].kill()
            if r[1] is not None:
                r[1].kill()
            r[2].close()

    nd, _, ng, _, _, _ = runs["nominal"]
    fd, fv, fg, fstate, _, _ = runs["fault"]
    assert ng.named() and fg.named()
    assert all(0.0 <= m.value <= 1.0 for _, m in ng.named() + fg.named())
    n_warn = [x for x in ng.texts() if x[1] == WARNING]
    f_warn = [x for x in fg.texts() if x[1] == WARNING]
    assert not n_warn, f"WARNING on the nominal flight: {n_warn}"
    # the link's ATTITUDE_TARGET reaches the twin (2026-12-23: it did not, and the bundled model, which reads
    # att_target, warned "H-step error 3.0x" on this nominal flight from the training mean in its place)
    assert not [e for d in (nd, fd) for e in d.events() if e.get("event") == "extras_missing"]
    assert f_warn, f"no WARNING on the fault flight: {fg.texts()}"
    # the alarm detector's evidence goes out too (credibility.detector cusum): it reaches 1 at the WARNING
    alrm = [m.value for _, m in fg.named("MDK_ALRM")]
    assert alrm and max(alrm) >= 1.0 and max(m.value for _, m in ng.named("MDK_ALRM")) < 1.0
    mark = fv.wait_event("mark", which="out", timeout=1)["wall"]
    assert f_warn[0][0] >= mark - 0.5, "WARNING before the fault onset"

    # SIGTERM wrote the evolved twin; a restart loads it
    stats = [e for e in fd.events() if e.get("event") == "stats"][-1]
    assert stats["accepted"] > 0, f"no accepted evolution on the fault flight: {stats}"
    saved = sorted(fstate.glob("evolved-*.pt"))
    why = [e for e in fd.events() if e.get("event") in ("checkpoint_held", "evolution_probation",
                                                        "reference_stored", "checkpoint_save_failed")]
    assert saved, f"no checkpoint written on SIGTERM: {why}"
    r = daemon(write_cfg(tmp_path / "again.yaml", fstate, link={"heartbeat_timeout_s": 0.5}),
               f"udpin:127.0.0.1:{free_udp_port()}", model)
    try:
        e = r.wait_event("model_loaded", timeout=40)
        assert e["evolved"] == str(saved[-1])
    finally:
        assert r.stop() == 0
    # --reset: back to the base model, the evolved checkpoints moved aside (not deleted)
    r = daemon(write_cfg(tmp_path / "again.yaml", fstate, link={"heartbeat_timeout_s": 0.5}),
               f"udpin:127.0.0.1:{free_udp_port()}", model, extra=["--reset"])
    try:
        e = r.wait_event("model_loaded", timeout=40)
        assert e["evolved"] is None
    finally:
        assert r.stop() == 0
    assert not list(fstate.glob("evolved-*.pt")) and list(fstate.glob("reset-*/evolved-*.pt"))


def _mavproxy(exe: str, port: int, home: Path, *opts) -> Proc:
    home.mkdir()
    return Proc([sys.executable, exe, f"--master=udpin:127.0.0.1:{port}", "--non-interactive", "--nowait",
                 f"--state-basedir={home}", "--default-modules=", *opts],
                env=dict(os.environ, PYTHONUNBUFFERED="1", HOME=str(home)))


def _wait_line(p: Proc, text: str, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if any(text in line for line in p.out + p.err):
            return True
        time.sleep(0.1)
    return False


def test_mavproxy_behind_the_router_shows_our_statustexts_with_target_system(tmp_path, synth):
    """MAVProxy locks onto the autopilot's component on its first heartbeat and from then on drops other
    components' STATUSTEXTs (mavproxy_link.py: message_is_from_primary_vehicle); with --target-system set
    it never locks a component, so component 191's texts print as "AP: MDK: ..."."""
    pytest.importorskip("MAVProxy")
    # the venv's bin/ is not on PATH when pytest runs as .venv/bin/python -m pytest
    exe = shutil.which("mavproxy.py", path=os.pathsep.join([str(Path(sys.executable).parent),
                                                            os.environ.get("PATH", "")]))
    if exe is None:
        pytest.skip("mavproxy.py not on PATH")
    tlog, ckpt = synth
    dport, plain_port, target_port = free_udp_port(), free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state", log={"stats_every_s": 0.5})
    plain = _mavproxy(exe, plain_port, tmp_path / "plain")
    target = _mavproxy(exe, target_port, tmp_path / "target", "--target-system=1")
    d = daemon(cfg, f"udpin:127.0.0.1:{dport}", ckpt)
    v = None
    try:
        d.wait_event("link_connecting", timeout=30)
        # both MAVProxies listening before the vehicle's first heartbeat, so the plain one locks on it
        # before our first STATUSTEXT arrives
        assert _wait_line(plain, "link 1 down", 30) and _wait_line(target, "link 1 down", 30)
        v = vehicle(tlog, f"udpout:127.0.0.1:{dport}", "--speed", 8, "--start-delay", 0.3,
                    "--forward", f"udpout:127.0.0.1:{plain_port}",
                    "--forward", f"udpout:127.0.0.1:{target_port}")
        _wait_line(target, "AP: MDK: twin started", 30)
        _wait_line(plain, "Detected vehicle 1:191", 10)
        assert d.stop() == 0
    finally:
        d.kill()
        if v is not None:
            v.kill()
        for mp in (plain, target):
            mp.p.terminate()
            try:
                mp.p.wait(5)
            except subprocess.TimeoutExpired:
                mp.kill()
    shown = "\n".join(target.out + target.err)
    assert "AP: MDK: twin started" in shown, shown[-2000:]
    dropped = "\n".join(plain.out + plain.err)
    # the plain MAVProxy got our frames (it saw component 191) and locked onto the autopilot, but printed none
    assert "online system 1" in dropped and "Detected vehicle 1:191" in dropped, dropped[-2000:]
    assert "MDK:" not in dropped, dropped[-2000:]


def _router_conf_errors(text: str) -> list[str]:
    """mavlink-router's own rules (src/common/conf_file.cpp, ConfFile::_parse_file/_add_section/_add_config):
    comments are whole lines starting with '#' or ';', nothing may follow a section's ']', a section name
    has at most one single space, an option is key=value with both non-empty; values are taken verbatim,
    so an end-of-line '# ...' would become part of a numeric or enum value and fail to parse."""
    errors, section = [], None
    for n, raw in enumerate(text.splitlines(), 1):
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line[0] == "[":
            end = line.find("]")
            name = line[1:end]
            if end < 0 or end != len(line) - 1:
                errors.append(f"line {n}: characters after the section name: {raw!r}")
            elif name != name.strip() or "  " in name or name.count(" ") > 1:
                errors.append(f"line {n}: bad section name {name!r}")
            section = name
            continue
        key, eq, value = line.partition("=")
        if section is None or not eq or not key.strip() or not value.strip():
            errors.append(f"line {n}: not key = value inside a section: {raw!r}")
        elif "#" in value or ";" in value:
            errors.append(f"line {n}: end-of-line comment in a value: {raw!r}")
        elif key.strip().lower() == "mode" and value.strip().lower() not in ("normal", "server"):
            errors.append(f"line {n}: UdpEndpoint Mode must be Normal or Server: {raw!r}")
    return errors


def test_readme_mavlink_router_snippet_follows_its_config_syntax():
    readme = (ROOT / "README.md").read_text()
    deploy = readme.split("## Deploy on a companion board", 1)[1].split("\n## ", 1)[0]
    blocks = [b.split("```", 1)[0] for b in deploy.split("```ini\n")[1:]]
    assert blocks, "no ini block in the deploy section"
    for b in blocks:
        assert _router_conf_errors(b) == [], b
        assert "[UdpEndpoint mdk-mav]" in b and "Port = 14550" in b
    # the checker itself rejects what the README used to have
    assert _router_conf_errors("[UdpEndpoint mdk-mav]  # to mdk-mav\nMode = Normal\n")
    assert _router_conf_errors("[UdpEndpoint x]\nPort = 14550  # GCS\n")


def test_parts_in_process_evolution_events_reach_saver_stats_and_gcs(tmp_path):
    """The daemon's parts wired as `mdk-mav run` wires them, driven sample by sample with no link: every
    step reaches the stats and the GCS output, and accepted evolutions (StepResult.event) are saved by the
    saver thread every persist.save_every of them."""
    import torch

    from mdk_mav.config import Config
    from mdk_mav.daemon.run import Daemon
    from mdk_mav.model.checkpoint import default_model_path
    from mdk_mav.sources.tlog import iter_tlog
    from mdk_mav.state.assembly import StateAssembler

    if not default_model_path().exists():
        pytest.skip("bundled model not generated yet")
    torch.set_num_threads(1)
    cfg = Config().replace("persist", state_dir=str(tmp_path / "state"), save_every=1, max_drift=100.0)
    # inline (deterministic), a short fine-tune whenever C < 1 and the 1 s cooldown allows
    cfg = cfg.replace("evolution", gamma=1.0, cooldown_s=1.0, trigger_after_s=0.0, probation_s=0.0, steps=3,
                      background=False)
    handler, switch = signal.getsignal(signal.SIGTERM), sys.getswitchinterval()
    flight = mavgen.sample_flight(tmp_path / "f.tlog", duration_s=10)
    seed_reference(tmp_path / "state", flight, cfg)
    d = Daemon(cfg)
    # no process-wide side effects from the constructor: main() installs the signals, configure() the rest
    assert signal.getsignal(signal.SIGTERM) is handler and sys.getswitchinterval() == switch
    asm = StateAssembler(cfg.state, d.stage.rate_hz)
    samples = [s for t, m in iter_tlog(flight) for s in asm.push(t, m)]
    events = []
    for s in samples:
        r = d.stage.step(s, time.monotonic())
        events.append(r.event)
        assert d.gcs.last is r
    d.saver.maybe_save(force=True)
    accepted = events.count("accepted")
    assert accepted >= 2 and accepted == d.twin.counters["accepted"]
    assert d.stats.steps == len(samples) and d.stage.step_errors == 0
    assert d.saver.saves >= 2 and sorted((tmp_path / "state").glob("evolved-*.pt"))


# ---- no model of this vehicle: the generic twin live (issue 22 items 1, 2, 4) ----------------------------


def _motor_stop_flight(path: Path, rate_hz: float = 10.0, stop_s: float = 20.0, duration_s: float = 30.0,
                       ekf_at_s: float | None = 18.0) -> Path:
    """mavgen's smooth flight with motor 1's output at 1000 us from ``stop_s`` on (the others ~1500 us: a
    motor switched off in flight, as ArduPilot SITL's passthrough does) and the autopilot's CRITICAL
    "EKF variance" STATUSTEXT at ``ekf_at_s``."""
    recs = mavgen.flight_records(duration_s=duration_s, rate_hz=rate_hz, seed=4)
    t0 = recs[0][0]
    for t, m in recs:
        if m.get_type() == "SERVO_OUTPUT_RAW" and t - t0 >= stop_s:
            m.servo1_raw = 1000
    if ekf_at_s is not None:
        recs.append((t0 + ekf_at_s, mavgen.statustext("EKF variance", mavgen.mav.MAV_SEVERITY_CRITICAL)))
    return mavgen.write_tlog(path, sorted(recs, key=lambda r: r[0]))


def test_stage_runs_the_generic_twin_for_a_vehicle_the_bundled_model_cannot_run():
    """In process: the bundled model (no --model) and a hexa at link-up -> the generic twin for 6 motors, a
    NOTICE, samples stepped; the same with a named model stays idle (tests/test_frames.py). The autopilot's
    STATUSTEXT reaches the twin's alert policy through the health monitor."""
    import numpy as np

    from mdk_mav import config
    from mdk_mav.daemon.stage import TwinStage
    from mdk_mav.model import checkpoint
    from mdk_mav.state.series import Sample

    path = checkpoint.default_model_path()
    if not path.exists():
        pytest.skip("bundled model not generated yet")
    quad = checkpoint.load(path)
    alerts = []
    st = TwinStage(config.Config(), quad, lambda *a: None, model_name=str(path), vehicle_type=lambda: 13,
                   alert=lambda sev, text: alerts.append((sev, text)))
    st.on_link_up(0.0, True)
    assert st.idle is None and st.twin.model.kind == "generic" and st.twin.n_motors == 6
    assert "6" in st.generic and alerts == [(mavutil.mavlink.MAV_SEVERITY_NOTICE,
                                             "generic: not a twin of this vehicle")]
    assert st.twin.evolver is None and st.twin.cusum is None  # no evolution, no CUSUM: clear events only
    assert st.step(Sample(1.0, np.full(12, 0.5), True), 0.0) is not None
    st.on_message(mavgen.statustext("EKF variance", mavgen.mav.MAV_SEVERITY_CRITICAL), 0.0)
    assert [e.text for e in st.twin.alerts.autopilot] == ["EKF variance"]
    named = TwinStage(config.Config(), quad, lambda *a: None, model_name="base.pt", vehicle_type=lambda: 13)
    named.on_link_up(0.0, True)
    assert named.idle and named.twin.model.kind != "generic"


def test_daemon_without_a_model_of_this_vehicle_warns_on_a_motor_stop_with_the_autopilots_words(tmp_path):
    """A 10 Hz vehicle (the bundled model's grid is 30 Hz) whose motor 1 stops at 20 s, 2 s after its
    autopilot said "EKF variance": the daemon runs the generic twin at the link's rate (a NOTICE says it is
    not a twin of this vehicle), and the motor stop is a WARNING that cites the autopilot, over real UDP."""
    from mdk_mav.model import checkpoint

    if not checkpoint.default_model_path().exists():
        pytest.skip("bundled model not generated yet")
    tlog = _motor_stop_flight(tmp_path / "stop.tlog")
    run = fly(tmp_path, tlog, "generic_twin")
    rc, e, gcs, v = run.rc, run.event, run.gcs, run.v
    assert rc == 0
    assert e["rate_hz"] == pytest.approx(10.0, rel=0.02) and "below the bundled model" in e["why"]
    texts = [(s, t) for _, s, t in gcs.texts()]
    assert (mavutil.mavlink.MAV_SEVERITY_NOTICE, "MDK: generic: not a twin of this vehicle") in texts
    warn = [t for s, t in texts if s == WARNING and "motor 1" in t]
    assert warn and "stopped" in warn[0] and "EKF" in warn[0], texts
    assert len(warn[0].encode()) <= 50
    # no other WARNING: the bundled model's, before the rate verdict, was held and dropped (nor a "stall")
    assert [t for s, t in texts if s <= WARNING] == warn[:1], texts
    cmds = [c for c in v.events("out") if c["event"] == "command"]
    assert 512.0 in {c["command"] for c in cmds}  # MAV_CMD_REQUEST_MESSAGE (AUTOPILOT_VERSION)


def test_stage_compares_the_linked_vehicle_with_the_models_once_per_link_up():
    """The facts a link gives (HEARTBEAT, PARAM_VALUE, the firmware's STATUSTEXT) against the model's
    meta["vehicle"] (what `mdk-mav train` stores): FACTS_WAIT_S after link-up one NOTICE naming what
    differs; the same vehicle says nothing."""
    import copy

    from mdk_mav import config
    from mdk_mav.daemon.stage import FACTS_WAIT_S, TwinStage
    from mdk_mav.model import checkpoint

    if not checkpoint.default_model_path().exists():
        pytest.skip("bundled model not generated yet")
    model = checkpoint.load(checkpoint.default_model_path())
    model.meta["vehicle"] = {"autopilot": "ArduPilot", "firmware": "ArduCopter V4.1.3 (2fb939a1)",
                             "frame_class": 1, "frame_type": 1, "motors": 4, "hover_throttle": 0.38}
    from pymavlink.dialects.v20 import ardupilotmega as v2

    def rx(msg):  # through pymavlink's decoder, as the link delivers it (source ids set)
        return v2.MAVLink(None).decode(bytearray(mavgen.frame_bytes(msg)))

    for same in (True, False):
        alerts = []
        st = TwinStage(config.Config(), copy.deepcopy(model), lambda *a: None, model_name="m.pt",
                       vehicle_type=lambda: 2, alert=lambda sev, text, out=alerts: out.append((sev, text)))
        st.on_link_up(0.0, True)
        st.on_message(rx(mavgen.heartbeat()), 0.1)
        fw = "ArduCopter V4.1.3 (2fb939a1)" if same else "ArduCopter V4.5.5 (142aece2)"
        st.on_message(rx(mavgen.statustext(fw)), 0.2)
        params = (("FRAME_CLASS", 1.0), ("FRAME_TYPE", 1.0), ("MOT_THST_HOVER", 0.38 if same else 0.6))
        for name, value in params:
            st.on_message(rx(mavgen.mav.MAVLink_param_value_message(name.encode(), value, 9, 100, 0)), 0.3)
        st.on_tick(FACTS_WAIT_S - 0.1)
        assert alerts == []  # not before the facts had their time
        st.on_tick(FACTS_WAIT_S + 0.1)
        st.on_tick(FACTS_WAIT_S + 9.0)  # once per link-up
        assert st.facts.params["FRAME_CLASS"] == 1.0 and st.facts.msgs == [fw]
        if same:
            assert alerts == [] and st.vehicle_note is None
        else:
            assert alerts == [(mavutil.mavlink.MAV_SEVERITY_NOTICE,
                               "not the model's vehicle: firmware, hover throttle")], alerts
            assert "hover throttle 0.38 in the model, 0.6 in this vehicle" in st.vehicle_note
