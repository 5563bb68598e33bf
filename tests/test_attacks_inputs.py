"""Issue 23 case 5 (and the state-dir half of 6): bad config and bad inputs end in one line and exit 2,
fast, or in an error row of a fleet - never a MemoryError, a RecursionError, a traceback or a hang.

Each input is built here as the attack was (2026-12-23 probe); subprocess timeouts turn a hang into a
failure (they are not speed targets: a fixed run takes a few seconds)."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import mavgen
import pytest
from daemonkit import ROOT, cli, error_line

# 9 anchors of 9 aliases under a real key: 9^9 values once expanded, in 342 bytes (the probe: 407)
_L = "abcdefghi"
BOMB = ("link:\n  connect: [&a [" + ",".join(['"lol"'] * 9) + "], "
        + ", ".join(f"&{_L[k]} [" + ",".join([f"*{_L[k - 1]}"] * 9) + "]" for k in range(1, 9)) + "]\n")


def _cfg(tmp_path, text: str):
    p = tmp_path / "cfg.yaml"
    p.write_text(text)
    return p


@pytest.mark.parametrize("name,text,words", [
    ("alias_bomb", BOMB, "alias"),
    ("nested_5000", "link: " + "[" * 5000 + "\n", "nested"),
    ("port_5000_digits", 'link:\n  connect: "udpin:127.0.0.1:' + "9" * 5000 + '"\n', "link.connect"),
    ("extra_output_typo", 'gcs:\n  extra_output: "udpout:192.168..20:14551"\n', "gcs.extra_output"),
    ("sysid_5000_digits", "link:\n  sysid: " + "7" * 5000 + "\n", "config"),
    ("nul_in_state_dir", 'persist:\n  state_dir: "/tmp/a\\0b"\n', "persist.state_dir"),
    ("no_such_user", 'persist:\n  state_dir: "~nosuchuser4711/state"\n', "persist.state_dir"),
])
def test_bad_config_values_are_one_line_at_start(tmp_path, name, text, words):
    """Before: MemoryError after 30 s (bomb), RecursionError exit 1 (nesting), ValueError exit 1 (port),
    a start then UnicodeError at the first heartbeat (typo: a restart loop under systemd)."""
    p = _cfg(tmp_path, text)
    t0 = time.monotonic()
    r = cli("run", "--config", p, "--state-dir", tmp_path / "state", timeout=60, mem_mb=2048)
    line = error_line(r)
    assert words in line and len(line) < 400, line
    assert time.monotonic() - t0 < 60


def test_config_load_in_process_has_the_bounds(tmp_path):
    from mdk_mav import config
    from mdk_mav.errors import ConfigError

    with pytest.raises(ConfigError, match="anchor is used inside itself|nested|not valid"):
        config.load(_cfg(tmp_path, "link: &x {connect: [*x]}\n"))
    # a config with anchors that stays small still loads
    text = "link: {connect: &u 'udpin:127.0.0.1:14550'}\ngcs: {extra_output: *u}\n"
    cfg = config.load(_cfg(tmp_path, text))
    assert cfg.gcs.extra_output == cfg.link.connect


@pytest.mark.parametrize("cmd", ["replay", "train"])
def test_list_file_dev_zero_is_one_line(tmp_path, cmd):
    """Before: MemoryError (the list file was read whole)."""
    argv = [cmd, "@/dev/zero", "-o", tmp_path / ("out" if cmd == "replay" else "m.pt")]
    line = error_line(cli(*argv, timeout=60))
    assert "/dev/zero" in line and "list file" in line, line


def test_symlink_loop_in_a_fleet_directory_is_an_error_row(tmp_path):
    """Before: RuntimeError 'Symlink loop' out of sources.inputs.expand: the whole fleet aborted."""
    from mdk_mav.offline import fleet
    from mdk_mav.sources.inputs import expand

    d = tmp_path / "fleet"
    d.mkdir()
    mavgen.sample_flight(d / "a.tlog", duration_s=4)
    (d / "loop.tlog").symlink_to("loop.tlog")
    (d / "ab.tlog").symlink_to("ba.tlog")
    (d / "ba.tlog").symlink_to("ab.tlog")
    paths = expand([str(d)])
    assert sorted(p.name for p in paths) == ["a.tlog", "ab.tlog", "ba.tlog", "loop.tlog"]
    rows = {}
    for p in paths:
        why = fleet._unresolvable(p)
        if why is not None:
            rows[p.name] = fleet._path_error_row(p, p.stem, why)
    assert set(rows) == {"ab.tlog", "ba.tlog", "loop.tlog"}
    for r in rows.values():
        assert r["status"] == "error" and "symbolic links" in r["error"] and "\n" not in r["error"], r


def test_a_newline_in_a_file_name_stays_one_line(tmp_path):
    p = tmp_path / "evil\nmdk-mav: error: forged.tlog"
    p.write_bytes(b"\x00" * 64)
    line = error_line(cli("inspect", p, timeout=60))
    assert "forged" in line and "\\n" in line, line


def test_a_tlog_with_200_mb_of_zeros_after_it_stops_at_its_end(tmp_path):
    """An SD card after a power cut: a valid 10 s tlog, then 200 MB of zeros (a sparse file here, which
    reads as zeros). Before: ~1.5 s per MB in pymavlink's byte walk, `inspect` killed at 70 s."""
    p = mavgen.sample_flight(tmp_path / "cut.tlog", duration_s=10)
    good = p.stat().st_size
    with open(p, "r+b") as f:
        f.truncate(good + 200 * (1 << 20))
    r = cli("inspect", p, timeout=90)
    assert r.returncode == 0, r.stderr[-800:]
    assert "ATTITUDE" in r.stdout
    from mdk_mav.sources.tlog import iter_tlog

    st = iter_tlog(p)
    n = sum(1 for _ in st)
    assert n > 400 and st.zero_tail == 200 * (1 << 20)
    assert "zero bytes at the end" in st.damage_warning()


def test_a_raw_mavlink_capture_named_tlog_is_one_clear_line(tmp_path):
    """Before: "cannot open as a MAVLink log: 'NoneType' object has no attribute '_instance_field'"."""
    recs = mavgen.flight_records(duration_s=4)
    p = tmp_path / "capture.tlog"
    p.write_bytes(b"".join(mavgen.frame_bytes(m) for _, m in recs))
    for cmd in (["inspect", p], ["export-state", p, "-o", tmp_path / "s.csv"]):
        line = error_line(cli(*cmd, timeout=60))
        assert "raw stream capture" in line, line


# ------------------------------------------------------------------ 6. one daemon per state dir


def test_a_second_daemon_on_the_same_state_dir_is_refused(tmp_path):
    """Before: no lock - both ran, wrote the same checkpoint names and pruned each other's files."""
    from daemonkit import daemon, write_cfg
    from mavgen import free_udp_port

    cfg = write_cfg(tmp_path / "cfg.yaml", tmp_path / "state")
    first = daemon(cfg, f"udpin:127.0.0.1:{free_udp_port()}")
    try:
        first.wait_event("link_connecting", timeout=60)
        r = cli("run", "--config", cfg, "--connect", f"udpin:127.0.0.1:{free_udp_port()}", timeout=60)
        line = error_line(r)
        assert "in use by another" in line and str(first.p.pid) in line, line
    finally:
        assert first.stop() == 0
    # the lock goes with the process: a restart after the first one stopped (or was killed) starts
    from mdk_mav.daemon.persist import StateLock

    StateLock(tmp_path / "state").release()


def test_audit_log_is_rotated_and_not_read_on_each_save(tmp_path, monkeypatch):
    """Before: audit.jsonl grew without end and was read whole on every save (_recent_saves)."""
    import json

    from mdk_mav.config import Config
    from mdk_mav.daemon import persist, saver
    from mdk_mav.model import baselines

    state = tmp_path / "state"
    store = persist.CheckpointStore(state)
    old = {"unix": time.time() - 60, "event": "saved", "path": "evolved-000001.pt"}
    (state / persist.AUDIT).write_text(json.dumps(old) + "\n")
    monkeypatch.setattr(persist, "AUDIT_MAX_BYTES", 4096)
    monkeypatch.setattr(saver, "AUDIT_MAX_BYTES", 4096)
    s = saver.Saver(Config(), store, type("T", (), {"model": baselines.Persistence(), "counters": {}})())
    assert len(s._recent_saves()) == 1  # read once, at start
    opened = []
    real_open = open

    def spy(path, *a, **kw):
        opened.append((str(path), a[0] if a else kw.get("mode", "r")))
        return real_open(path, *a, **kw)

    monkeypatch.setattr("builtins.open", spy)
    for k in range(200):
        s._hold("drift bound", drift=1.5, k=k)
    assert all(mode == "a" for p, mode in opened if p.endswith(persist.AUDIT)), set(opened)
    assert len(s._recent_saves()) == 1
    sizes = [p.stat().st_size for p in state.glob("audit.jsonl*")]
    assert sorted(p.name for p in state.glob("audit.jsonl*")) == ["audit.jsonl", "audit.jsonl.1"]
    assert max(sizes) <= 4096 + 200


# ------------------------------------------------------------------ 6. fleet workers die with their parent


def _children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
                if int(fields[1]) == pid:
                    out.append(int(d))
            except (OSError, IndexError, ValueError):
                pass
    return out


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode("utf-8", "replace")
    except OSError:
        return ""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_killing_replay_jobs_leaves_no_worker_behind(tmp_path):
    """Before: after kill -9 of `replay DIR --jobs 2` both workers replayed on as orphans (600 s+)."""
    import signal

    d = tmp_path / "fleet"
    d.mkdir()
    for name in ("train_nominal", "val_nominal"):  # flights that keep a worker busy for a while
        (d / f"{name}.tlog").symlink_to(ROOT / "tlogs" / f"{name}.tlog")
    p = subprocess.Popen([sys.executable, "-m", "mdk_mav", "replay", str(d), "--jobs", "2", "-q", "--no-plot",
                          "-o", str(tmp_path / "out")], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                         cwd=str(ROOT))
    workers: list[int] = []
    try:
        end = time.monotonic() + 90
        while time.monotonic() < end and len(workers) < 2:
            workers = [c for c in _children(p.pid) if "spawn_main" in _cmdline(c)]
            time.sleep(0.2)
        assert len(workers) == 2, "the workers did not start"
        time.sleep(1.0)  # into their initializer and their first flight
        p.send_signal(signal.SIGKILL)
        p.wait(10)
        end = time.monotonic() + 15
        while time.monotonic() < end and any(os.path.exists(f"/proc/{w}") and _cmdline(w) for w in workers):
            time.sleep(0.2)
        alive = [w for w in workers if os.path.exists(f"/proc/{w}") and _cmdline(w)]
        assert not alive, f"workers {alive} outlived their parent"
    finally:
        if p.poll() is None:
            p.kill()
        for w in workers:
            try:
                os.kill(w, signal.SIGKILL)
            except OSError:
                pass
