"""`mdk-mav replay --realtime`: the annotated log streamed to a real UDP listener by a real subprocess,
paced on the tlog timestamps; the pacing maths hand-checked; bad links and Ctrl-C."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink2

from mdk_mav import cli
from mdk_mav.offline.realtime import StreamStats, format_stream_line, pace_offsets, stream_records
from mdk_mav.sinks import annotate
from mdk_mav.sinks.annotate import Record

ROOT = Path(__file__).resolve().parents[1]
SAMPLE = ROOT / "tlogs" / "sample_short.tlog"
needs_sample = pytest.mark.skipif(not SAMPLE.is_file(), reason="tlogs/sample_short.tlog missing")


class Listener:
    """A GCS stand-in: a raw UDP socket on 127.0.0.1 (bound to a free port, so no race for it) and
    pymavlink's parser, in a thread; records (monotonic arrival time, message)."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4 << 20)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.mav = mavlink2.MAVLink(None)
        self.mav.robust_parsing = True
        self.got: list[tuple[float, object]] = []
        self.datagrams = 0
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def _run(self):
        while not self._stop.is_set():
            try:
                data = self.sock.recv(65535)
            except TimeoutError:
                continue
            now = time.monotonic()
            self.datagrams += 1
            for m in self.mav.parse_buffer(data) or []:
                self.got.append((now, m))

    def close(self):
        self._stop.set()
        self._th.join(2)
        self.sock.close()


def _mdk(*argv) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "mdk_mav", "replay", *map(str, argv)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


# ---------------------------------------------------------------------------------------------- pacing


def test_pace_offsets_hand_checked():
    t = [10_000_000, 10_000_000, 10_500_000, 11_000_000, 31_000_000, 30_000_000, 30_250_000]
    # intervals 0, 0.5, 0.5, 20 (a gap), -1 (clock step back -> 0), 0.25
    np.testing.assert_allclose(pace_offsets(t), [0, 0, 0.5, 1.0, 21.0, 21.0, 21.25])
    np.testing.assert_allclose(pace_offsets(t, speed=2.0, max_gap_s=5.0), [0, 0, 0.25, 0.5, 3.0, 3.0, 3.125])
    assert len(pace_offsets([])) == 0


class FakeClock:
    """Simulated monotonic time: sleep advances it; each write costs ``cost`` seconds."""

    def __init__(self, cost: float = 0.0):
        self.now, self.cost, self.sent = 100.0, cost, []

    def clock(self):
        return self.now

    def sleep(self, s):
        assert s > 0
        self.now += s

    def write(self, b):
        self.sent.append((self.now, b))
        self.now += self.cost


def test_stream_schedule_does_not_drift_and_skips_junk():
    recs = [Record(1_000_000 + 100_000 * i, bytes([i]), "orig") for i in range(50)]
    recs.insert(10, Record(recs[9].t_us, b"\x00garbage", "junk"))
    fc = FakeClock(cost=0.003)  # each send takes 3 ms: sleeping the 50 ms intervals would drift 0.15 s
    st = stream_records(fc, recs, speed=2.0, clock=fc.clock, sleep=fc.sleep)
    assert st.sent == st.total == 50 and not st.interrupted
    assert [b for _, b in fc.sent] == [bytes([i]) for i in range(50)]
    times = np.array([t for t, _ in fc.sent]) - 100.0
    np.testing.assert_allclose(times, 0.05 * np.arange(50), atol=1e-9)  # every frame exactly on its slot
    assert st.log_s == pytest.approx(4.9)


def test_stream_late_frame_catches_up_and_ctrl_c_stops():
    recs = [Record(100_000 * i, bytes([i]), "twin" if i % 2 else "orig") for i in range(20)]
    fc = FakeClock()
    seen = []

    def write(b):
        if b == bytes([5]):
            fc.now += 0.35  # a stall: frames 6..8 are late and go out at once, 9 is on time again
        if b == bytes([12]):
            raise KeyboardInterrupt
        seen.append(b)
        fc.sent.append((fc.now, b))

    fc.write = write
    st = stream_records(fc, recs, clock=fc.clock, sleep=fc.sleep)
    assert st.interrupted and st.sent == 12 and st.twin == 6 and st.total == 20
    t = {b[0]: tt - 100.0 for tt, b in fc.sent}
    assert t[6] == t[7] == t[8] == pytest.approx(0.85) and t[9] == pytest.approx(0.9)
    assert st.late_s == pytest.approx(0.25)
    line = format_stream_line(st, "udpout:127.0.0.1:1", 1.0)
    assert "stopped by Ctrl-C after 12 of 20 frames (6 from the twin)" in line


def test_format_stream_line():
    st = StreamStats(sent=9, twin=2, total=9, wall_s=3.04, log_s=60.0)
    assert format_stream_line(st, "udpout:h:1", 20) == \
        "realtime: sent 9 frames (2 from the twin) to udpout:h:1 in 3.0 s wall (60.0 s of flight at x20)"


# ---------------------------------------------------------------------------------- real subprocess


@needs_sample
def test_realtime_stream_reaches_a_udp_gcs_at_the_logs_pace(tmp_path):
    speed = 20.0
    frames = annotate.read_frames(SAMPLE)
    ts = [r.t_us for r in frames if r.kind == "orig"]
    expected = (ts[-1] - ts[0]) * 1e-6 / speed  # no gap over 5 s in the sample: nothing is cut
    gcs = Listener()
    try:
        p = _mdk(SAMPLE, "--realtime", "--speed", speed, "--gcs", f"udpout:127.0.0.1:{gcs.port}",
                 "-o", tmp_path / "out", "--no-plot")
        out, err = p.communicate(timeout=120)
        time.sleep(0.3)  # the last datagrams
    finally:
        gcs.close()
    assert p.returncode == 0, err
    assert (tmp_path / "out" / "annotated.tlog").is_file() and (tmp_path / "out" / "summary.json").is_file()
    last = out.strip().splitlines()[-1]
    assert last.startswith("realtime: sent ") and f"to udpout:127.0.0.1:{gcs.port}" in last, out
    sent = int(last.split()[2])
    assert sent == sum(r.kind != "junk" for r in frames) + int(last.split("(")[1].split()[0])

    msgs = [m for _, m in gcs.got]
    sysid = annotate.vehicle_sysid(frames)
    kinds = Counter((m.get_type(), m.get_srcSystem(), m.get_srcComponent()) for m in msgs)
    assert sum(n for (k, s, _), n in kinds.items() if k == "ATTITUDE" and s == sysid) > 100
    cred = [m.value for m in msgs if m.get_type() == "NAMED_VALUE_FLOAT" and m.name == "MDK_CRED"
            and (m.get_srcSystem(), m.get_srcComponent()) == (sysid, annotate.COMPID_TWIN)]
    assert len(cred) > 20 and all(0.0 <= c <= 1.0 for c in cred)
    assert gcs.datagrams >= 0.9 * sent  # one frame per datagram; loopback UDP may drop some when loaded
    # pacing: first to last datagram ~ the log's span / speed (loose: a check of pacing, not a benchmark)
    span = gcs.got[-1][0] - gcs.got[0][0]
    assert 0.5 * expected < span < 3.0 * expected, (span, expected)
    # ... and spread over that span, not a burst at the end
    arrive = np.array([t for t, _ in gcs.got]) - gcs.got[0][0]
    assert 0.25 * span < np.median(arrive) < 0.75 * span, (np.median(arrive), span, expected)


class Run:
    """The CLI in a subprocess; stdout lines collected by a thread with their arrival time, so a test
    can wait for a line with a timeout; stderr to a file (its JSON log lines must never fill a pipe)."""

    def __init__(self, tmp_path, *argv):
        import queue

        self.err = tmp_path / "stderr.txt"
        # SIGINT as a terminal leaves it: a pytest started in the background (`cmd &`) ignores it, and
        # Python keeps an inherited SIG_IGN, so the Ctrl-C tests failed there (2026-12-23)
        self.p = subprocess.Popen([sys.executable, "-m", "mdk_mav", "replay", *map(str, argv)], cwd=ROOT,
                                  stdout=subprocess.PIPE, stderr=open(self.err, "w"), text=True,
                                  env={**os.environ, "PYTHONUNBUFFERED": "1"},
                                  preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.p.stdout:
            self._q.put((time.monotonic(), line.rstrip("\n")))
        self._q.put((time.monotonic(), None))

    def wait_line(self, prefix: str, timeout: float) -> float | None:
        """Arrival time of the first stdout line starting with ``prefix`` (None: EOF or timeout)."""
        import queue

        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                t, line = self._q.get(timeout=left)
            except queue.Empty:
                return None
            if line is None:
                return None
            self.lines.append(line)
            if line.startswith(prefix):
                return t
        return None

    def stderr(self) -> str:
        return self.err.read_text()[-3000:]

    def finish(self, timeout: float) -> int:
        rc = self.p.wait(timeout=timeout)
        self.wait_line("\0", 5)  # drain the rest
        return rc

    def kill(self):
        if self.p.poll() is None:
            self.p.kill()


def _wait_for(pred, timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.05)
    return False


# Generous bounds: a loaded 2-core box starts torch slowly and tears it down slowly (the interpreter's exit
# alone took 1-4 s at load 6, measured); the stop itself - SIGINT to the summary line - is what is prompt.
START_S, LINE_S, EXIT_S = 180, 5, 60


@needs_sample
def test_ctrl_c_stops_cleanly_with_a_summary_line(tmp_path):
    """SIGINT while streaming: the stream stops between frames (sleeps are sliced, a flag is checked), the
    summary line comes at once and the process exits 0."""
    gcs = Listener()
    r = Run(tmp_path, SAMPLE, "--realtime", "--gcs", f"udpout:127.0.0.1:{gcs.port}", "-o", "-", "--no-evolve")
    try:
        assert r.wait_line("realtime: streaming", START_S), (r.lines, r.stderr())
        assert _wait_for(lambda: len(gcs.got) >= 20, 60), "no frames reached the listener"
        r.p.send_signal(signal.SIGINT)
        t_sig = time.monotonic()
        t_line = r.wait_line("realtime: stopped by Ctrl-C after ", 30)
        assert t_line is not None, (r.lines, r.stderr())
        rc = r.finish(EXIT_S)
    finally:
        r.kill()
        gcs.close()
    assert rc == 0, r.stderr()
    assert "Traceback" not in r.stderr()
    print(f"SIGINT->line {t_line - t_sig:.2f} s, exit {time.monotonic() - t_sig:.2f} s")
    assert t_line - t_sig < LINE_S, t_line - t_sig  # not the ~55 s of flight left to stream
    assert not any("twin, frozen" in x for x in r.lines)  # -o -: no offline table, no files


@needs_sample
def test_ctrl_c_during_the_precompute_stops_with_a_summary_line(tmp_path):
    """SIGINT while the evolving twin is still being precomputed (after its first fine-tune is logged):
    a summary line saying nothing was sent, exit 130, no traceback."""
    gcs = Listener()
    flight = ROOT / "tlogs" / "fault_motor.tlog"  # 9 fine-tunes over 150 s: the precompute takes a while
    r = Run(tmp_path, flight, "--realtime", "--gcs", f"udpout:127.0.0.1:{gcs.port}", "-o", "-")
    try:
        assert _wait_for(lambda: '"event": "evolution"' in r.stderr() or r.p.poll() is not None, START_S)
        assert r.p.poll() is None, r.stderr()
        r.p.send_signal(signal.SIGINT)
        t_sig = time.monotonic()
        t_line = r.wait_line("realtime: stopped by Ctrl-C during the precompute", 30)
        assert t_line is not None, (r.lines, r.stderr())
        rc = r.finish(EXIT_S)
    finally:
        r.kill()
        gcs.close()
    assert rc == 130, r.stderr()
    assert "Traceback" not in r.stderr()
    print(f"SIGINT->line {t_line - t_sig:.2f} s, exit {time.monotonic() - t_sig:.2f} s")
    assert t_line - t_sig < LINE_S, t_line - t_sig
    assert not any(x.startswith("realtime: streaming") for x in r.lines) and not gcs.got


def test_stop_flag_ends_a_long_sleep_promptly():
    """A stop while the sender waits for a frame due in 30 s: it looks at the flag every slice."""
    import threading

    recs = [Record(0, b"a", "orig"), Record(30_000_000, b"b", "orig")]
    sent = []
    stop = threading.Event()
    threading.Timer(0.2, stop.set).start()
    t0 = time.monotonic()
    st = stream_records(SimpleConn(sent), recs, stop=stop)
    assert time.monotonic() - t0 < 2.0
    assert st.interrupted and st.sent == 1 and sent == [b"a"]


class SimpleConn:
    def __init__(self, sent):
        self.sent = sent

    def write(self, b):
        self.sent.append(b)


def test_bad_link_is_one_line_exit_2(tmp_path, capsys):
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind(("127.0.0.1", 0))
    port = busy.getsockname()[1]
    cases = [
        (["--gcs", "bogus"], "unsupported connection URL"),
        (["--gcs", "udpout:127.0.0.1:99999"], "bad address"),
        (["--gcs", "udpout:no-such-host.invalid:14550"], "cannot resolve host"),
        (["--gcs", f"udpin:127.0.0.1:{port}"], "address already in use"),
        (["--speed", "0"], "--speed"),
    ]
    try:
        for extra, text in cases:
            rc = cli.main(["replay", str(SAMPLE), "--realtime", "-o", str(tmp_path / "o"), *extra])
            err = capsys.readouterr().err
            assert rc == 2 and text in err and len(err.strip().splitlines()) == 1, (extra, err)
        assert not (tmp_path / "o").exists()  # the link is checked before any work
    finally:
        busy.close()
    rc = cli.main(["replay", str(SAMPLE), "--speed", "2"])
    err = capsys.readouterr().err
    assert rc == 2 and "only with --realtime" in err
