"""A whole log file -> a StateSeries: pre-scan decisions (``plan_log``) and assembly (``assemble_log``).

The format is recognised by content (:mod:`mdk_mav.sources.detect`): a tlog goes through the streaming
:class:`~mdk_mav.state.assembly.StateAssembler` message by message after a headers-only pre-scan; an
onboard log (DataFlash, ULog) through :mod:`mdk_mav.state.onboard`, which feeds the same assembler.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mdk_mav import log
from mdk_mav.errors import InputError
from mdk_mav.settings.state import StateConfig
from mdk_mav.state.assembly import StateAssembler, auto_rate, median_rate
from mdk_mav.state.checks import counter_warnings, require_samples
from mdk_mav.state.series import Collect, StateSeries

logger = log.get(__name__)


def plan_log(path: str | Path, cfg: StateConfig) -> dict:
    """Pre-scan decisions for any log (format by content): sysid, position source, stream rates, grid rate."""
    from mdk_mav.sources.detect import detect

    d = detect(path)
    if d.kind == "tlog":
        return plan_mavlink(d.path, cfg)
    from mdk_mav.state import onboard

    return onboard.plan_onboard(onboard.read(d.path, d.kind, cfg), cfg)


def assemble_log(path: str | Path, cfg: StateConfig, progress: bool = False) -> StateSeries:
    """Any supported log as a StateSeries (format by content, :mod:`mdk_mav.sources.detect`); InputError
    with a one-line reason when it is unreadable or nothing usable is in it."""
    from mdk_mav.sources.detect import detect

    d = detect(path)
    if d.kind == "tlog":
        from mdk_mav.sources.tlog import forget_prescan

        try:
            cfg, motors = tlog_channels(d.path, cfg)
            series = assemble_mavlink(d.path, cfg, progress)
            from mdk_mav.sources.vehicle_facts import tlog_facts
            from mdk_mav.state.identity import identity_of

            series.vehicle = identity_of(tlog_facts(d.path, cfg.sysid))  # reads the walk the assembly kept
        finally:
            forget_prescan()
        series.motor_channels, series.motors_from = motors["channels"], motors["from"]
        if motors["warning"]:
            series.warnings.insert(0, motors["warning"])
        if d.note:
            series.warnings.insert(0, d.note)
        return series
    from mdk_mav.state.onboard import assemble_onboard

    return assemble_onboard(d.path, d.kind, cfg, d.note)


def tlog_channels(path: Path, cfg: StateConfig, strict: bool = True) -> tuple[StateConfig, dict]:
    """(``cfg`` with explicit motor channels, how they were chosen: sources/frame.py) for a tlog: ``auto``
    takes N from the locked vehicle's HEARTBEAT type; ``strict``: InputError for a frame the twin does
    not model (inspect reports it instead)."""
    from mdk_mav.sources import frame

    fr = plan_mavlink(path, cfg)["frame"]
    cfg, motors = frame.resolve(cfg, fr["motors"], fr["source"], Path(path).name)
    if strict:
        frame.require(motors)
    return cfg, motors


def plan_mavlink(path: str | Path, cfg: StateConfig) -> dict:
    """Pre-scan decisions for one tlog: sysid, position source, per-stream rates, grid rate, and the
    frame the vehicle's HEARTBEAT declares (``mav_type``, ``frame``)."""
    from mdk_mav.sources import tlog
    from mdk_mav.sources.frame import declared_by_mav_type

    info: dict = {}
    sysid, times = tlog.prescan(path, cfg.sysid, info)
    unit = {tlog.SERVO_OUTPUT_RAW_ID: 1e-6}  # time_usec; the others are time_boot_ms
    rates = {mid: median_rate(np.asarray(v, dtype=float) * unit.get(mid, 1e-3)) for mid, v in times.items()}
    has_local = len(times.get(tlog.LOCAL_POSITION_NED_ID, ())) > 0  # lists or arrays (tlog.prescan)
    has_global = len(times.get(tlog.GLOBAL_POSITION_INT_ID, ())) > 0
    if cfg.position_source == "auto":
        pos = "local" if has_local else ("global" if has_global else None)
    else:
        pos = cfg.position_source
    pos_id = tlog.LOCAL_POSITION_NED_ID if pos == "local" else tlog.GLOBAL_POSITION_INT_ID
    stream_rates = {"motors": rates.get(tlog.SERVO_OUTPUT_RAW_ID), "position": rates.get(pos_id),
                    "attitude": rates.get(tlog.ATTITUDE_ID)}
    if cfg.rate_hz == "auto":
        rate = auto_rate(stream_rates.values(), cfg.max_rate_hz)
    else:
        rate = float(cfg.rate_hz)
    return {"sysid": sysid, "format": "tlog", "position_source": pos, "stream_rates": stream_rates,
            "rate_hz": rate, "has_local": has_local, "has_global": has_global,
            "counts": {k: len(v) for k, v in times.items()},
            "mav_type": info.get("mav_type"),
            "frame": dict(zip(("motors", "source"), declared_by_mav_type(info.get("mav_type")), strict=True))}


def _missing_reason(path: Path, plan: dict) -> str | None:
    c = plan["counts"]
    from mdk_mav.sources import tlog

    if not c.get(tlog.ATTITUDE_ID):
        return "no ATTITUDE messages (attitude is required)"
    if not c.get(tlog.SERVO_OUTPUT_RAW_ID):
        return "no SERVO_OUTPUT_RAW messages (motor outputs are required)"
    if plan["position_source"] is None:
        return "no LOCAL_POSITION_NED or GLOBAL_POSITION_INT messages (position is required)"
    if plan["position_source"] == "local" and not plan["has_local"]:
        return "no LOCAL_POSITION_NED messages (state.position_source is 'local')"
    if plan["position_source"] == "global" and not plan["has_global"]:
        return "no GLOBAL_POSITION_INT messages (state.position_source is 'global')"
    return None


def assemble_mavlink(path: str | Path, cfg: StateConfig, progress: bool = False,
                     fast: bool = True) -> StateSeries:
    """A whole tlog as a StateSeries; InputError with a one-line reason when nothing usable is in it.

    ``fast``: frames filtered on message id before anything is decoded (:mod:`mdk_mav.sources.tlog_scan`),
    only the locked vehicle's telemetry decoded, with numpy; the same series as ``fast=False`` (every frame
    decoded by pymavlink, message by message), which it falls back to when it cannot promise that."""
    from mdk_mav.sources.tlog import iter_tlog

    path = Path(path)
    stream = iter_tlog(path, cfg.sysid)  # checks the file first (missing, directory, empty)
    if isinstance(cfg.motor_channels, str):  # "auto", called directly: assemble_log decides it first
        cfg, _ = tlog_channels(path, cfg)
    plan = plan_mavlink(path, cfg)
    if plan["sysid"] == 0:
        raise InputError(f"{path}: no MAVLink vehicle found (not a .tlog, or entirely damaged)")
    reason = _missing_reason(path, plan)
    if reason:
        raise InputError(f"{path}: {reason}")
    if plan["rate_hz"] is None:
        raise InputError(f"{path}: too few messages to measure a rate (set state.rate_hz)")
    stream.sysid = plan["sysid"]
    asm = StateAssembler(cfg, plan["rate_hz"], plan["position_source"])
    from mdk_mav.state.health_mavlink import HealthMonitor

    mon = HealthMonitor()
    take = Collect()
    found = stream.telemetry_rows() if fast else None
    batched = None
    if found is not None:
        from mdk_mav.state import batch, tlog_decoded

        cols = tlog_decoded.arrays(*found, cfg)
        batched = batch.assemble(cols, cfg, plan["rate_hz"], plan["position_source"])  # None: not clean
        if batched is None:
            take(asm.push_decoded(*tlog_decoded.decoded(*found, cfg, cols)))
        else:
            asm.counters.update(batched["counters"])
            asm.extras_from.update(batched["extras_from"])
        tlog_decoded.health(*found, mon)
    else:
        _push_messages(stream, asm, take, progress, mon)
    take(asm.flush())
    stream.require_messages()
    segments = batched["segments"] if batched else take.segments()
    series = StateSeries(segments=segments, rate_hz=plan["rate_hz"], position_source=plan["position_source"],
                         source=str(path), warnings=[])
    take.extras_into(series, asm.extras_from)
    series.health = mon.events
    if asm.xy_missing:
        series.missing = ("x", "y")
    series.warnings.extend(_warnings(path, stream, asm))
    require_samples(path, series, asm, cfg)
    logger.debug("assembled", path=str(path), n_segments=len(series.segments), fast=found is not None,
                 batch=batched is not None,
                 rate_hz=series.rate_hz, **asm.counters)
    return series


def _push_messages(stream, asm: StateAssembler, take, progress: bool, monitor=None) -> None:
    """The decoding path: every frame through pymavlink, message by message."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=stream.bytes_total, unit="B", unit_scale=True, desc=stream.path.name, leave=False)
    push = asm.push
    watch = monitor.push if monitor is not None else None
    n = 0
    for t, msg in stream:
        out = push(t, msg)
        if out:
            take(out)
        if watch is not None:
            watch(t, msg)
        n += 1
        if bar is not None and n % 2000 == 0:
            bar.n = stream.bytes_good
            bar.refresh()
    if bar is not None:
        bar.close()


def _warnings(path: Path, stream, asm: StateAssembler) -> list[str]:
    w = []
    dmg = stream.damage_warning()
    if dmg:
        w.append(dmg)
    w.extend(f"{path.name}: {e}" for e in stream.errors)
    w.extend(counter_warnings(path, asm))
    return w
