"""Logging: nothing configured at import, plain numbers in both renderers, short lines that leave tqdm bars
intact on a real pseudo-terminal, JSON lines off a terminal."""

from __future__ import annotations

import fcntl
import json
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
import time

import numpy as np

from mdk_mav import log


def test_importing_the_package_configures_nothing():
    code = ("import structlog, mdk_mav, mdk_mav.log, mdk_mav.cli, mdk_mav.config\n"
            "import mdk_mav.state.assembly, mdk_mav.sources.tlog, mdk_mav.sim.flight\n"
            "mdk_mav.cli.build_parser()\n"
            "import os, sys\n"
            "print(structlog.is_configured(), 'MAVLINK20' in os.environ, sys.getswitchinterval())")
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK20"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, env=env)
    assert out.stdout.split() == ["False", "False", "0.005"]  # CPython's default switch interval


def _capture(capsys, json_mode: str, **kw) -> str:
    log.setup("info", json_mode)
    try:
        log.get("t").info("thing", **kw)
        return capsys.readouterr().err
    finally:
        log.setup("info", "auto")


def test_numpy_values_render_as_plain_numbers(capsys):
    kw = {"realtime_factor": np.float64(7.3312), "n": np.int64(3), "v": np.array([0.5, 1.0]),
          "nested": {"a": np.float32(0.25)}, "ok": np.bool_(True)}
    line = json.loads(_capture(capsys, "always", **kw))
    assert line["realtime_factor"] == 7.3312 and line["n"] == 3 and line["v"] == [0.5, 1.0]
    assert line["nested"] == {"a": 0.25} and line["ok"] is True and line["event"] == "thing"
    assert line["level"] == "info" and line["timestamp"].endswith("Z")
    text = _capture(capsys, "never", **kw)
    assert "np." not in text and "array(" not in text
    assert re.fullmatch(r"\d\d:\d\d:\d\d INFO  thing realtime_factor=7.331 n=3 v=\[0.5, 1\] "
                        r"nested=\{a: 0.25\} ok=true\n", text), text


def test_compact_lines_quote_text_and_keep_large_numbers_readable(capsys):
    text = _capture(capsys, "never", path="a b.tlog", url="udpin:0.0.0.0:14550", missing=None,
                    t=np.float64(1716000000.3), lr=0.00102345)
    assert text.split(" ", 1)[1] == ("INFO  thing path='a b.tlog' url=udpin:0.0.0.0:14550 missing=null "
                                     "t=1716000000.3 lr=0.001023\n")


CHILD = r"""
import time
from mdk_mav import process, log
process.configure()
from tqdm import tqdm
bar = tqdm(total=10, desc="work", leave=False)
for k in range(10):
    bar.update(1)
    if k == 4:
        log.get("t").info("halfway", k=k, rate=1 / 3)
    time.sleep(0.02)
bar.close()
log.get("t").info("done")
"""


def _run_on_pty(code: str) -> str:
    pid, fd = pty.fork()
    if pid == 0:  # the child: stdout and stderr are the terminal, 24 x 100 (a fresh pty is 0 x 0)
        fcntl.ioctl(0, termios.TIOCSWINSZ, struct.pack("HHHH", 24, 100, 0, 0))
        os.execv(sys.executable, [sys.executable, "-c", code])
    out = b""
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        r, _, _ = select.select([fd], [], [], 1.0)
        if not r:
            continue
        try:
            chunk = os.read(fd, 4096)
        except OSError:  # EIO: the child closed the terminal
            break
        if not chunk:
            break
        out += chunk
    os.waitpid(pid, 0)
    os.close(fd)
    return out.decode()


def test_log_lines_on_a_terminal_keep_the_progress_bar_intact():
    text = _run_on_pty(CHILD)
    assert "work:" in text, text  # the bar was drawn
    # tqdm clears the bar with \r before the line and redraws it after: split the screen writes on
    # \r and \n, and the log line must be one piece of its own, not glued onto a bar's text
    pieces = [p.strip() for p in re.split(r"[\r\n]", text) if p.strip()]
    half = [p for p in pieces if "halfway" in p]
    assert len(half) == 1 and re.fullmatch(r"\d\d:\d\d:\d\d INFO  halfway k=4 rate=0.3333", half[0]), pieces
    assert any(re.fullmatch(r"\d\d:\d\d:\d\d INFO  done", p) for p in pieces), pieces
    # the bar is drawn again after the line
    i = pieces.index(half[0])
    assert any(p.startswith("work:") for p in pieces[i + 1:]), pieces


def test_off_a_terminal_every_line_is_json():
    r = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=60)
    lines = [json.loads(ln) for ln in r.stderr.splitlines() if ln.startswith("{")]
    assert [d["event"] for d in lines] == ["halfway", "done"] and lines[0]["rate"] == 1 / 3
