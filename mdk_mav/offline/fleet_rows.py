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

COLUMNS = ("rank", "status", "name", "file", "format", "sysid", "motors", "frame", "duration_s", "airborne_s",
           "verdict", "verdict_score", "finding", "min_c", "below_gamma_s", "below_share", "warnings",
           "criticals", "alerts_per_h", "evolutions", "kept", "triggers", "excluded_samples", "excluded",
           "warnings_log", "wall_s", "cpu_s", "outdir", "error")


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
    return {
        "status": "ok", "name": name, "file": str(path), "input_resolved": str(Path(path).resolve()),
        "format": fmt, "sysid": summary.get("vehicle_sysid"), "motors": n_motors,
        "frame": FRAMES.get(n_motors or 0, f"{n_motors} motors" if n_motors else None),
        "duration_s": _f(summary.get("duration_s")), "airborne_s": float(airborne_s),
        "verdict": v.get("status"), "verdict_score": _f(v.get("score")),
        "finding": reasons[0]["text"] if reasons else None, "verdict_line": v.get("line"),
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
             "| # | flight | format | vehicle | duration s | airborne s | verdict | min C | below gamma s "
             "| WARN | CRIT | evolutions | excluded | error |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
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
                         f"{_md(r.get('duration_s'), '.0f')} | {_md(r.get('airborne_s'), '.0f')} | "
                         f"{_verdict(r)} | {_md(r.get('min_c'))} | {below} | {r['warnings']} | "
                         f"{r['criticals']} | {r['evolutions']} | {_excluded(r)} | {note} |")
        else:
            err = (r.get("error") or "").replace("|", "/")
            lines.append(f"| {r.get('rank', '')} | {name} | {r.get('format') or '-'} | - | - | - | - | - | - "
                         f"| - | - | - | - | **failed**: {err} |")
    return "\n".join(lines) + "\n"


def _verdict(row: dict) -> str:
    line = (row.get("verdict_line") or row.get("verdict") or "-").replace("|", "/")
    return line if row.get("verdict") != "unknown" else "no healthy reference" + (
        f": {row['finding']}" if row.get("finding") else "")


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
            + (f"; {row['verdict_line']}" if row.get("verdict_line") else ""))
