"""The fault ground truth next to a log: ``<stem>.json`` (``mdk-mav simulate`` writes one per flight).

Only the fault onset is read here, on the tlog clock, so replay's detection latency and the benches'
post-onset scores use one rule. The sidecar is optional: a missing one is a flight without ground truth,
an unreadable one a warning (the replay itself does not need it).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from mdk_mav import log

logger = log.get(__name__)


def sidecar_path(tlog: str | Path) -> Path:
    return Path(tlog).with_suffix(".json")


def read_sidecar(tlog: str | Path) -> dict | None:
    """The sidecar of ``tlog`` as a dict, None when there is none, ``{"_error": ...}`` when unreadable."""
    p = sidecar_path(tlog)
    if not p.is_file():
        return None
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        logger.warning("sidecar_unreadable", path=str(p), error=str(e))
        return {"_error": f"{p.name}: unreadable ({e})"}
    return data if isinstance(data, dict) else {"value": data}


def _onset_keys(d: Any, out: list) -> list:
    """Every (key, number) in a sidecar whose key mentions an onset, depth first, in file order."""
    if isinstance(d, dict):
        for k, v in d.items():
            if "onset" in str(k).lower() and isinstance(v, (int, float)) and not isinstance(v, bool):
                out.append((str(k), float(v)))
            else:
                _onset_keys(v, out)
    elif isinstance(d, list):
        for v in d:
            _onset_keys(v, out)
    return out


def fault_onset(sidecar: dict | None, t_first_tlog: float) -> float | None:
    """Fault onset on the tlog clock. A key naming the tlog clock (``fault_onset_tlog_s``) wins; otherwise
    an epoch-sized value is taken as tlog seconds and a small one as seconds since the first record."""
    if not sidecar:
        return None
    if "fault" in sidecar:  # mdk-mav-sim sidecars: "fault": null on a nominal flight
        sidecar = sidecar["fault"]
    hits = _onset_keys(sidecar, [])
    if not hits:
        return None
    key, v = next((h for h in hits if "tlog" in h[0].lower()), hits[0])
    if "tlog" in key.lower() or v > 1e8:
        return v
    return t_first_tlog + v


def first_tlog(sidecar: dict | None, default: float) -> float:
    """The log's first record time as the simulator recorded it (``time.first_tlog``), else ``default``."""
    try:
        return float(((sidecar or {}).get("time") or {}).get("first_tlog", default))
    except (TypeError, ValueError, AttributeError):
        return float(default)


def flight_onset(tlog: str | Path, t_first: float = 0.0) -> tuple[dict | None, float | None]:
    """(sidecar, fault onset on the tlog clock) of one log, for the benches: relative onsets count from
    the sidecar's ``time.first_tlog``, else from ``t_first``."""
    side = read_sidecar(tlog)
    return side, fault_onset(side, first_tlog(side, t_first))
