"""Process-wide settings, made once by the CLI (``configure``) instead of at import or in constructors.

Everything here changes global interpreter or library state, so library code (the twin, the daemon's
parts, the readers) never does it; a bench script or a notebook calls ``configure`` itself.
"""

from __future__ import annotations

import os
import sys

# The daemon's fine-tune runs in a worker thread that holds the GIL between torch ops; with CPython's default
# 5 ms switch interval each hand-back to the loop could cost up to 5 ms. 0.5 ms is what the README's latency
# figures were measured with (bench/live.py, 2026-12-13) at a few percent of fine-tune speed.
GIL_SWITCH_S = 5e-4


def configure(level: str = "info", json: str = "auto", *, live: bool = False) -> None:
    """Logging (structlog: JSON lines off a TTY, short lines on one), MAVLink 2 for pymavlink's mavutil
    (ArduPilot and PX4 speak it; mavutil's default parser is v1), and for ``live`` the GIL switch interval."""
    from mdk_mav import log

    os.environ["MAVLINK20"] = "1"
    mavutil = sys.modules.get("pymavlink.mavutil")
    if mavutil is not None:  # imported before us: re-select the dialect so it picks up MAVLINK20
        mavutil.set_dialect(os.environ.get("MAVLINK_DIALECT", "ardupilotmega"))
    log.setup(level, json)
    if live:
        sys.setswitchinterval(GIL_SWITCH_S)
