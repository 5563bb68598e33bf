"""What every test module shares.

* tests/ is on ``sys.path`` (whatever pytest's import mode), so the helper modules import as plain
  top-level modules in any test file: ``import mavgen`` (hand-built MAVLink frames and tlogs, a free UDP
  port) and ``fake_vehicle`` (a vehicle / mavlink-router played from a tlog; the daemon tests run it as a
  script next to this file).
* The test process is set up the way the CLI sets up its own (``mdk_mav.process.configure``: MAVLink 2
  for pymavlink's mavutil, logging to stderr), before any test module is imported: a test never depends
  on an earlier test having run the CLI, and library code never has to do it at import.
* ``synth``: a short synthetic flight (tlog) and a constant-velocity twin fitted on it, for the daemon tests
  (their subprocess helpers are in ``daemonkit``).
* ``mdk_mav_exe``: the ``mdk-mav`` console script of the interpreter running the tests, for tests that
  call the project as a user does from a shell (README: ``.venv/bin/...``, no venv activated, so a bare
  ``mdk-mav`` need not be on PATH).
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

from mdk_mav import process
from mdk_mav.training.fit import fit

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:
    sys.path.insert(0, str(HERE))

process.configure()


@pytest.fixture(scope="session")
def synth(tmp_path_factory):
    """(daemon tests) A synthetic flight and a constant-velocity twin fitted on it (no training noise)."""
    import mavgen

    from mdk_mav.config import Config
    from mdk_mav.model import baselines, checkpoint
    from mdk_mav.state.logs import assemble_log

    d = tmp_path_factory.mktemp("synth")
    tlog = mavgen.sample_flight(d / "flight.tlog", duration_s=32)
    ser = assemble_log(tlog, Config().state)
    f = baselines.ConstVel()
    fit(f, ser.segments, ser.segments, Config().train, progress=False, rate_hz=ser.rate_hz)
    ckpt = checkpoint.save(f, d / "constvel.pt")
    return tlog, ckpt


@pytest.fixture(scope="session")
def mdk_mav_exe() -> Path:
    exe = Path(sys.executable).parent / "mdk-mav"
    if not exe.exists():
        pytest.skip(f"no mdk-mav console script next to {sys.executable} (package not installed there)")
    return exe
