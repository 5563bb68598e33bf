"""The post-flight analyzers ArduPilot users install from PyPI, and mdk-mav, side by side on the shared logs.

    nice -n 10 python3 bench/analyzers.py [--only NAME,...] [--logs GLOB] [--out docs/RESULTS.md]

Tools (each optional: a missing one is named and skipped; install with ``pip install flightdx
ardupilot-mcp agomax``):
  * flightdx 0.1.0 - ``parse_dataflash`` + ``analyze_log`` (its CLI's path); DataFlash only. An alert = an
    incident of severity warning or critical, at its ``t_start``.
  * ardupilot-mcp 1.0.0 - ``parse_bin`` / ``parse_tlog`` + ``orchestrator.diagnose`` (what its MCP tool
    ``analyze_log`` returns). An alert = a finding of severity warn or critical; its time is the evidence's
    ``time_start_s`` (findings without one - parameter audits - are counted, with no time).
  * agomax 0.2.1 - no log reader: it scores rows of MAVLink-named columns (roll pitch yaw rollspeed ...
    airspeed throttle climb). The bench builds them at 10 Hz from the log (attitude, body rates, ground
    speed, mean motor output, climb), as its live mode learns: the first 500 rows (``learn.rows``), then
    ``detect.score`` with its shipped rules (PHASE "ON MISSION", as its drone adapter sets). An alert = an
    episode of anomalous rows (gaps under 1 s merged).
  * mdk-mav replay (bundled model; ``--no-evolve``): the CLI as a user runs it; a refusal (exit 2) is
    reported with its reason. ``--force-rate``: the same model forced onto the log's grid (not comparable).
  * generic twin (this branch): the Twin with ``model/generic.py`` at the log's rate, extras bound
    (the Twin's rows), its error levels from the log's first airborne minute (a third at most:
    bench/generic.py ``warmup``), default config, frozen: what ``replay`` can run once it is wired.
  mdk-mav alerts = the STATUSTEXTs of severity WARNING or worse.
Times: seconds after the log's first attitude record, on the autopilot clock (each tool's times are mapped
onto it: flightdx through its own ATT records, ardupilot-mcp by its ``start_time_s``). Upset = the first
|roll| or |pitch| > 60 deg; lead = upset - first alert (positive: before it). Healthy flights: the ones
SOURCES.md calls healthy (CUAV good, Erle 5-12-2014_218); every alert there is false.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
SHARED = ROOT.parent / "shared"
LOGS = ["logs/ardupilot_erle/*", "logs/ardupilot_cuav/*", "logs/ardupilot_sitl/*", "logs/px4/*.ulg",
        "tlogs/real/*.tlog"]
CONDITION = {"hover_good": "healthy", "line_good": "healthy", "5-12-2014_218": "healthy",
             "cut20mm": "prop cut 20 mm", "GPS_issues": "GPS problems", "Loiter_RTL": "tips over landing",
             "ALT_HOLD": "no GPS", "land_mode": "land tests, no GPS", "6-3-2014": "no GPS",
             "_m": "motor stops",
             "10-11-2014": "tips over at the end", "15-12-2014": "tips over", "22-12-2014": "tips over",
             ".ulg": "format test", ".tlog": "GCS tlog"}
TOOLS = ("flightdx", "ardupilot-mcp", "agomax", "mdk-mav replay", "mdk-mav --force-rate", "generic twin")


def condition(name: str) -> str:
    return next((c for k, c in CONDITION.items() if k in name), "")


def episodes(t: np.ndarray, flag: np.ndarray, gap_s: float = 1.0) -> list[float]:
    """Start times of runs of True in ``flag``, runs closer than ``gap_s`` merged."""
    starts, last = [], None
    for ti, f in zip(t.tolist(), flag.tolist(), strict=True):
        if not f:
            continue
        if last is None or ti - last > gap_s:
            starts.append(ti)
        last = ti
    return starts


def attitude(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(t boot s, (n, 3) roll pitch yaw rad) of the log's attitude stream (tlog: ATTITUDE's boot ms)."""
    from mdk_mav.config import Config

    if path.suffix.lower() == ".tlog":
        from pymavlink import mavutil

        conn = mavutil.mavlink_connection(str(path))
        rows = []
        while (m := conn.recv_match(type="ATTITUDE")) is not None:
            rows.append((m.time_boot_ms / 1000.0, m.roll, m.pitch, m.yaw))
        a = np.asarray(rows, dtype=float).reshape(-1, 4)
        return a[:, 0], a[:, 1:]
    from mdk_mav.sources.detect import detect
    from mdk_mav.state.onboard import read

    lg = read(path, detect(path).kind, Config().state)
    return lg.streams["attitude"]


def upset_time(t: np.ndarray, att: np.ndarray) -> float | None:
    bad = np.flatnonzero(np.abs(att[:, :2]).max(1) > np.radians(60.0))
    return float(t[bad[0]]) if len(bad) else None


# ------------------------------------------------------------------------------------------ the tools
class Refused(Exception):
    """The product said no, in one line (the cell shows the line)."""


def run_flightdx(path: Path) -> list[float]:
    from flightdx.engine.report_builder import analyze_log
    from flightdx.parsers.dataflash import parse_dataflash

    if path.suffix.lower() in (".tlog", ".ulg"):
        raise RuntimeError("reads DataFlash only")
    parsed = parse_dataflash(str(path))
    att = parsed.messages.get("ATT") or []
    key = "TimeUS" if att and "TimeUS" in att[0] else "TimeMS"
    scale = 1e-6 if key == "TimeUS" else 1e-3
    off = float(np.median([r[key] * scale - r["t"] for r in att])) if att else 0.0  # its clock -> boot
    tl = analyze_log(parsed)
    return [i.t_start + off for i in tl.incidents if i.severity in ("warning", "critical")]


def run_ardupilot_mcp(path: Path) -> list[float | None]:
    from ardupilot_mcp.orchestrator import diagnose
    from ardupilot_mcp.parser import parse_bin
    from ardupilot_mcp.tlog import is_tlog, parse_tlog

    if path.suffix.lower() == ".ulg":
        raise RuntimeError("reads DataFlash and tlogs only")
    log = parse_tlog(str(path)) if is_tlog(str(path)) else parse_bin(str(path))
    rep = diagnose(log)
    off = log.meta.start_time_s or 0.0
    return [None if f.evidence.time_start_s is None else f.evidence.time_start_s + off
            for f in rep.findings if f.severity.value in ("warn", "critical")]


def agomax_rows(path: Path):
    """(t, DataFrame) of agomax's columns at 10 Hz on the boot clock (zero-order hold)."""
    import pandas as pd

    from mdk_mav.config import Config

    if path.suffix.lower() == ".tlog":
        from pymavlink import mavutil

        conn = mavutil.mavlink_connection(str(path))
        att, hud = [], []
        while (m := conn.recv_match(type=["ATTITUDE", "VFR_HUD"])) is not None:
            if m.get_type() == "ATTITUDE":
                att.append((m.time_boot_ms / 1e3, m.roll, m.pitch, m.yaw, m.rollspeed, m.pitchspeed,
                            m.yawspeed))
            else:
                hud.append((m._timestamp, m.groundspeed, m.throttle, m.climb))
        a = np.asarray(att, float)
        h = np.asarray(hud, float).reshape(-1, 4)
        t = np.arange(a[0, 0], a[-1, 0], 0.1)
        ia = np.clip(np.searchsorted(a[:, 0], t, "right") - 1, 0, len(a) - 1)
        cols = dict(zip(("roll", "pitch", "yaw", "rollspeed", "pitchspeed", "yawspeed"), a[ia, 1:].T,
                        strict=True))
        if len(h):  # VFR_HUD has no boot time: spread over the ATTITUDE span in arrival order
            ih = np.clip((np.arange(len(t)) * len(h) // len(t)), 0, len(h) - 1)
            cols.update(airspeed=h[ih, 1], throttle=h[ih, 2], climb=h[ih, 3])
    else:
        from mdk_mav.sources.detect import detect
        from mdk_mav.state.onboard import read

        lg = read(path, detect(path).kind, Config().state)
        ta, a = lg.streams["attitude"]
        t = np.arange(ta[0], ta[-1], 0.1)

        def hold(name, k=None):
            if not lg.has(name):
                return None
            ts, v = lg.streams[name]
            return v[np.clip(np.searchsorted(ts, t, "right") - 1, 0, len(ts) - 1)]

        att = hold("attitude")
        rates = hold("rates")
        vel = hold("velocity")
        mot = hold(lg.motor_stream) if lg.motor_stream else None
        cols = dict(zip(("roll", "pitch", "yaw"), att.T, strict=True))
        cols.update(zip(("rollspeed", "pitchspeed", "yawspeed"),
                        (rates if rates is not None else np.zeros((len(t), 3))).T, strict=True))
        cols["airspeed"] = np.hypot(vel[:, 0], vel[:, 1]) if vel is not None else np.zeros(len(t))
        cols["climb"] = -vel[:, 2] if vel is not None else np.zeros(len(t))
        if mot is not None:
            frac = mot.mean(1) if lg.motor_stream == "motors_scaled" else (mot.mean(1) - 1000.0) / 1000.0
            cols["throttle"] = 100.0 * np.clip(frac, 0, 1)
        else:
            cols["throttle"] = np.full(len(t), 50.0)
    df = pd.DataFrame(cols)
    df["PHASE"] = "ON MISSION"
    for c in ("GPS_status", "Gyro_status", "Accel_status", "Baro_status"):
        df[c] = 1
    return t, df


def run_agomax(path: Path) -> list[float]:
    from agomax import api
    from agomax.core import detect

    t, df = agomax_rows(path)
    learn = 500  # configs/live.yaml learn.rows
    if len(df) <= learn + 10:
        raise RuntimeError(f"{len(df)} rows at 10 Hz: fewer than its 500-row baseline")
    pack, _, _ = detect.fit(df.iloc[:learn], api.COLUMNS_YAML, params={"scale_features": False,
                                                                      "threshold_mode": "percentile"})
    res = detect.score(pack, df.iloc[learn:].reset_index(drop=True), api.COLUMNS_YAML, api.RULES_YAML)
    return episodes(t[learn:], res["anomaly"].to_numpy() > 0)


def run_replay(path: Path, force: bool) -> list[float]:
    out = Path(tempfile.mkdtemp(prefix="mdk-analyzers-"))
    try:
        cmd = [sys.executable, "-m", "mdk_mav", "replay", str(path), "-o", str(out / "r"), "--no-evolve",
               "--no-plot", "-q"] + (["--force-rate"] if force else [])
        p = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
        if p.returncode != 0:
            line = (p.stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1]
            why = line.removeprefix("mdk-mav: error: ").split(": ", 1)[-1]
            raise Refused(why.split(": train")[0].replace("streams run at", "refused:")[:70])
        summ = json.loads((out / "r" / "summary.json").read_text())
        t0 = float(np.loadtxt(out / "r" / "credibility.csv", delimiter=",", skiprows=1, usecols=0,
                              max_rows=1))
        return [t0 + s["t_rel_s"] for s in summ["alerts"]["statustexts"] if s["severity"] in ("WARNING",
                                                                                             "CRITICAL")]
    finally:
        shutil.rmtree(out, ignore_errors=True)


def run_generic(path: Path) -> list[float]:
    from mdk_mav.config import Config
    from mdk_mav.model.generic import Generic
    from mdk_mav.offline.runner import replay_config
    from mdk_mav.offline.warmup import warmup  # the first airborne minute (a third at most): the levels
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.twin.batch import run_twin

    cfg = replay_config(Config(), no_evolve=True)
    s = assemble_log(path, cfg.state)
    n = s.segments[0].X.shape[1] - 6
    g = Generic(n_motors=n).at_rate(s.rate_hz, (cfg.credibility.horizon,))  # the Twin builds its rows
    warm, _ = warmup(s, cfg)
    if warm:
        g.levels_from(warm, (cfg.credibility.horizon,))
    run = run_twin(g, cfg, s)
    return [t for t, sev, _ in run.statustexts() if sev <= 4]  # MAV_SEVERITY WARNING or worse


RUNNERS = {"flightdx": (run_flightdx, "flightdx"), "ardupilot-mcp": (run_ardupilot_mcp, "ardupilot_mcp"),
           "agomax": (run_agomax, "agomax"), "mdk-mav replay": (lambda p: run_replay(p, False), None),
           "mdk-mav --force-rate": (lambda p: run_replay(p, True), None), "generic twin": (run_generic, None)}


def available(tool: str) -> bool:
    import importlib.util

    mod = RUNNERS[tool][1]
    return mod is None or importlib.util.find_spec(mod) is not None


def measure(path: Path, tool: str, t_att0: float, upset: float | None) -> dict:
    t0 = time.perf_counter()
    try:
        times = RUNNERS[tool][0](path)
    except Exception as e:  # noqa: BLE001 -- a tool that fails on a log is a table cell, not a crash
        what = str(e) if isinstance(e, (Refused, RuntimeError)) else f"{type(e).__name__}: {e}"
        return {"error": what[:100], "wall": time.perf_counter() - t0}
    timed = sorted(t - t_att0 for t in times if t is not None)
    first = timed[0] if timed else None
    lead = None
    if upset is not None:
        before = [t for t in timed if t <= upset - t_att0]
        lead = (upset - t_att0 - before[0]) if before else None
    return {"n": len(times), "untimed": sum(t is None for t in times), "first": first, "lead": lead,
            "wall": time.perf_counter() - t0}


def cell(r: dict) -> str:
    if "error" in r:
        return f"- ({r['error']})"
    if not r["n"]:
        return "0"
    s = f"{r['n']}" + (f" ({r['untimed']} untimed)" if r["untimed"] else "")
    if r["first"] is not None:
        s += f" @{r['first']:.1f}"
    if r["lead"] is not None:
        s += f", lead {r['lead']:.1f}"
    return s


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--only", help="comma-separated tools (default: all but mdk-mav --force-rate)")
    ap.add_argument("--logs", help="one glob under ../shared instead of the default sets")
    ap.add_argument("--out", help="append the section to this file (docs/RESULTS.md)")
    ap.add_argument("--cache", default="/tmp/mdk-analyzers.json",
                    help="results kept per (log, tool, file size); a rerun measures only what is missing")
    ap.add_argument("--fresh", action="store_true", help="ignore the cache")
    a = ap.parse_args(argv)
    import torch

    from mdk_mav import process

    process.configure()
    torch.set_num_threads(1)
    default = [t for t in TOOLS if t != "mdk-mav --force-rate"]  # opt-in: a second replay per log
    tools = [t for t in TOOLS if (t in a.only.split(",") if a.only else t in default)]
    missing = [t for t in tools if not available(t)]
    tools = [t for t in tools if t not in missing]
    if missing:
        print(f"not installed (skipped): {', '.join(missing)} - pip install flightdx ardupilot-mcp agomax")
    paths = [p for g in ([a.logs] if a.logs else LOGS) for p in sorted(SHARED.glob(g))
             if p.suffix.lower() in (".bin", ".ulg", ".tlog")]
    if not paths:
        print(f"no logs under {SHARED}")
        return 2
    cache_path = Path(a.cache)
    cache = {} if a.fresh or not cache_path.exists() else json.loads(cache_path.read_text())
    rows = []
    for p in paths:
        t, att = attitude(p)
        up = upset_time(t, att)
        res = {}
        for tool in tools:
            key = f"{p}|{p.stat().st_size}|{tool}"
            if key not in cache:
                cache[key] = measure(p, tool, float(t[0]), up)
                cache_path.write_text(json.dumps(cache))
            res[tool] = cache[key]
        rows.append((p, up - float(t[0]) if up is not None else None, res))
        print(f"{p.name}: upset {rows[-1][1]}; " + "; ".join(f"{k} {cell(v)}" for k, v in res.items()),
              flush=True)
    lines = ["## Post-flight analyzers side by side\n",
             f"bench/analyzers.py, {time.strftime('%Y-%m-%d %H:%M')}, {platform.node()} ({os.cpu_count()} "
             f"cores, load {os.getloadavg()[0]:.1f}); cells: alerts (WARNING or worse) @first s, lead s "
             "before the upset; times from the log's first attitude record.\n",
             "| log | condition | upset s | " + " | ".join(tools) + " |",
             "|---|---|---|" + "---|" * len(tools)]
    for p, up, res in rows:
        lines.append(f"| {p.name} | {condition(p.name)} | {'-' if up is None else f'{up:.1f}'} | "
                     + " | ".join(cell(res[t]) for t in tools) + " |")
    lines += ["", "| tool | healthy flights alerting | false alerts (healthy) | upsets alerted before | "
                  "median lead s | logs refused | wall s total |", "|---|---|---|---|---|---|---|"]
    for tool in tools:
        rs = [(p, up, res[tool]) for p, up, res in rows]
        ok = [(p, up, r) for p, up, r in rs if "error" not in r]
        healthy = [r for p, _, r in ok if condition(p.name) == "healthy"]
        n_healthy = sum(1 for p, _, _ in rs if condition(p.name) == "healthy")
        ups = [r for _, up, r in ok if up is not None]
        leads = [r["lead"] for r in ups if r["lead"] is not None]
        lines.append(f"| {tool} | {sum(1 for r in healthy if r['n'])} of {len(healthy)} read ({n_healthy}) | "
                     f"{sum(r['n'] for r in healthy)} | {len(leads)} of {len(ups)} | "
                     f"{np.median(leads):.1f} | " if leads else
                     f"| {tool} | {sum(1 for r in healthy if r['n'])} of {len(healthy)} read ({n_healthy}) | "
                     f"{sum(r['n'] for r in healthy)} | 0 of {len(ups)} | - | ")
        lines[-1] += f"{len(rs) - len(ok)} | {sum(r['wall'] for _, _, r in rs):.1f} |"
    if missing:
        lines.append(f"\nNot installed, not measured: {', '.join(missing)}.")
    text = "\n".join(lines)
    print(text)
    if a.out:
        with open(a.out, "a") as fh:
            fh.write("\n" + text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
