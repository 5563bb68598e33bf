"""Which of the control loop's signals a model reads, and the one line when a log or link lacks one.

A model reads the extra signal groups it was trained with (``Forecaster.extras``, recorded in the
checkpoint's model config). ``mdk-mav train`` trains with the configured groups (``model.extras``) that
every training log carries (``train_groups``) and says in one line which it left out; a replay or the live
daemon whose log or link lacks a group the model reads feeds its training mean there (the model falls back
to the state on that input) and says so in one line (``note_missing``, called by ``Forecaster.check_states``
on the first rows a model is given). ``mdk-mav inspect LOG`` lists the groups a log has.
"""

from __future__ import annotations

import numpy as np

from mdk_mav import layout, log

logger = log.get(__name__)

# what each group is, and where it comes from (docs/FORMATS.md maps every field per format and firmware)
WHAT = {
    "att_target": "the autopilot's attitude setpoint (ATTITUDE_TARGET or NAV_CONTROLLER_OUTPUT; ATT.Des*; "
                  "vehicle_attitude_setpoint)",
    "rates": "the body rates (ATTITUDE rates; RATE / IMU; vehicle_angular_velocity)",
    "rates_target": "the rate setpoint (ATTITUDE_TARGET body rates; RATE.*Des; vehicle_rates_setpoint)",
    "velocity": "the velocity (LOCAL_POSITION_NED vx vy vz; XKF1 / NKF1 VN VE VD; vehicle_local_position)",
}
# what the twin loses without it (docs/MODEL.md "What a missing signal costs", measured)
LOSES = {
    "att_target": "where the controller is taking the attitude",
    "rates": "the measured body rates",
    "rates_target": "where the controller is taking the body rates",
    "velocity": "the measured velocity",
}


def entry_groups(entry) -> tuple[str, ...]:
    """The extra groups a training entry (an in-memory series or a cache entry) carries."""
    series = getattr(entry, "series", None)
    if series is not None:
        return tuple(getattr(series, "extras", ()) or ())
    return tuple((getattr(entry, "meta", None) or {}).get("extras", ()) or ())


def train_groups(wanted, entries, names) -> tuple[list[str], str | None]:
    """(the configured groups every training log carries, in the contract's order; the one line naming
    the groups left out and the logs without them, or None when nothing is left out)."""
    wanted = [g for g in layout.EXTRA_GROUPS if g in (wanted or [])]
    have = [set(entry_groups(e)) for e in entries]
    keep = [g for g in wanted if all(g in h for h in have)]
    dropped = [g for g in wanted if g not in keep]
    if not dropped:
        return keep, None
    parts = []
    for g in dropped:
        lacking = [n for n, h in zip(names, have, strict=True) if g not in h]
        shown = ", ".join(lacking[:3]) + (f" and {len(lacking) - 3} more" if len(lacking) > 3 else "")
        parts.append(f"{g} ({shown} {'has' if len(lacking) == 1 else 'have'} none)")
    line = (f"trained without {'; '.join(parts)}: the twin loses {', '.join(LOSES[g] for g in dropped)}"
            + (f"; it reads {', '.join(keep)}" if keep else "; it reads the state alone (the paper's input)"))
    return keep, line


def missing_groups(model, rows: np.ndarray) -> list[str]:
    """The groups ``model`` reads that have no value in any of ``rows`` (the model's width)."""
    d = int(model.dim)
    out, c = [], d
    for g in model.extras:
        if not np.isfinite(rows[:, c : c + 3]).any():
            out.append(g)
        c += 3
    return out


def note_missing(model, rows: np.ndarray) -> None:
    """Once per model: the one line saying which groups it reads that these first rows lack (a log or link
    without them), and what the twin loses there (it reads their training mean instead)."""
    if model.__dict__.get("_extras_noted") or not model.n_extra or len(rows) < 2:
        return
    model.__dict__["_extras_noted"] = True
    missing = missing_groups(model, rows)
    if not missing:
        return
    logger.warning("extras_missing", reads=",".join(model.extras), missing=",".join(missing),
                   text=f"the twin reads {', '.join(missing)} and this log / link has none "
                        f"({'; '.join(WHAT[g] for g in missing)}): it uses the training mean there and "
                        f"loses {', '.join(LOSES[g] for g in missing)}; predictions from the state alone "
                        "on that input")
