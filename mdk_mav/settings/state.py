"""The ``state`` section: how MAVLink messages become samples on the grid (mdk_mav/state/).

Declared here, beside the code that reads it; mdk_mav/config.py composes it into ``Config``.
"""

from __future__ import annotations

from dataclasses import dataclass

from mdk_mav.settings.base import _f


@dataclass
class StateConfig:
    # "auto" follows the data: the median rate of the slowest of the three streams, capped at max_rate_hz.
    rate_hz: float | str = _f("auto")
    max_rate_hz: float = _f(50.0, min=0.1, max=1000.0)
    max_staleness_s: float = _f(0.5, min=0.0)
    gap_s: float = _f(1.0, min=0.0)
    # "auto": N motors on servo channels 1..N, N from the vehicle's frame (tlog / live: HEARTBEAT MAV_TYPE;
    # DataFlash: FRAME_CLASS; ULog: CA_ROTOR_COUNT / MAV_TYPE; mdk_mav/sources/frame.py); or an explicit list
    motor_channels: list[int] | str = _f("auto")
    pwm_min: float = _f(1000.0, min=0.0, max=3000.0)
    pwm_max: float = _f(2000.0, min=0.0, max=3000.0)
    position_source: str = _f("auto", choices=("auto", "local", "global"))
    sysid: int = _f(0, min=0, max=255)  # 0 = first autopilot seen
