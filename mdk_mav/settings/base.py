"""The field helper every config section declares its keys with (mdk_mav/*/settings.py, mdk_mav/config.py).

A leaf of the Base layer: it imports nothing of the package, so a section declared beside the code that
reads it (MAVProxy's way: each module declares its own settings) can be imported from anywhere.

Metadata a field may carry: ``choices`` / ``min`` / ``max`` (checked by config.py on every YAML value) and
``research`` - the key selects a method variant (the paper's method against this project's extension, or an
ablation docs/MODEL.md or docs/CREDIBILITY.md compares), not a value set for a vehicle. Research keys are
tagged in configs/reference.yaml and never appear in configs/default.yaml (tests/test_config_research.py).
"""

from __future__ import annotations

from dataclasses import field
from typing import Any


def _f(default: Any, *, choices: tuple | None = None, min: float | None = None, max: float | None = None,
       research: bool = False):
    meta: dict[str, Any] = {}
    if choices is not None:
        meta["choices"] = choices
    if min is not None:
        meta["min"] = min
    if max is not None:
        meta["max"] = max
    if research:
        meta["research"] = True
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return field(default=default, metadata=meta)


def is_research(f) -> bool:
    """Whether a dataclass field was declared ``research=True``."""
    return bool(f.metadata.get("research", False))
