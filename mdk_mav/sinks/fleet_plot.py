"""fleet.png: one figure to scan a fleet replay, one row per flight, worst at the top.

Left: the share of airborne time with C below gamma (bar, coloured by what the operator was told: no
alert, WARNINGs, a CRITICAL), labelled with the seconds and the alert counts. Right: the flight's min C
against gamma. A file that could not be replayed is a grey hatched row with its error.
"""

from __future__ import annotations

import os
from pathlib import Path

QUIET, WARNED, CRITICAL, FAILED = "tab:orange", "tab:red", "darkred", "0.75"


def bar_colour(row: dict) -> str:
    if row.get("status") != "ok":
        return FAILED
    if row.get("criticals"):
        return CRITICAL
    return WARNED if row.get("warnings") else QUIET


def _label(row: dict) -> str:
    name = str(row.get("name", ""))
    name = name if len(name) <= 40 else "..." + name[-37:]
    return f"{name} ({row.get('format') or '?'})"


def _text(row: dict) -> str:
    if row.get("status") != "ok":
        err = str(row.get("error") or "")
        if row.get("file"):  # the row's label names the file already: keep the width for the reason
            err = err.replace(str(row["file"]), Path(row["file"]).name)
        return "FAILED: " + (err if len(err) <= 90 else err[:87] + "...")
    if row.get("min_c") is None:
        return f"C never computed; {row.get('airborne_s') or 0:.0f} s airborne"
    return (f"{row['below_gamma_s']:.0f} s of {row.get('airborne_s') or 0:.0f} s airborne; "
            f"{row['warnings']} WARN, {row['criticals']} CRIT, {row['evolutions']} evolutions")


def plot_fleet(path: str | Path, rows: list[dict], gamma: float | None, title: str | None = None) -> Path:
    """``rows`` in display order (worst first), as ``offline.fleet_rows.ranked`` gives them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    n = max(len(rows), 1)
    fig, (ax, axc) = plt.subplots(1, 2, sharey=True, figsize=(13, 1.6 + 0.32 * n),
                                  gridspec_kw={"width_ratios": [4, 1]}, layout="constrained")
    ys = list(range(len(rows)))
    for y, r in zip(ys, rows, strict=True):
        ok = r.get("status") == "ok"
        share = (r.get("below_share") or 0.0) if ok else 1.0
        ax.barh(y, 100.0 * min(share, 1.0), color=bar_colour(r), hatch=None if ok else "//",
                edgecolor="0.4" if not ok else None, height=0.7)
        ax.text(1.0, y, _text(r), va="center", ha="left", fontsize=8, color="black",
                bbox={"facecolor": "white", "alpha": 0.75, "edgecolor": "none", "pad": 1})  # readable on red
        mc = r.get("min_c")
        if ok and mc is not None:
            axc.plot([mc], [y], "o", color=bar_colour(r), ms=6)
        elif not ok:
            axc.text(0.5, y, "failed", va="center", ha="center", fontsize=7, color="0.4",
                     transform=axc.get_yaxis_transform())
    ax.set_yticks(ys, [_label(r) for r in rows], fontsize=8)
    ax.set_ylim(len(rows) - 0.5, -0.5)  # worst at the top
    ax.set_xlim(0, 100)
    ax.set_xlabel("airborne time with C below gamma [%]")
    ax.grid(axis="x", alpha=0.3)
    handles = [Patch(color=QUIET, label="no alert"), Patch(color=WARNED, label="WARNING sent"),
               Patch(color=CRITICAL, label="CRITICAL sent"),
               Patch(facecolor=FAILED, hatch="//", edgecolor="0.4", label="not replayed")]
    cs = [r["min_c"] for r in rows if r.get("status") == "ok" and r.get("min_c") is not None]
    lo = min([0.0, *cs])
    axc.set_xlim(lo - 0.05, 1.02)
    if gamma is not None:
        handles.append(axc.axvline(gamma, color="k", ls="--", lw=1, label=f"gamma {gamma:g}"))
    fig.legend(handles=handles, fontsize=8, loc="outside lower center", ncol=len(handles))
    axc.set_xlabel("min C")
    axc.grid(axis="x", alpha=0.3)
    ok = sum(1 for r in rows if r.get("status") == "ok")
    fig.suptitle(title or f"fleet replay: {len(rows)} files, {ok} replayed, {len(rows) - ok} failed "
                          "(worst first)", fontsize=11)
    path = Path(path)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    os.replace(tmp, path)
    return path
