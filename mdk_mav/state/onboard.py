"""Onboard logs (DataFlash, ULog) through the same StateAssembler as tlogs and the live link.

``plan_onboard`` takes the decisions ``plan_log`` takes for a tlog (position source, per-stream rates on the
autopilot clock, grid rate); ``assemble_onboard`` feeds every record to the assembler's neutral update
methods in the reader's order, so grid, staleness, gaps, reboots, plausibility and segments are decided
by exactly the code the live twin runs. The log clock is the autopilot clock: receive time = boot time.

Mixed rates inside one log (ATT and EKF at 50 Hz, RCOU at 10 Hz) are normal: with ``state.rate_hz: auto``
the grid runs at the slowest stream's rate and the faster streams are sampled by zero-order hold (the
newest value at or before each grid point); ``rate_note`` says so in inspect and in the series warnings.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mdk_mav import log
from mdk_mav.errors import InputError
from mdk_mav.settings.state import StateConfig
from mdk_mav.sources.onboard import OnboardLog

logger = log.get(__name__)

# What each format calls the streams, for one-line reasons ("a .bin with no ATT").
_NAMES = {
    "dataflash": {"attitude": "ATT records", "motors": "RCOU records", "local": "EKF1/NKF1/XKF1 records",
                  "global": "POS or GPS (3D fix) records"},
    "ulog": {"attitude": "vehicle_attitude topic", "motors": "actuator_motors or actuator_outputs topic",
             "local": "vehicle_local_position topic", "global": "vehicle_global_position topic"},
}
_NAMES["dataflash-text"] = _NAMES["dataflash"]


def read(path: str | Path, kind: str, cfg: StateConfig) -> OnboardLog:
    """Read an onboard log and drop the records that repeat their stream's previous time."""
    if kind == "ulog":
        from mdk_mav.sources.ulog import read_ulog

        lg = read_ulog(path, cfg)
    else:
        from mdk_mav.sources.dataflash import read_dataflash

        lg = read_dataflash(path, cfg, text=(kind == "dataflash-text"))
    drop_repeats(lg)
    return lg


def motor_info(lg: OnboardLog, cfg: StateConfig) -> dict:
    """How the motor channels were chosen (sources/frame.py); a reader that found no motor stream at all
    never decided, so it is decided here from the frame the log declares."""
    if lg.motor_info:
        return lg.motor_info
    from mdk_mav.sources.frame import resolve

    return resolve(cfg, lg.frame.get("motors"), lg.frame.get("source"), lg.path.name)[1]


def drop_repeats(lg: OnboardLog) -> None:
    """ArduCopter 3.3 writes ATT and EKF1 twice in the loop where its 10 Hz and 50 Hz logging meet (same
    TimeMS, same values). The assembler would drop the second as not newer and count it as going back in
    time; dropping it here keeps that count for real clock trouble."""
    for name, (t, v) in list(lg.streams.items()):
        if len(t) < 2:
            continue
        keep = np.ones(len(t), dtype=bool)
        keep[1:] = t[1:] != t[:-1]
        n = int(len(t) - keep.sum())
        if not n:
            continue
        lg.streams[name] = (t[keep], v[keep])
        if name in lg.positions:
            lg.positions[name] = lg.positions[name][keep]
        src = lg.sources.get(name, name).split(".", 1)[0]
        lg.notes.append(f"{n} {src} records repeat the time of the record before (logged twice in one "
                        "loop); the first of each kept")


def plan_onboard(lg: OnboardLog, cfg: StateConfig) -> dict:
    from mdk_mav.state.assembly import auto_rate, median_rate

    has_local, has_global = lg.has("local"), lg.has("global")
    if cfg.position_source == "auto":
        pos = "local" if has_local else ("global" if has_global else None)
    else:
        pos = cfg.position_source
    mot = lg.motor_stream
    rates = {k: median_rate(lg.streams[k][0]) if lg.has(k) else None for k in lg.streams}
    stream_rates = {"motors": rates.get(mot) if mot else None, "position": rates.get(pos) if pos else None,
                    "attitude": rates.get("attitude")}
    rate = auto_rate(stream_rates.values(), cfg.max_rate_hz) if cfg.rate_hz == "auto" else float(cfg.rate_hz)
    return {"sysid": int(lg.vehicle.get("sysid") or 1), "format": lg.kind, "position_source": pos,
            "stream_rates": stream_rates, "rate_hz": rate, "has_local": has_local, "has_global": has_global,
            "counts": {k: len(v[0]) for k, v in lg.streams.items()}, "frame": lg.frame,
            "motors": lg.motor_info, "rate_note": rate_note(stream_rates, rate, cfg)}


def rate_note(stream_rates: dict, rate: float | None, cfg: StateConfig) -> str | None:
    """What the grid does with streams faster than it (None when they all run at about the grid rate)."""
    known = {k: v for k, v in stream_rates.items() if v}
    if rate is None or not known or max(known.values()) <= rate * 1.2:
        return None
    slow = min(known, key=known.get)
    fast = ", ".join(f"{k} {v:.0f} Hz" for k, v in known.items() if v > rate * 1.2)
    how = f"the slowest stream ({slow} {known[slow]:.0f} Hz)" if cfg.rate_hz == "auto" else "state.rate_hz"
    return (f"mixed rates: grid {rate:g} Hz from {how}; {fast} sampled at the grid points "
            "(latest value at or before each point)")


def missing_reason(lg: OnboardLog, plan: dict) -> str | None:
    names = _NAMES[lg.kind]
    if not lg.has("attitude"):
        return f"no {names['attitude']} (attitude is required)"
    if lg.motor_stream is None:
        return f"no {names['motors']} (motor outputs are required)"
    if plan["position_source"] is None:
        return f"no {names['local']} or {names['global']} (position is required)"
    if plan["position_source"] == "local" and not plan["has_local"]:
        return f"no {names['local']} (state.position_source is 'local')"
    if plan["position_source"] == "global" and not plan["has_global"]:
        return f"no {names['global']} (state.position_source is 'global')"
    return None


def feed(lg: OnboardLog, asm, plan: dict, take) -> int:
    """Every record of the chosen streams into ``asm`` in the reader's order; ``take(samples)`` per output.
    The extra signals' streams (``att_target``, ``rates``, ``rates_target``, ``velocity``) go in with them,
    in the same order, through ``asm.extra`` (they never emit a sample)."""
    from mdk_mav.sources.onboard import EXTRA_STREAMS

    pos = plan["position_source"]
    mot = lg.motor_stream
    chosen = [("attitude", asm.attitude), (pos, asm.local if pos == "local" else asm.global_fix),
              (mot, asm.motors if mot == "motors" else asm.motors_scaled)]
    chosen += [(name, None) for name in EXTRA_STREAMS if lg.has(name)]
    keys, times, rows = [], [], []
    for name, _ in chosen:
        t, v = lg.streams[name]
        keys.append(lg.positions[name] if not lg.by_time else t)
        times.append(t)
        rows.append(v)
    key = np.concatenate(keys)
    code = np.concatenate([np.full(len(t), i, dtype=np.int8) for i, t in enumerate(times)])
    order = np.argsort(key, kind="stable")
    t_all = np.concatenate(times)[order].tolist()
    code = code[order].tolist()
    per = [iter(r[np.argsort(k, kind="stable")].tolist()) for r, k in zip(rows, keys, strict=True)]
    att, posm, motm = (m for _, m in chosen[:3])
    groups = [name for name, _ in chosen]
    extra = asm.extra
    n = 0
    for c, t in zip(code, t_all, strict=True):
        vals = next(per[c])
        if c == 0:
            out = att(t, t, vals[0], vals[1], vals[2])
        elif c == 1:
            out = posm(t, t, *vals)
        elif c == 2:
            out = motm(t, t, vals)
        else:
            extra(groups[c], t, t, vals[0], vals[1], vals[2])
            continue
        if out:
            take(out)
        n += 1
    return n


def assemble_onboard(path: Path, kind: str, cfg: StateConfig, note: str | None = None):
    """The whole onboard log as a StateSeries (InputError with a one-line reason when nothing is usable)."""
    from mdk_mav.sources import frame
    from mdk_mav.sources.onboard import EXTRA_STREAMS
    from mdk_mav.state.assembly import StateAssembler
    from mdk_mav.state.series import StateSeries

    lg = read(path, kind, cfg)
    info = motor_info(lg, cfg)
    frame.require(info)  # a tricopter, a helicopter: one line naming state.motor_channels
    cfg = frame.with_channels(cfg, info["channels"])
    plan = plan_onboard(lg, cfg)
    reason = missing_reason(lg, plan)
    if reason:
        raise InputError(f"{path}: {reason}")
    if plan["rate_hz"] is None:
        raise InputError(f"{path}: too few records to measure a rate (set state.rate_hz)")
    asm = StateAssembler(cfg, plan["rate_hz"], plan["position_source"])
    from mdk_mav.state.series import Collect

    take = Collect()
    feed(lg, asm, plan, take)
    take(asm.flush())
    series = StateSeries(
        segments=take.segments(), rate_hz=plan["rate_hz"], position_source=plan["position_source"],
        source=str(path), warnings=[], motor_channels=list(info["channels"]), motors_from=info["from"])
    take.extras_into(series, {g: lg.sources.get(g, "") for g in EXTRA_STREAMS})
    from mdk_mav.state.health_log import events as events_from_log

    series.health = events_from_log(lg)
    series.missing = tuple(lg.missing)
    from mdk_mav.state.identity import identity_of

    series.vehicle = identity_of(lg)
    w = series.warnings
    if note:
        w.append(note)
    dmg = lg.damage_warning()
    if dmg:
        w.append(dmg)
    w.extend(lg.warnings)
    if plan["rate_note"]:
        w.append(f"{path.name}: {plan['rate_note']}")
    from mdk_mav.state.checks import counter_warnings, require_samples

    w.extend(counter_warnings(path, asm))
    require_samples(path, series, asm, cfg)
    logger.debug("assembled", path=str(path), format=kind, n_segments=len(series.segments),
                 rate_hz=series.rate_hz, **asm.counters)
    return series
