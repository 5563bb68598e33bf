"""What ``inspect`` says beyond the state: which extra signals a log has and where from, and the autopilot's
health timeline (:mod:`mdk_mav.state.health`)."""

from __future__ import annotations

from mdk_mav.layout import EXTRA_GROUPS
from mdk_mav.state.assembly_inputs import SOURCES

# tlog: the messages each group comes from (SOURCES keys), in the order the assembler prefers them
_MAVLINK = {"att_target": ("ATTITUDE_TARGET", "NAV_CONTROLLER_OUTPUT"), "rates": ("ATTITUDE",),
            "rates_target": ("ATTITUDE_TARGET_RATES",)}
_MISSING_WHY = {
    "att_target": "the twin runs without the autopilot's attitude setpoint",
    "rates": "the twin runs without body rates",
    "rates_target": "the twin runs without the rate setpoint",
    "velocity": "the twin runs without velocities",
}
TIMELINE_MAX = 12  # events shown in the terminal table (the JSON has them all)


def extras_tlog(counts: dict, position_source: str | None) -> dict:
    """{group: {available, source}} from a tlog's message counts and the position source."""
    out = {}
    for g in EXTRA_GROUPS:
        opts = _MAVLINK.get(g, ())
        if g == "velocity":
            opts = ("GLOBAL_POSITION_INT",) if position_source == "global" else ("LOCAL_POSITION_NED",)
        src = next((SOURCES[k][1] for k in opts if counts.get(k.removesuffix("_RATES"))), None)
        out[g] = {"available": src is not None, "source": src}
    return out


def extras_onboard(sources: dict, has) -> dict:
    """{group: {available, source}} from an onboard log's streams."""
    return {g: {"available": bool(has(g)), "source": sources.get(g) if has(g) else None}
            for g in EXTRA_GROUPS}


def health_block(events) -> dict:
    """The timeline for the JSON report: counts by kind and every event."""
    by_kind: dict[str, int] = {}
    for e in events:
        by_kind[e.kind] = by_kind.get(e.kind, 0) + 1
    return {"count": len(events), "by_kind": by_kind,
            "events": [{"t": round(e.t, 3), "kind": e.kind, "severity": e.severity, "text": e.text,
                        "source": e.source, **({"value": e.value} if e.value is not None else {})}
                       for e in events]}


def format_lines(r: dict) -> list[str]:
    """The terminal lines for the extras and the health timeline."""
    lines = []
    ex = r.get("extras")
    if ex:
        lines += ["", f"{'extra':<14}{'available':<11}source"]
        for g, e in ex.items():
            src = e["source"] or f"- ({_MISSING_WHY[g]})"
            lines.append(f"{g:<14}{'yes' if e['available'] else 'no':<11}{src}")
    h = r.get("health")
    if h is not None:
        from mdk_mav.state.health import SEVERITY_NAMES

        kinds = ", ".join(f"{k} {n}" for k, n in sorted(h["by_kind"].items()))
        lines += ["", f"health      {h['count']} autopilot event(s)" + (f": {kinds}" if kinds else "")]
        ev = h["events"]
        t0 = r.get("t0_s") or 0.0
        shown = _pick(ev, TIMELINE_MAX)
        for e in shown:
            sev = SEVERITY_NAMES.get(e["severity"], "?")
            lines.append(f"  {e['t'] - t0:8.1f} s  {sev:<10}{e['kind']:<11}{e['text']}")
        if len(shown) < len(ev):
            lines.append(f"  ... {len(ev) - len(shown)} more (--json lists them all)")
    return lines


def _pick(events: list[dict], n: int) -> list[dict]:
    """The ``n`` most severe events (ties: the earliest), shown in time order."""
    if len(events) <= n:
        return events
    order = sorted(range(len(events)), key=lambda i: (events[i]["severity"], events[i]["t"]))[:n]
    return [events[i] for i in sorted(order)]
