"""The daemon tests' shared pieces: the daemon and the fake vehicle as real subprocesses, a GCS listener
on a real UDP socket, a config writer (tests/test_daemon.py, test_hostile.py, test_frames.py use them)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from pymavlink import mavutil

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TLOGS = ROOT / "tlogs"


class Gcs:
    """A GCS-side listener: collects (wall time, message) from a udpin socket in a thread."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}")
        self.msgs: list[tuple[float, object]] = []
        self._stop = False
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self):
        while not self._stop:
            m = self.conn.recv_match(blocking=True, timeout=0.1)
            if m is not None and m.get_type() in ("NAMED_VALUE_FLOAT", "STATUSTEXT", "HEARTBEAT"):
                self.msgs.append((time.time(), m))

    def close(self):
        self._stop = True
        self._th.join(2)
        self.conn.close()

    def named(self, name="MDK_CRED"):
        return [(t, m) for t, m in self.msgs if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == name]

    def texts(self):
        return [(t, m.severity, m.text) for t, m in self.msgs if m.get_type() == "STATUSTEXT"]


class Proc:
    """A subprocess whose stdout/stderr lines are collected by threads."""

    def __init__(self, argv, env=None):
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                  env=env, cwd=str(ROOT))
        self.out: list[str] = []
        self.err: list[str] = []
        for stream, sink in ((self.p.stdout, self.out), (self.p.stderr, self.err)):
            threading.Thread(target=self._pump, args=(stream, sink), daemon=True).start()

    @staticmethod
    def _pump(stream, sink):
        for line in stream:
            sink.append(line.rstrip("\n"))

    def events(self, which="err") -> list[dict]:
        out = []
        for line in list(self.err if which == "err" else self.out):
            try:
                out.append(json.loads(line))
            except ValueError:
                pass
        return out

    def wait_event(self, name, timeout=20.0, which="err", **match) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for e in self.events(which):
                if e.get("event") == name and all(e.get(k) == v for k, v in match.items()):
                    return e
            if self.p.poll() is not None and which == "err":
                time.sleep(0.2)  # let the pump threads drain
                for e in self.events(which):
                    if e.get("event") == name:
                        return e
                break
            time.sleep(0.05)
        raise AssertionError(f"no {name} event; stderr tail: {self.err[-15:]}; stdout tail: {self.out[-5:]}")

    def stop(self, sig=signal.SIGTERM, timeout=20.0) -> int:
        if self.p.poll() is None:
            self.p.send_signal(sig)
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            self.p.kill()
            self.p.wait()
            raise

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()
            self.p.wait()


def write_cfg(path: Path, state_dir: Path, **sections) -> Path:
    import yaml

    data = {
        "link": {"stale_s": 1.0, "heartbeat_timeout_s": 10.0, "retry_backoff_s": [0.3, 1.0]},
        "log": {"json": "always", "stats_every_s": 2.0},
        "persist": {"state_dir": str(state_dir)},
    }
    for k, v in sections.items():
        data.setdefault(k, {}).update(v)
    path.write_text(yaml.safe_dump(data))
    return path


def daemon(cfg: Path, connect: str, model: Path | None = None, extra=(), env=None) -> Proc:
    argv = [sys.executable, "-m", "mdk_mav", "run", "--config", str(cfg), "--connect", connect]
    if model is not None:
        argv += ["--model", str(model)]
    e = dict(os.environ, PYTHONUNBUFFERED="1", MAVLINK20="1")
    e.update(env or {})
    return Proc(argv + list(extra), env=e)


def vehicle(tlog: Path, connect: str, *args) -> Proc:
    argv = [sys.executable, str(HERE / "fake_vehicle.py"), str(tlog), "--connect", connect, *map(str, args)]
    return Proc(argv, env=dict(os.environ, PYTHONUNBUFFERED="1", MAVLINK20="1"))


def fly(tmp_path: Path, tlog: Path, event: str, *, model: Path | None = None, speed: float = 2,
        done_timeout: float = 40.0, settle_s: float = 1.0):
    """One daemon, one fake vehicle streaming ``tlog`` to it over real UDP and a GCS on its extra output:
    waits for link-up and the daemon's ``event``, lets the flight end, stops the daemon with SIGTERM.
    Returns a namespace: rc (the daemon's exit code), event (the awaited one), gcs (closed, its messages
    kept), d and v (the daemon's and the vehicle's Proc, their events readable)."""
    import types

    from mavgen import free_udp_port

    port, gport = free_udp_port(), free_udp_port()
    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state",
                    gcs={"extra_output": f"udpout:127.0.0.1:{gport}"})
    gcs = Gcs(gport)
    d = daemon(cfg, f"udpin:127.0.0.1:{port}", model)
    v = None
    try:
        d.wait_event("link_connecting", timeout=30)
        v = vehicle(tlog, f"udpout:127.0.0.1:{port}", "--speed", speed, "--start-delay", 0.3)
        d.wait_event("link_up", timeout=15)
        e = d.wait_event(event, timeout=20)
        v.wait_event("done", which="out", timeout=done_timeout)
        time.sleep(settle_s)
        rc = d.stop()
    finally:
        d.kill()
        if v is not None:
            v.kill()
        gcs.close()
    return types.SimpleNamespace(rc=rc, event=e, gcs=gcs, d=d, v=v)


def seed_reference(state_dir: Path, tlog: Path, cfg) -> Path:
    """The saver's reference set from a nominal flight, as `mdk-mav export-state ... -o x.npz` writes it."""
    import numpy as np

    from mdk_mav.state.logs import assemble_log

    t, X, seg = assemble_log(tlog, cfg.state).concat()
    state_dir.mkdir(parents=True, exist_ok=True)
    np.savez(state_dir / "reference.npz", t=t, X=X, segment=seg)
    return state_dir / "reference.npz"


def cli(*argv, timeout: float = 60.0, env=None, mem_mb: int | None = None) -> subprocess.CompletedProcess:
    """``python -m mdk_mav ARGV`` as a user runs it; TimeoutExpired past ``timeout`` (a hang is a failure).
    ``mem_mb`` caps the child's address space: an input that makes it allocate without bound (an alias
    bomb) then fails fast as a MemoryError instead of taking the test machine's memory."""
    e = dict(os.environ, PYTHONUNBUFFERED="1")
    e.update(env or {})

    def cap():
        import resource

        n = mem_mb << 20
        resource.setrlimit(resource.RLIMIT_AS, (n, n))

    return subprocess.run([sys.executable, "-m", "mdk_mav", *map(str, argv)], capture_output=True, text=True,
                          timeout=timeout, cwd=str(ROOT), env=e, preexec_fn=cap if mem_mb else None)


def error_line(r: subprocess.CompletedProcess) -> str:
    """The one error line of a refused command: exit 2, exactly one non-log line on stderr, no traceback."""
    lines = [x for x in r.stderr.splitlines() if x.strip() and not x.startswith("{")]
    assert r.returncode == 2, (r.returncode, r.stderr[-1500:])
    assert len(lines) == 1 and lines[0].startswith("mdk-mav: error: "), r.stderr[-1500:]
    return lines[0]


# ---- in-process pieces, for the short attack tests (tests/test_attacks_*.py) --------------------------
#
# The daemon as a thread of the test process (the real Daemon and its parts, real UDP sockets on
# 127.0.0.1), its log events captured; the vehicle as a thread playing a tlog (fake_vehicle.main). They save
# the 3-5 s a subprocess spends importing torch, and let an attacker react to each frame the vehicle sends.


class _Capture:
    """Every structlog event (after the level is added) also lands in ``events``, while installed."""

    def __init__(self):
        self.events: list[dict] = []

    def __call__(self, _logger, _method, event_dict):
        self.events.append(dict(event_dict))
        return event_dict

    def __enter__(self):
        import structlog

        self._old = structlog.get_config()["processors"]
        structlog.configure(processors=[self._old[0], self, *self._old[1:]])
        return self

    def __exit__(self, *exc):
        import structlog

        structlog.configure(processors=self._old)


def wait_for(events: list[dict], name: str, timeout: float = 20.0, where=None, **match) -> dict:
    """The first event ``name`` whose keys equal ``match`` (and for which ``where(event)`` is true)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        for e in list(events):
            if e.get("event") == name and all(e.get(k) == v for k, v in match.items()) \
                    and (where is None or where(e)):
                return e
        time.sleep(0.02)
    raise AssertionError(f"no {name} event {match or ''}; last: {[e.get('event') for e in events[-12:]]}")


class LiveDaemon:
    """``mdk-mav run`` in a thread of this process: ``with LiveDaemon(cfg_path, connect, model) as d:``;
    ``d.events`` (log events), ``d.wait_event``, ``d.stats()`` (the last stats line), ``d.daemon``."""

    def __init__(self, cfg_path: Path, connect: str, model: Path | None = None, **changes):
        from mdk_mav import config
        from mdk_mav.daemon.run import Daemon
        from mdk_mav.daemon.signals import Stop

        cfg = config.load(cfg_path).replace("link", connect=connect)
        for section, keys in changes.items():
            cfg = cfg.replace(section, **keys)
        self.cap = _Capture().__enter__()
        self.events = self.cap.events
        self._stop = Stop()
        try:
            self.daemon = Daemon(cfg, model_path=str(model) if model else None, stop=self._stop)
        except BaseException:
            self.cap.__exit__()
            raise
        self.rc = None
        self._th = threading.Thread(target=self._run, name="mdk-daemon-test", daemon=True)
        self._th.start()

    def _run(self):
        self.rc = self.daemon.run()

    def wait_event(self, name: str, timeout: float = 20.0, where=None, **match) -> dict:
        return wait_for(self.events, name, timeout, where, **match)

    def stats(self) -> dict:
        return [e for e in self.events if e.get("event") == "stats"][-1]

    def stop(self, timeout: float = 30.0) -> int:
        self._stop()
        self._th.join(timeout)
        self.cap.__exit__()
        assert not self._th.is_alive(), "the daemon thread did not stop"
        return self.rc

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        if self._th.is_alive():
            self.stop()


class VehicleThread:
    """fake_vehicle.py in a thread: ``VehicleThread(tlog, "udpout:127.0.0.1:PORT", "--speed", 4, ...,
    on_frame=fn)``; ``events`` as the script prints them (with a wall time), ``wait_event``, ``stop``."""

    def __init__(self, tlog: Path, connect: str, *args, on_frame=None):
        import fake_vehicle

        self.events: list[dict] = []
        self.hooks = fake_vehicle.Hooks(self.events, on_frame)
        argv = [str(tlog), "--connect", connect, *map(str, args)]
        self._th = threading.Thread(target=fake_vehicle.main, args=(argv, self.hooks),
                                    name="mdk-vehicle-test", daemon=True)
        self._th.start()

    def wait_event(self, name: str, timeout: float = 30.0, **match) -> dict:
        return wait_for(self.events, name, timeout, **match)

    def stop(self) -> None:
        self.hooks.stop = True
        self._th.join(10)
