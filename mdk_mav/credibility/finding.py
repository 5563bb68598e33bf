"""What a detector tells the operator: a finding (the interface every detector keeps is
``credibility.detector.Detector``: ``update(t, ...) -> bool``, ``evidence``, ``reset()``, ``finding()``).

A finding is {"kind", "text", "started", "numbers"} (issue 21 items 3-5, issue 22 items 1 and 3).

``text`` is the one line a GCS shows: it must fit a 50-byte STATUSTEXT after the 5-byte "MDK: " prefix
(45 bytes), e.g. "thrust low motor 1 (front-right) 80%". ``started`` is when the change began as far as
the detector can tell (a CUSUM's last zero before the alarm, a rule's first sample over its limit);
``numbers`` the evidence behind it, plain floats / ints / strings for summary.json; ``numbers["covers"]``
(optional) the other kinds a finding also tells (a CUSUM alarm named after a motor covers
"dynamics_changed"), so the operator is not told the same change twice.
"""

from __future__ import annotations

STATUSTEXT_BYTES = 50
PREFIX = "MDK: "
MAX_TEXT_BYTES = STATUSTEXT_BYTES - len(PREFIX)

KINDS = ("thrust_asymmetry", "persistent_change", "tumble", "motor_limit", "setpoint_not_followed",
         "dynamics_changed", "envelope", "estimator", "link_gap")
# what each kind tells, for a person reading a fleet table or summary.json
MEANING = {"thrust_asymmetry": "thrust asymmetry (a motor or propeller)",
           "persistent_change": "a persistent bias in a residual", "tumble": "tumble",
           "motor_limit": "a motor stopped or at its limit", "setpoint_not_followed": "setpoint not followed",
           "dynamics_changed": "dynamics changed (the twin's H-step error)",
           "envelope": "attitude or position beyond the training envelope",
           "estimator": "estimator trouble (the autopilot's EKF / GPS records)",
           "link_gap": "link or logging gap"}


def fit_text(text: str, limit: int = MAX_TEXT_BYTES) -> str:
    """``text`` cut to ``limit`` UTF-8 bytes (on a character boundary); texts are written to fit, this
    only guarantees the GCS never receives a truncated multi-byte character."""
    b = text.encode("utf-8")
    if len(b) <= limit:
        return text
    return b[:limit].decode("utf-8", errors="ignore")


def make_finding(kind: str, text: str, started: float | None, numbers: dict) -> dict:
    if kind not in KINDS:
        raise ValueError(f"unknown finding kind {kind!r} (one of {', '.join(KINDS)})")
    return {"kind": kind, "text": fit_text(text), "started": None if started is None else float(started),
            "numbers": dict(numbers)}
