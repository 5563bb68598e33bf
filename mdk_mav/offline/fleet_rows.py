"""One row per flight of a fleet replay, the "worst first" order, and the fleet.csv / fleet.md tables.

A row is plain JSON (what fleet.jsonl holds, one line per finished flight). Its figures come from the
flight's summary.json (its verdict against the model's healthy flights too: offline/verdict.py) and from
the operator's view of the evolving twin (``offline.operator``: the WARNING / CRITICAL STATUSTEXTs the
alert policy sends, the same ones annotated.tlog carries), so the fleet table never re-derives what a
replay decided. A file that could not be replayed is a row with
``status = "error"`` and its one-line error.
"""

from __future__ import annotations

import csv
import io
import math
import os
from pathlib import Path

from mdk_mav.offline import verdict

FRAMES = {4: "quad", 6: "hexa", 8: "octa"}

COLUMNS = ("rank", "status", "name", "file", "format", "sysid", "motors", "frame", "twin", "duration_s",
           "airborne_s", "verdict", "verdict_score", "finding_kind", "finding", "finding_at_s", "min_c",
           "below_gamma_s", "below_share", "warnings", "criticals", "alerts_per_h", "autopilot_alerts",
           "autopilot_worst", "vehicle", "evolutions", "kept", "triggers", "excluded_samples", "excluded",
           "warnings_log", "wall_s", "cpu_s", "outdir", "error")
# which finding names a flight: what the operator was told first, then what the pass found
_TOLD = ("motor_limit", "tumble", "setpoint_not_followed", "thrust_asymmetry", "persistent_change",
         "dynamics_changed")


def main_finding(summary: dict) -> dict | None:
    """The flight's finding for its row (summary.json ``findings``, offline/context.py): the first one the
    detectors told the operator, else the earliest of the pass (estimator, envelope, gap)."""
    found = summary.get("findings") or []
    told = [f for f in found if f.get("kind") in _TOLD]
    return (told or found or [None])[0]


def autopilot_cells(summary: dict) -> tuple[int | None, str | None]:
    """(the autopilot's WARNING-or-worse records, its worst one as text) from summary.json ``autopilot``."""
    ap = summary.get("autopilot")
    if not isinstance(ap, dict):
        return None, None
    w = ap.get("worst")
    return int(ap.get("warnings_or_worse") or 0), (f"{w['severity']}: {w['text']} at {w['t_rel_s']:.1f} s"
                                                   if isinstance(w, dict) else None)


def _f(v) -> float | None:
    return float(v) if isinstance(v, (int, float)) and math.isfinite(v) else None


def excluded_counts(summary: dict) -> dict[str, int]:
    """The samples the replay held out of scoring, by reason (``state.segments``: idle, near_ground,
    tipped, position_jump), from summary.json's ``excluded.by_reason``; a summary from before the airborne
    segmentation has only the ground gate's count."""
    ex = summary.get("excluded")
    per = ex.get("by_reason") if isinstance(ex, dict) else None
    if isinstance(per, dict):
        return {str(k): int(v) for k, v in per.items() if isinstance(v, (int, float)) and v}
    cred = summary.get("credibility") or {}
    return {"ground": int(cred.get("ground_samples") or 0)}


def flight_row(path: Path, name: str, fmt: str, summary: dict, airborne_s: float, n_motors: int | None,
               outdir: Path, wall_s: float) -> dict:
    """The row of a flight that replayed; its WARNINGs and CRITICALs are ``summary["alerts"]``, the
    STATUSTEXTs decoded from the replay's own annotated records."""
    evo = summary.get("evolution") or {}
    cred = summary.get("credibility") or {}
    below = float(evo.get("time_below_gamma_s") or 0.0)
    alerts = summary.get("alerts") or {}
    warn, crit = int(alerts.get("warnings") or 0), int(alerts.get("criticals") or 0)
    excl = excluded_counts(summary)
    v = summary.get("verdict") or {}
    reasons = v.get("reasons") or []
    f = main_finding(summary)
    ap_n, ap_worst = autopilot_cells(summary)
    g = summary.get("generic")
    veh = summary.get("vehicle") or {}
    at = None if f is None else (f.get("started_rel_s") if f.get("started_rel_s") is not None
                                 else f.get("t_rel_s"))
    return {
        "status": "ok", "name": name, "file": str(path), "input_resolved": str(Path(path).resolve()),
        "format": fmt, "sysid": summary.get("vehicle_sysid"), "motors": n_motors,
        "frame": FRAMES.get(n_motors or 0, f"{n_motors} motors" if n_motors else None),
        "duration_s": _f(summary.get("duration_s")), "airborne_s": float(airborne_s),
        "twin": "generic" if g else (summary.get("model") or {}).get("kind"),
        "generic_why": g.get("why") if g else None,
        "verdict": v.get("status"), "verdict_score": _f(v.get("score")),
        "finding_kind": f.get("kind") if f else None, "finding_at_s": _f(at),
        "finding": (f["text"] if f else None) or (reasons[0]["text"] if reasons else None),
        "verdict_line": v.get("line"), "autopilot_alerts": ap_n, "autopilot_worst": ap_worst,
        "vehicle": veh.get("line"),
        "min_c": _f(cred.get("min")), "below_gamma_s": below,
        "below_share": below / airborne_s if airborne_s > 0 else None,
        "warnings": warn, "criticals": crit,
        "alerts_per_h": (warn + crit) / (airborne_s / 3600.0) if airborne_s > 0 else None,
        "evolutions": int(evo.get("accepted") or 0), "kept": int(evo.get("kept") or 0),
        "triggers": int(evo.get("triggers") or 0),
        "excluded_samples": int(sum(excl.values())), "excluded": excl,
        "warnings_log": len(summary.get("warnings") or []),
        "c_reason": cred.get("undefined_reason"),
        "wall_s": float(wall_s), "outdir": str(outdir), "error": None,
    }


def error_row(path: Path, name: str, fmt: str | None, error: str, wall_s: float) -> dict:
    return {"status": "error", "name": name, "file": str(path), "input_resolved": str(Path(path).resolve()),
            "format": fmt, "wall_s": float(wall_s), "error": one_line(error)}


def one_line(text: str, limit: int = 400) -> str:
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."


def worst_key(row: dict) -> tuple:
    """Worst first: the flight's verdict against the model's healthy flights (offline/verdict.py: unlike
    ones first, then without a reference, then healthy-looking; the larger score first), then the largest
    share of airborne time with C below gamma (how much of the flight the twin
    did not trust), then more operator alerts (WARNING + CRITICAL), then the lowest min C; flights where C
    was never computed after every scored one; files that could not be replayed last (no verdict to
    rank), by name. Not alerts per hour: the policy warns once per episode, so a flight that stays below
    gamma throughout gets one WARNING however long it is."""
    if row.get("status") != "ok":
        return (2, 0.0, 0, 0.0, row.get("name", ""))
    mc = row.get("min_c")
    if mc is None:
        return (1, 0.0, 0, 0.0, row.get("name", ""))
    alerts = int(row.get("warnings") or 0) + int(row.get("criticals") or 0)
    status = row.get("verdict")
    order, score = verdict.rank_key({"status": status, "score": row.get("verdict_score")}) if status \
        else (1, 0.0)
    return (0, order, score, -(row.get("below_share") or 0.0), -alerts, mc, row.get("name", ""))


def ranked(rows: list[dict]) -> list[dict]:
    out = sorted(rows, key=worst_key)
    return [{**r, "rank": i + 1} for i, r in enumerate(out)]


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.0f}"
    if isinstance(v, dict):
        return " ".join(f"{k}={n}" for k, n in v.items())
    return str(v)


def _atomic(path: Path, text: str) -> Path:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
    return path


def write_csv(path: Path, rows: list[dict]) -> Path:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(COLUMNS)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in COLUMNS])
    return _atomic(path, buf.getvalue())


def _md(v, spec: str = ".3g") -> str:
    return "-" if v is None else format(v, spec) if isinstance(v, float) else str(v)


def markdown(rows: list[dict], gamma: float | None) -> str:
    ok = sum(1 for r in rows if r.get("status") == "ok")
    g = f" {gamma:g}" if gamma is not None else ""
    lines = [f"# Fleet replay: {len(rows)} files, {ok} replayed, {len(rows) - ok} failed", "",
             "Worst first: the verdict against the model's healthy held-out flights (unlike them first, "
             f"the larger evidence ratio first), then share of airborne time with C below gamma{g}, then "
             "operator alerts (WARNING + CRITICAL), then min C; flights where C was never computed, then "
             "failed files, last.", "",
             "| # | flight | format | vehicle | twin | duration s | airborne s | verdict | finding | min C "
             "| below gamma s | WARN | CRIT | autopilot | evolutions | excluded | error |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        name = r.get("name", "")
        if r.get("status") == "ok":
            link = f"[{name}]({name}/report.png)" if (Path(r["outdir"]) / "report.png").exists() else name
            veh = " ".join(x for x in (f"sysid {r['sysid']}" if r.get("sysid") else "", r.get("frame") or "")
                           if x) or "-"
            share = r.get("below_share")
            below = _md(r.get("below_gamma_s"), ".1f") + (f" ({share:.0%})" if share is not None else "")
            note = (r.get("c_reason") or "").replace("|", "/")
            lines.append(f"| {r.get('rank', '')} | {link} | {r.get('format') or '-'} | {veh} | "
                         f"{_twin(r)} | {_md(r.get('duration_s'), '.0f')} | "
                         f"{_md(r.get('airborne_s'), '.0f')} | {_verdict(r)} | {_finding(r)} | "
                         f"{_md(r.get('min_c'))} | {below} | {r['warnings']} | {r['criticals']} | "
                         f"{_autopilot(r)} | {r['evolutions']} | {_excluded(r)} | {note} |")
        else:
            err = (r.get("error") or "").replace("|", "/")
            lines.append(f"| {r.get('rank', '')} | {name} | {r.get('format') or '-'} | - | - | - | - | - | - "
                         f"| - | - | - | - | - | - | - | **failed**: {err} |")
    return "\n".join(lines) + "\n"


def _verdict(row: dict) -> str:
    line = (row.get("verdict_line") or row.get("verdict") or "-").replace("|", "/")
    return line if row.get("verdict") != "unknown" else "no healthy reference" + (
        f": {row['finding']}" if row.get("finding") else "")


def _twin(row: dict) -> str:
    return "**generic**" if row.get("twin") == "generic" else (row.get("twin") or "-")


def _finding(row: dict) -> str:
    if not row.get("finding"):
        return "-"
    at = f" at {row['finding_at_s']:.1f} s" if row.get("finding_at_s") is not None else ""
    return f"{_kind_and_text(row)}{at}".replace("|", "/")


def _kind_and_text(row: dict) -> str:
    """"motor_limit: motor 2 stopped", without repeating a kind the text already starts with."""
    kind, text = row.get("finding_kind") or "", row.get("finding") or ""
    return text if text.startswith(kind.replace("_", " ")) else f"{kind}: {text}"


def _autopilot(row: dict) -> str:
    n = row.get("autopilot_alerts")
    if n is None:
        return "-"
    worst = row.get("autopilot_worst")
    return f"{n}" + (f" (worst {worst})".replace("|", "/") if worst else "")


def _excluded(row: dict) -> str:
    per = row.get("excluded") or {}
    parts = ", ".join(f"{k} {v}" for k, v in per.items())
    return f"{row.get('excluded_samples', 0)}" + (f" ({parts})" if parts else "")


def write_markdown(path: Path, rows: list[dict], gamma: float | None) -> Path:
    return _atomic(path, markdown(rows, gamma))


def console_line(row: dict, done: int, total: int) -> str:
    """One line per finished flight (the fleet's terminal output)."""
    head = f"[{done}/{total}] {row.get('name')}"
    if row.get("status") != "ok":
        return f"{head}: FAILED: {row.get('error')}"
    mc = row.get("min_c")
    return (f"{head}: {row.get('format')} {row.get('frame') or '-'}, {_md(row.get('duration_s'), '.0f')} s "
            f"({_md(row.get('airborne_s'), '.0f')} s airborne), min C {_md(mc, '.3f')}, below gamma "
            f"{row['below_gamma_s']:.1f} s, {row['warnings']} WARNING {row['criticals']} CRITICAL, "
            f"{row['evolutions']} evolutions ({row['wall_s']:.1f} s)"
            + (" [generic twin]" if row.get("twin") == "generic" else "")
            + (f"; {_kind_and_text(row)}" if row.get("finding_kind") else "")
            + (f"; autopilot {row['autopilot_alerts']} WARNING+" if row.get("autopilot_alerts") else "")
            + (f"; {row['verdict_line']}" if row.get("verdict_line") else ""))
