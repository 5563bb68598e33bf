"""Inputs that are not log files (issue 14, points 7-8): a FIFO, a device, a directory, a huge all-zero file.
Every command that takes a log answers with one line and exit 2, and never blocks or reads on and on."""

from __future__ import annotations

import os
import subprocess

import pytest

COMMANDS = (["inspect"], ["export-state", "-o", "{tmp}/x.csv"], ["replay", "-o", "{tmp}/out"],
            ["train", "-o", "{tmp}/m.pt"])


def _run(exe, argv, tmp_path) -> subprocess.CompletedProcess:
    # the timeout is a hang guard (a FIFO's open() blocks forever), not a speed target
    return subprocess.run([str(exe), *[a.format(tmp=tmp_path) for a in argv]], capture_output=True, text=True,
                          timeout=60, stdin=subprocess.DEVNULL)


@pytest.mark.parametrize("cmd", COMMANDS, ids=lambda c: c[0])
def test_fifo_device_and_directory_are_one_line_exit_2(tmp_path, mdk_mav_exe, cmd):
    fifo = tmp_path / "pipe.tlog"
    os.mkfifo(fifo)
    # replay and train take directories (a fleet, sources.inputs): one with no log in it is the error;
    # inspect and export-state take one file, so any directory is
    empty = tmp_path / "empty"
    empty.mkdir()
    for path, what in ((fifo, "FIFO"), ("/dev/zero", "device"), (empty, "directory")):
        r = _run(mdk_mav_exe, [cmd[0], str(path), *cmd[1:]], tmp_path)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and what in lines[0], (path, r.stderr)
        assert "Traceback" not in r.stderr


def test_a_huge_all_zero_tlog_is_refused_without_reading_it_all(tmp_path, mdk_mav_exe):
    p = tmp_path / "sparse.tlog"
    with open(p, "wb") as f:
        f.truncate(200 << 20)  # 200 MB of zeros, sparse on disk
    for cmd in COMMANDS:
        r = _run(mdk_mav_exe, [cmd[0], str(p), *cmd[1:]], tmp_path)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1 and "no MAVLink frame" in lines[0], r.stderr


def test_a_raw_mavlink_capture_is_named_as_such(tmp_path, mdk_mav_exe):
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    p = tmp_path / "raw.tlog"
    p.write_bytes(b"".join(mavlink2.MAVLink_attitude_message(20 * k, 0.1, 0.0, 0.2, 0, 0, 0).pack(mav)
                           for k in range(50)))
    r = _run(mdk_mav_exe, ["inspect", str(p)], tmp_path)
    assert r.returncode == 2 and "without a tlog's 8-byte timestamps" in r.stderr, r.stderr
