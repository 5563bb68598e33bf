"""The ``log`` section: level, JSON lines, the periodic stats line (mdk_mav/log.py, daemon/stats.py).

Declared here, beside log.py (which imports structlog: this stays a leaf); mdk_mav/config.py composes it
into ``Config``.
"""

from __future__ import annotations

from dataclasses import dataclass

from mdk_mav.settings.base import _f


@dataclass
class LogConfig:
    level: str = _f("info", choices=("debug", "info", "warning", "error"))
    json: str = _f("auto", choices=("auto", "always", "never"))
    stats_every_s: float = _f(30.0, min=0.0)
