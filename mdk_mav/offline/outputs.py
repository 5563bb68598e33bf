"""The replay's files in OUTDIR: credibility.csv, summary.json, report.png, annotated.tlog.

:func:`check_outdir` runs before any long work (writable, and not another flight's outputs);
:func:`input_frames` + :func:`twin_stream` build the annotated record stream that both annotated.tlog
and ``--realtime`` send; :func:`write_outputs` writes the four files.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

from mdk_mav.errors import MdkError

SUMMARY = "summary.json"


def _other_input(outdir: Path, tlog: Path) -> str | None:
    """The input of the replay whose summary.json is in OUTDIR, when it is not ``tlog``; else None."""
    try:
        prev = json.loads((outdir / SUMMARY).read_text())
    except (OSError, ValueError):
        return None  # none, or unreadable: nothing to protect that we can name
    if not isinstance(prev, dict) or not prev.get("input"):
        return None
    other = Path(prev.get("input_resolved") or prev["input"])
    try:
        same = other.resolve() == tlog.resolve()
    except OSError:
        same = False
    return None if same else str(prev["input"])


def check_outdir(outdir: Path, tlog: str | Path | None = None, force: bool = False) -> Path:
    """Create OUTDIR and prove it is writable; refuse one that holds another flight's outputs (a rerun of
    the same input overwrites; ``force`` overwrites anyway)."""
    if tlog is not None and not force:
        other = _other_input(outdir, Path(tlog))
        if other is not None:
            raise MdkError(f"output directory {outdir} holds the outputs of another flight ({other}), "
                           f"not {tlog}: choose another -o DIR, or pass --force to overwrite them")
    try:
        outdir.mkdir(parents=True, exist_ok=True)
        probe = outdir / f".mdk-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise MdkError(f"output directory {outdir}: not writable: {e.strerror or e}") from None
    return outdir


def input_frames(prep) -> tuple[list, int]:
    """(the input's records without the twin frames an earlier run left in it, how many were dropped).
    A dropped count adds a warning to ``prep.warnings``: annotated.tlog then holds this replay's twin only."""
    from mdk_mav.sinks import annotate

    fmt = (prep.plan or {}).get("format", "tlog")
    if fmt != "tlog":  # an onboard log: its state streams as MAVLink frames (state.onboard)
        from mdk_mav.offline.onboard_frames import mavlink_records

        return mavlink_records(prep.path, fmt, prep.cfg.state), 0
    frames, dropped = annotate.drop_twin_frames(annotate.read_frames(prep.path))
    if dropped:
        prep.warnings.append(
            f"{prep.path.name} already carries {dropped} twin frames (MDK_* NAMED_VALUE_FLOAT / 'MDK:' "
            f"STATUSTEXT from component {annotate.COMPID_TWIN}: a recording of the daemon or of replay "
            "--realtime); they are left out of the annotated stream, which carries this replay's twin")
    return frames, dropped


def twin_stream(prep, run, frames):
    """The annotated stream (input records with the twin's records interleaved, time order) and the
    vehicle sysid. ``frames``: from :func:`input_frames`."""
    from mdk_mav.sinks import annotate

    twin, sysid = twin_records(prep, run, frames)
    return annotate.annotated_stream(frames, twin), sysid


def twin_records(prep, run, frames):
    """The twin's own records of a replay (its NAMED_VALUE_FLOATs and STATUSTEXTs, time order) and the
    vehicle sysid."""
    from pymavlink.dialects.v20 import ardupilotmega as mavlink2

    from mdk_mav.sinks import annotate
    from mdk_mav.sinks.gcs import TwinMessages

    sysid = int(prep.plan.get("sysid") or 0) or annotate.vehicle_sysid(frames, prep.cfg.state.sysid)
    clock = annotate.BootClock.from_frames(frames, sysid)
    messages = TwinMessages(mavlink2.MAVLink(None), sysid, annotate.COMPID_TWIN)
    twin = annotate.twin_records(run, messages, prep.cfg.gcs.send_hz, clock,
                                 mavlink1=annotate.uses_mavlink1_only(frames))
    return twin, sysid


def alerts_summary(texts, run, onset: float | None, generic: bool = False) -> dict:
    """What the operator received: the WARNING / CRITICAL / NOTICE STATUSTEXTs of the replay (the texts
    annotated.tlog carries; a WARNING with its whole line and the autopilot record it cites, twin/alerts.py),
    the first WARNING after a fault onset, and which detector sent it. ``texts``: (t, severity, text) as the
    twin said them (``run.statustexts()``)."""
    from mdk_mav.sinks.gcs import CRITICAL, NOTICE, WARNING, as_sent

    t0 = float(run.t[0]) if len(run.t) else 0.0
    names = {WARNING: "WARNING", CRITICAL: "CRITICAL", NOTICE: "NOTICE"}
    lines = {(round(a["t"], 6), a["text"]): a for a in (getattr(run, "alert_lines", None) or [])}
    spoken = []
    for t, sev, text in texts:
        if sev not in names:
            continue
        item = {"t_rel_s": t - t0, "severity": names[sev], "text": as_sent(text)}
        full = lines.get((round(t, 6), text)) if sev == WARNING else None
        if full is not None:
            item.update(line=full["line"], finding=full["kind"], autopilot=full["autopilot"])
            if full["autopilot"] is not None:
                item["autopilot"] = {**full["autopilot"], "t_rel_s": full["autopilot"]["t"] - t0}
        spoken.append(item)
    warn = [t for t, sev, _ in texts if sev == WARNING]
    first = next((t for t in warn if onset is not None and t >= onset), None)
    det = run.detector
    if generic:
        how = "the clear events only (generic twin: tumble, a motor at its limit, setpoint not followed)"
    elif det is None:
        how = "C below the alert threshold (detector window)"
    else:
        src = {"calibration": "calibrated", "default": "uncalibrated default", "config": "config"}
        how = f"CUSUM on the H-step error (k {det['k']:g}, h {det['h']:.4g}, {src.get(det['source'])})"
    n_crit = sum(1 for s in spoken if s["severity"] == "CRITICAL")
    line = f"GCS alerts: {len(warn)} WARNING, {n_crit} CRITICAL"
    if onset is not None:
        line += (f"; first WARNING {first - onset:.2f} s after the fault onset" if first is not None
                 else "; no WARNING after the fault onset")
    line += f"; WARNING from {how}"
    return {"detector": det, "statustexts": spoken, "warnings": len(warn), "criticals": n_crit,
            "first_warning_after_onset_s": None if first is None else first - onset, "line": line}


def terminal_lines(summary: dict) -> list[str]:
    """What replay prints after its table: which twin (the generic one says so first), which vehicle,
    the GCS alerts (each WARNING's whole line), the findings, the autopilot's own words, the verdict."""
    lines = []
    g = summary.get("generic")
    if g:
        lines += [f"GENERIC: {g['line']}", f"  it can tell: {'; '.join(g['can'])}",
                  f"  it cannot tell: {'; '.join(g['cannot'])}", f"  its levels: {g['levels_from']}"]
    veh = summary.get("vehicle") or {}
    if veh.get("line"):
        lines.append(f"NOTICE vehicle: {veh['line']}")
    lines.append(summary["alerts"]["line"])
    for a in summary["alerts"].get("statustexts", []):
        if a.get("line"):
            lines.append(f"  WARNING at {a['t_rel_s']:.1f} s: {a['line']}")
    found = summary.get("findings") or (summary.get("detectors") or {}).get("findings") or []
    if found:
        def at(f):
            t = f.get("started_rel_s") if f.get("started_rel_s") is not None else f.get("t_rel_s")
            return f"{f['text']} at {t:.1f} s" if t is not None else f["text"]

        shown = "; ".join(at(f) for f in found[:5])
        lines.append(f"findings: {shown}" + (f" (+{len(found) - 5} more)" if len(found) > 5 else ""))
    ap = summary.get("autopilot")
    if ap:
        lines.append(f"autopilot: {ap['line']}")
    v = summary.get("verdict")
    if v:
        lines.append(f"verdict: {v['line']}")
    return lines


def _plot(prep, out: Path, evo, frozen, summary: dict, onset) -> None:
    from mdk_mav.sinks import plot, report

    _, X, _ = prep.series.concat()
    both = prep.cfg.evolution.enabled
    title = (f"{prep.path.name}: {summary['model']['kind']} twin, {prep.series.rate_hz:g} Hz, "
             f"gamma {summary['evolution']['gamma']:g}, window {summary['evolution']['window']}")
    g = summary.get("generic")
    banner = f"{g['label'].upper()} ({g['why']}): WARNINGs from clear events only" if g else None
    marks = [(a["t_rel_s"], "twin", a["severity"], a["text"].removeprefix("MDK: "))
             for a in summary["alerts"]["statustexts"] if a["severity"] in ("WARNING", "CRITICAL")]
    marks += [(e["t_rel_s"], "autopilot", e["severity"], e["text"])
              for e in (summary.get("autopilot") or {}).get("timeline", [])]
    V = report.per_segment(report.constvel_pred, [s.X for s in prep.series.segments])
    plot.plot_report(out / "report.png", evo.t, X, evo.y_hat, evo.C, summary["evolution"]["gamma"],
                       dt=1.0 / prep.series.rate_hz, Y_frozen=frozen.y_hat if both else None,
                       C_frozen=frozen.C if both else None, accepted_t=evo.event_times("accepted"),
                       rolled_back_t=evo.event_times("rolled_back"), fault_onset=onset, title=title,
                       mask=report.common_mask(evo.y_hat, frozen.y_hat, V),
                       note=summary["credibility"].get("undefined_reason"), banner=banner, marks=marks)


def write_outputs(prep, outdir: Path, evo, frozen, plot: bool, frames=None, dropped: int = 0) -> dict:
    """Write the four files; returns the summary (as written to summary.json)."""
    from mdk_mav.offline.summary import build_summary
    from mdk_mav.sinks import annotate, report
    from mdk_mav.sources.sidecar import fault_onset, read_sidecar

    out = outdir
    timing = prep.timing
    sidecar = read_sidecar(prep.path)

    t0 = time.perf_counter()
    if frames is None:
        frames, dropped = input_frames(prep)
    first = next((r.t_us for r in frames if r.kind == "orig"), 0) * 1e-6
    onset = fault_onset(sidecar, first)
    twin, sysid = twin_records(prep, evo, frames)
    counts = annotate.write_tlog(out / "annotated.tlog", annotate.annotated_stream(frames, twin))
    timing["annotated_tlog"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    report.write_csv(out / "credibility.csv", evo)
    timing["csv"] = time.perf_counter() - t0

    summary = build_summary(prep, evo, frozen, onset, sidecar, sysid)
    summary["alerts"] = alerts_summary(evo.statustexts(), evo, onset, bool(getattr(prep, "generic", None)))
    summary["annotated_frames"] = counts
    summary["input_twin_frames_dropped"] = int(dropped)
    if plot:
        t0 = time.perf_counter()
        _plot(prep, out, evo, frozen, summary, onset)
        timing["png"] = time.perf_counter() - t0
    timing["outputs"] = timing["annotated_tlog"] + timing["csv"] + timing.get("png", 0.0)
    summary["timing_s"] = dict(timing)
    summary["outputs"] = {k: str(out / k) for k in ("credibility.csv", SUMMARY, "annotated.tlog")}
    if plot:
        summary["outputs"]["report.png"] = str(out / "report.png")
    report.write_summary(out / SUMMARY, summary)
    return summary
