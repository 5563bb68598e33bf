"""What is in a log, and what the state assembly would make of it (``mdk-mav inspect``).

:func:`inspect_log` finds the format by content (:mod:`mdk_mav.sources.detect`); onboard logs (DataFlash,
ULog) are summarised from the same reader the assembly uses (:func:`inspect_onboard`), tlogs as below.

One decoding pass over the file for the locked vehicle (message counts, rates, heartbeats, gaps) plus the
assembly's own headers-only pre-scan (:func:`mdk_mav.state.logs.plan_log`), so the grid rate shown is
exactly the one ``export-state`` and ``train`` will use: with ``state.rate_hz: auto`` it is the median rate
of the slowest of the three streams (motors, position, attitude), capped at ``state.max_rate_hz``.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path

from mdk_mav import STATE_FIELDS
from mdk_mav.settings.state import StateConfig
from mdk_mav.sources.tlog import MAV_AUTOPILOT_INVALID, iter_tlog
from mdk_mav.state.health_log import events as events_from_log
from mdk_mav.state.inspect_signals import extras_onboard, extras_tlog, format_lines, health_block

ARMED_FLAG = 128  # MAV_MODE_FLAG_SAFETY_ARMED
_STREAMS = ("SERVO_OUTPUT_RAW", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "ATTITUDE")


def _enum_name(enum: str, value: int | None) -> str:
    from pymavlink import mavutil

    if value is None:
        return "unknown"
    e = mavutil.mavlink.enums.get(enum, {}).get(value)
    return e.name if e is not None else str(value)


def armed_seconds(beats: list[tuple[float, bool]], max_interval_s: float = 5.0) -> float:
    """Time armed from the vehicle's heartbeats ``(t, armed)``: each interval counts by its start's state,
    up to ``max_interval_s`` so a link outage does not count as flight."""
    total = 0.0
    for (t0, a0), (t1, _) in zip(beats, beats[1:], strict=False):
        if a0 and t1 > t0:
            total += min(t1 - t0, max_interval_s)
    return total


def find_gaps(times: list[float], gap_s: float) -> list[tuple[float, float]]:
    """``(start, length)`` of every silence longer than ``gap_s`` in a sorted time list."""
    return [(a, b - a) for a, b in zip(times, times[1:], strict=False) if b - a > gap_s]


def gap_summary(times: list[float], gap_s: float, t0: float) -> dict:
    """Count, longest and first (seconds after ``t0``) of the gaps longer than ``gap_s`` in one stream."""
    g = find_gaps(sorted(times), gap_s)
    return {"count": len(g), "longest_s": round(max((x[1] for x in g), default=0.0), 3),
            "first_at_s": round(g[0][0] - t0, 3) if g else None}


def inspect_tlog(path: str | Path, cfg: StateConfig) -> dict:
    """A JSON-able summary of one log (InputError when it has no MAVLink messages at all)."""
    from mdk_mav.state.logs import _missing_reason, plan_log

    path = Path(path)
    stream = iter_tlog(path, cfg.sysid)
    counts: Counter = Counter()
    first_t: float | None = None
    stream_times: dict[str, list[float]] = {s: [] for s in _STREAMS}
    beats: list[tuple[float, bool]] = []
    vtype = autopilot = None
    used_channels: set[int] = set()
    from mdk_mav.state.health_mavlink import HealthMonitor

    monitor = HealthMonitor()
    for t, msg in stream:
        monitor.push(t, msg)
        mtype = msg.get_type()
        counts[mtype] += 1
        if first_t is None:
            first_t = t
        st = stream_times.get(mtype)
        if st is not None:
            st.append(t)
            if mtype == "SERVO_OUTPUT_RAW" and msg.port == 0:
                for c in cfg.motor_channels:
                    if getattr(msg, f"servo{c}_raw", 0):
                        used_channels.add(c)
        elif mtype == "HEARTBEAT" and msg.autopilot != MAV_AUTOPILOT_INVALID:
            if stream.compid is None or msg.get_srcComponent() == stream.compid:
                vtype, autopilot = msg.type, msg.autopilot
                beats.append((t, bool(msg.base_mode & ARMED_FLAG)))
    stream.require_messages()
    # The whole recording's span (GCS frames included), as a user would measure the log.
    duration = (stream.t_last - stream.t_first) if stream.t_first is not None else 0.0
    plan = plan_log(path, cfg)
    reason = _missing_reason(path, plan) if plan["sysid"] else "no vehicle found"

    pos_names = {"local": "LOCAL_POSITION_NED", "global": "GLOBAL_POSITION_INT"}
    pos_msg = pos_names.get(plan["position_source"] or "")
    fields = {}
    for i, name in enumerate(STATE_FIELDS):
        if i < 4:
            ch = cfg.motor_channels[i]
            ok = counts["SERVO_OUTPUT_RAW"] > 0
            src = f"SERVO_OUTPUT_RAW.servo{ch}_raw" + ("" if ch in used_channels or not ok else " (always 0)")
        elif i < 7:
            ok = pos_msg is not None
            src = f"{pos_msg}.{name}" if pos_msg == "LOCAL_POSITION_NED" else (
                "GLOBAL_POSITION_INT (flat-earth NED)" if ok else "")
        else:
            ok = counts["ATTITUDE"] > 0
            src = f"ATTITUDE.{name}" if ok else ""
        fields[name] = {"available": ok, "source": src if ok else None}

    gaps = {s: gap_summary(ts, cfg.gap_s, first_t) for s, ts in stream_times.items() if ts}
    warnings = []
    dmg = stream.damage_warning()
    if dmg:
        warnings.append(dmg)
    warnings.extend(stream.errors)
    if reason:
        warnings.append(f"cannot assemble the state: {reason}")
    srcs = []
    for (s, c), n in sorted(stream.sources.items()):
        hb = stream.heartbeats.get((s, c))
        srcs.append({"sysid": s, "compid": c, "frames": n,
                     "type": _enum_name("MAV_TYPE", hb[0]) if hb else None,
                     "autopilot": _enum_name("MAV_AUTOPILOT", hb[1]) if hb else None})
    rate = plan["rate_hz"]
    return {
        "file": str(path),
        "format": "tlog",
        "bytes": stream.bytes_total,
        "bytes_unreadable": stream.bytes_bad,
        "duration_s": round(duration, 3),
        "vehicle": {"sysid": stream.sysid, "compid": stream.compid, "type": _enum_name("MAV_TYPE", vtype),
                    "autopilot": _enum_name("MAV_AUTOPILOT", autopilot)},
        "frame": _heartbeat_frame(vtype),
        "armed_s": round(armed_seconds(beats), 3),
        "sources": srcs,
        "messages": {k: {"count": n, "rate_hz": round(n / duration, 3) if duration > 0 else None}
                     for k, n in sorted(counts.items())},
        "fields": fields,
        "extras": extras_tlog(counts, plan["position_source"]),
        "health": health_block(monitor.events),
        "t0_s": first_t,
        "assembly": {
            "position_source": plan["position_source"],
            "stream_rates_hz": {k: (round(v, 3) if v else None) for k, v in plan["stream_rates"].items()},
            "rate_hz": rate,
            "rate_rule": (f"auto: median rate of the slowest of motors/position/attitude, capped at "
                          f"{cfg.max_rate_hz:g} Hz") if cfg.rate_hz == "auto" else "fixed (state.rate_hz)",
            "assemblable": reason is None,
        },
        "gaps": gaps,
        "warnings": warnings,
    }


def format_report(r: dict) -> str:
    """The terminal table."""
    v = r["vehicle"]
    air = f"   airborne {r['airborne_s']:.1f} s" if r.get("airborne_s") is not None else ""
    lines = [
        f"file        {r['file']}  ({r['bytes']} bytes, {r['bytes_unreadable']} unreadable)",
        f"format      {r.get('format_name', r.get('format', 'tlog'))}",
        f"duration    {r['duration_s']:.1f} s   armed {r['armed_s']:.1f} s{air}",
        f"vehicle     sysid {v['sysid']} compid {v['compid']}  {v['type']}  autopilot {v['autopilot']}"
        + (f"  firmware {v['firmware']}" if v.get("firmware") else ""),
    ]
    if r.get("frame"):
        f = r["frame"]
        lines.append(f"frame       {f['motors'] if f['motors'] is not None else '?'} motors"
                     f" ({f['source'] or 'not declared in the log'})")
    if r["sources"]:
        lines.append("systems     " + ", ".join(
            f"{s['sysid']}/{s['compid']}" + (f" {s['type']}" if s["type"] else "")
            + f" ({s['frames']} frames)" for s in r["sources"]))
    lines += ["", f"{'message':<32}{'count':>8}{'rate Hz':>10}"]
    for k, m in r["messages"].items():
        rate = f"{m['rate_hz']:.2f}" if m["rate_hz"] is not None else "-"
        lines.append(f"{k:<32}{m['count']:>8}{rate:>10}")
    lines += ["", f"{'field':<8}{'available':<11}source"]
    for k, f in r["fields"].items():
        lines.append(f"{k:<8}{'yes' if f['available'] else 'NO':<11}{f['source'] or '-'}")
    a = r["assembly"]
    sr = ", ".join(f"{k} {v:.2f} Hz" if v else f"{k} -" for k, v in a["stream_rates_hz"].items())
    lines += ["", f"assembly    position from {a['position_source'] or '-'}; streams: {sr}",
              f"            grid {a['rate_hz'] if a['rate_hz'] is not None else '-'} Hz ({a['rate_rule']})"]
    for note in a.get("notes", []):
        lines.append(f"            {note}")
    if r.get("airborne"):
        lines.append(f"segments    {r['airborne']['line']}")
    gl = [f"{k} {g['count']} (longest {g['longest_s']:.1f} s)" for k, g in r["gaps"].items() if g["count"]]
    lines.append("gaps        " + ("; ".join(gl) if gl else "none"))
    lines += format_lines(r)
    for w in r["warnings"]:
        lines.append(f"warning     {w}")
    return "\n".join(lines)


def _heartbeat_frame(vtype: int | None) -> dict:
    """The motor count a tlog declares: its vehicle's HEARTBEAT type (a quadrotor, hexarotor, ...)."""
    from mdk_mav.sources.onboard import MAV_TYPE_MOTORS

    if vtype is None:
        return {"motors": None, "source": None}
    return {"motors": MAV_TYPE_MOTORS.get(vtype), "source": f"HEARTBEAT type {_enum_name('MAV_TYPE', vtype)}"}


def inspect_log(path: str | Path, cfg: StateConfig, ccfg=None) -> dict:
    """:func:`inspect_tlog` or :func:`inspect_onboard` by the file's content; with the credibility section
    ``ccfg`` also the airborne segmentation (:func:`airborne_report`)."""
    from mdk_mav.sources.detect import detect

    d = detect(path)
    if d.kind == "tlog":
        r = inspect_tlog(d.path, cfg)
    else:
        r = inspect_onboard(d.path, d.kind, cfg)
    r["format_name"] = d.name
    if d.note:
        r["warnings"].insert(0, d.note)
    if ccfg is not None and r["assembly"].get("assemblable"):
        r["airborne"] = airborne_report(d.path, cfg, ccfg)
    return r


def airborne_report(path: Path, cfg: StateConfig, ccfg) -> dict | None:
    """Grid samples by airborne label (mdk_mav.state.segments): what the twin would score and train on."""
    from mdk_mav.errors import InputError
    from mdk_mav.state import segments as sg
    from mdk_mav.state.logs import assemble_log

    try:
        series = assemble_log(path, cfg)
    except InputError:
        return None
    counts = sg.count(sg.label_series(series.segments, sg.AirborneGate.from_config(ccfg)))
    return {"rate_hz": series.rate_hz, "samples": counts,
            "seconds": {k: round(v / series.rate_hz, 2) for k, v in counts.items()},
            "line": sg.describe(counts, series.rate_hz)}


def inspect_onboard(path: Path, kind: str, cfg: StateConfig) -> dict:
    """A DataFlash or ULog file summarised like a tlog (same keys), plus the frame it declares."""
    from mdk_mav.sources.onboard import armed_seconds as onboard_armed
    from mdk_mav.state import onboard

    lg = onboard.read(path, kind, cfg)
    plan = onboard.plan_onboard(lg, cfg)
    reason = onboard.missing_reason(lg, plan)
    t0, t1 = lg.t_first, lg.t_last
    duration = (t1 - t0) if t0 is not None and t1 is not None else 0.0
    pos = plan["position_source"]
    mot = lg.motor_stream
    fields = {}
    n_mot = len(STATE_FIELDS) - 6
    for i, name in enumerate(STATE_FIELDS):
        if i < n_mot:
            src = _column_source(lg.sources.get(mot) if mot else None, i, n_mot)
        elif i < n_mot + 3:
            src = _column_source(lg.sources.get(pos) if pos else None, i - n_mot, 3)
        else:
            src = _column_source(lg.sources.get("attitude"), i - n_mot - 3, 3)
        fields[name] = {"available": src is not None, "source": src}
    from mdk_mav.sources.onboard import EXTRA_STREAMS

    gaps = {k: gap_summary(t.tolist(), cfg.gap_s, t0) for k, (t, _) in lg.streams.items()
            if len(t) and k not in EXTRA_STREAMS}
    warnings = []
    dmg = lg.damage_warning()
    if dmg:
        warnings.append(dmg)
    warnings.extend(lg.warnings)
    if plan["rate_note"]:
        warnings.append(plan["rate_note"])
    if reason:
        warnings.append(f"cannot assemble the state: {reason}")
    v = lg.vehicle
    landed = v.get("landed_transitions")
    rate = plan["rate_hz"]
    stream_msgs = {k: {"count": len(t), "rate_hz": round(r, 3) if (r := _rate(t)) else None}
                   for k, (t, _) in lg.streams.items()}
    return {
        "file": str(path),
        "format": kind,
        "bytes": lg.bytes_total,
        "bytes_unreadable": lg.bytes_bad,
        "duration_s": round(duration, 3),
        "vehicle": {"sysid": v.get("sysid"), "compid": v.get("compid"), "type": v.get("type", "unknown"),
                    "autopilot": v.get("autopilot", "unknown"), "firmware": v.get("firmware")},
        "frame": lg.frame,
        "armed_s": round(onboard_armed(lg.armed, t1), 3),
        "airborne_s": (round(onboard_armed([(t, not ld) for t, ld in landed], t1), 3) if landed else None),
        "sources": [],
        "messages": {k: {"count": n, "rate_hz": round(n / duration, 3) if duration > 0 else None}
                     for k, n in lg.counts.items()},
        "streams": stream_msgs,
        "fields": fields,
        "extras": extras_onboard(lg.sources, lg.has),
        "health": health_block(events_from_log(lg)),
        "t0_s": t0,
        "assembly": {
            "position_source": pos,
            "stream_rates_hz": {k: (round(x, 3) if x else None) for k, x in plan["stream_rates"].items()},
            "rate_hz": rate,
            "rate_rule": (f"auto: median rate of the slowest of motors/position/attitude, capped at "
                          f"{cfg.max_rate_hz:g} Hz") if cfg.rate_hz == "auto" else "fixed (state.rate_hz)",
            "rate_note": plan["rate_note"],
            "notes": list(lg.notes),
            "assemblable": reason is None,
        },
        "gaps": gaps,
        "warnings": warnings,
    }


def _rate(t) -> float | None:
    from mdk_mav.state.assembly import median_rate

    return median_rate(t)


def _column_source(src: str | None, k: int, n: int) -> str | None:
    """Column ``k`` of a reader's stream description: "RCOU.Ch1/Ch2/Ch3/Ch4 (PWM)" -> "RCOU.Ch2 (PWM)";
    a description that does not list ``n`` columns ("vehicle_attitude.q (quaternion ...)") is kept whole."""
    if not src:
        return None
    head, _, tail = src.partition(" (")
    record, _, cols = head.partition(".")
    parts = cols.split("/")
    if len(parts) != n:
        return src
    return f"{record}.{parts[k]}" + (f" ({tail}" if tail else "")
