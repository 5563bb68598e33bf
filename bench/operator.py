"""The operator table: what the GCS receives (WARNING / CRITICAL STATUSTEXTs), flight by flight.

    python3 bench/operator.py [--model PATH] [--tlogs DIR] [--extra TLOG ...] [--test TLOG ...]
        [--real PATH ...] [--twins frozen evolving] [--kh K ...] [--k1 K ...] [--md FILE] [--cache DIR]
        [--exclude NAME:A-B ...]

Flights: the simulated fault flights of DIR (default: this repo's tlogs/), the held-out nominal ones
(val_nominal, sample_short, plus --extra; --test ones are judged but set no threshold), and real logs
(default: ../shared/logs/ardupilot_erle/*); any log ``offline.runner.prepare`` cannot read is skipped
with one line (DataFlash .BIN until the reader for it lands). train_nominal is the bundled model's
training flight and is left out.

Per flight and twin (frozen; evolving = inline evolution as in replay), for each detector:
  shipped  what replay and the daemon send with the default config (credibility.detector cusum): the
           twin's own CUSUM on the H-step error, h from the model's calibration (or the default);
  C        the window policy: evolution.gamma / alert_after_s on C (credibility.detector window);
  C fast   the same policy on C with alert_after_s 0.5 s and the highest threshold (0.01 steps)
           that gives no false WARNING on the nominal simulated time - the windowed mean at its best;
  CUSUM    detector.cusum on the per-sample H-step residual ||e_H|| / horizon_error_scale (C's H-step
           Error term sample by sample), optionally OR-ed with one on the one-step residual; the alarm
           goes to the same AlertPolicy, with alert_after_s 0 (the CUSUM is its own evidence accumulator).
           k from --kh / --k1, h = 1.05 x the largest CUSUM value on the nominal simulated time; the
           (k1, kh) with the smallest worst latency wins (ties: fewer leave-one-out false WARNINGs, i.e.
           each nominal flight judged at the h of the others).
Nominal simulated time = the held-out nominal flights plus the fault flights before their onsets (all
unseen by the model). Latency: first WARNING at or after the onset, from the onset and from the moment
the fault reached 10 % (motor thrust / battery voltage, sim.faults' linear ramp; abrupt = onset).
Recovery: seconds from the fault being fully in (onset + ramp) to C >= gamma held for alert_after_s.
Wind is a disturbance: its WARNINGs are listed, not counted false, and it must never give CRITICAL.
"""

from __future__ import annotations

import argparse
import hashlib
import math
import os
import pickle
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
SIM_FAULTS = [("fault_motor", "motor decay"), ("fault_motor_abrupt", "abrupt motor loss"),
              ("fault_battery", "battery sag"), ("fault_wind", "wind"), ("fault_payload", "payload change"),
              ("fault_stuck", "stuck motor")]
NOT_SIMULATED: list[str] = []
NOMINAL = ["val_nominal", "sample_short"]
# The one unhealthy stretch of the real flights (SOURCES.md): the tip-over at the first landing and the
# time on its back until the re-arm, seconds since the log's first sample. Not nominal time.
DEFAULT_EXCLUDE = {"6-11-2014_Loiter_RTL": (25.0, 55.0)}
C_FAST_AFTER_S = 0.5


def _cache_key(path: Path, model_path: Path, twin: str, tag: str = "") -> str:
    h = hashlib.sha1(tag.encode())
    for p in (path, model_path):
        st = p.stat()
        h.update(f"{p.resolve()}:{st.st_size}:{st.st_mtime_ns}".encode())
    src = REPO / "mdk_mav"
    for f in sorted(src.rglob("*.py")):  # a changed twin must not reuse an old trace
        h.update(f.read_bytes())
    h.update(twin.encode())
    return h.hexdigest()[:16]


def load_flight(path: Path, cfg, model, model_path: Path, twins: list[str], cache: Path | None,
                tag: str = ""):
    """{twin: Trace} and the prepared log, or a one-line reason it cannot be read."""
    from mdk_mav.errors import MdkError
    from mdk_mav.offline import operator as op
    from mdk_mav.offline import runner

    traces = {}
    prep = None
    for twin in twins:
        f = cache / f"{path.stem}-{_cache_key(path, model_path, twin, tag)}.pkl" if cache else None
        if f is not None and f.is_file():
            traces[twin] = pickle.loads(f.read_bytes())
            continue
        if prep is None:
            try:
                prep = runner.prepare(path, cfg, model=model)
            except MdkError as e:
                return None, str(e).splitlines()[0]
        tcfg = prep.cfg if twin == "evolving" else prep.cfg.replace("evolution", enabled=False)
        traces[twin] = op.run_trace(prep.model, tcfg, prep.series)
        if f is not None:
            f.write_bytes(pickle.dumps(traces[twin]))
    return traces, None


def calibration_lines(cal: dict) -> list[str]:
    from mdk_mav.training import calibrate as calibration

    return calibration.describe(cal)


def fmt(v, nd=2, none="-"):
    if v is None:
        return none
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if math.isinf(v):
            return "never"
        return f"{v:.{nd}f}"
    return str(v)


def chan_text(chans) -> str:
    names = {"zh": "H-step", "z1": "one-step"}
    return ", ".join(f"{names[a]} k {k:g} h {h:.2f}" for a, k, h in chans)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--model", type=Path, default=None)
    ap.add_argument("--tlogs", type=Path, default=REPO / "tlogs")
    ap.add_argument("--extra", type=Path, nargs="*", default=[], help="more held-out nominal flights")
    ap.add_argument("--test", type=Path, nargs="*", default=[],
                    help="nominal flights judged only: no threshold is set on them (out of sample)")
    ap.add_argument("--real", type=Path, nargs="*", default=None,
                    help="real logs (files or directories); default ../shared/logs/ardupilot_erle")
    ap.add_argument("--twins", nargs="+", default=["frozen", "evolving"], choices=["frozen", "evolving"])
    ap.add_argument("--kh", type=float, nargs="+", default=[0.06, 0.08, 0.1, 0.12, 0.16],
                    help="CUSUM reference of the H-step channel (units of C's scaled Error term)")
    ap.add_argument("--k1", type=float, nargs="*", default=[0.25, 0.33],
                    help="CUSUM reference of the one-step channel (also tried off)")
    ap.add_argument("--exclude", nargs="*", default=[], help="NAME:A-B seconds since the log's start")
    ap.add_argument("--calibrate", nargs="*", default=None,
                    help="recalibrate the (simulation) model in memory on these held-out nominal flights "
                         "first (names of the nominal flights; default: all of them; none: as stored)")
    ap.add_argument("--alert-after", type=float, default=None,
                    help="gcs.alert_after_s for the policy (and the calibration); default: the config's")
    ap.add_argument("--real-model", type=Path, default=None,
                    help="model for the real logs (a twin of that vehicle: `mdk-mav train` on its flights, "
                         "calibrated on its held-out ones); default --model")
    ap.add_argument("--md", type=Path, default=None)
    ap.add_argument("--cache", type=Path, default=None, help="keep traces here (keyed by file + source)")
    args = ap.parse_args(argv)

    import torch

    from mdk_mav import config
    from mdk_mav.credibility import detector as det
    from mdk_mav.offline import operator as op
    from mdk_mav.offline import runner
    from mdk_mav.sources.sidecar import read_sidecar

    torch.set_num_threads(1)  # a shared 2-core box; the twin's tensors gain nothing from more
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    cfg = runner.replay_config(config.load(None))
    if args.alert_after is not None:
        cfg = cfg.replace("gcs", alert_after_s=args.alert_after)
    model, model_path = runner.load_model(args.model)
    real_model, real_path = runner.load_model(args.real_model) if args.real_model else (model, model_path)
    real_trained = {d.get("file") for d in (real_model.meta.get("data") or {}).get("train", [])}
    if args.cache:
        args.cache.mkdir(parents=True, exist_ok=True)
    exclude = dict(DEFAULT_EXCLUDE)
    for spec in args.exclude:
        name, _, rng = spec.partition(":")
        a, _, b = rng.partition("-")
        exclude[name] = (float(a), float(b))

    flights = []  # (name, kind, group, path)
    for stem, kind in SIM_FAULTS:
        flights.append((stem, kind, "sim fault", args.tlogs / f"{stem}.tlog"))
    for stem in NOMINAL:
        flights.append((stem, "nominal", "sim nominal", args.tlogs / f"{stem}.tlog"))
    for p in args.extra:
        flights.append((p.stem, "nominal", "sim nominal", p))
    for p in args.test:
        flights.append((p.stem, "nominal (test)", "sim test", p))
    real = args.real if args.real is not None else [SHARED / "logs" / "ardupilot_erle"]
    for p in real:
        files = sorted(q for q in p.iterdir() if q.suffix.lower() in (".bin", ".tlog", ".log")) \
            if p.is_dir() else [p]
        for q in files:
            flights.append((q.stem, "real (trained on)" if q.name in real_trained else "real (held out)",
                            "real", q))

    lines: list[str] = []

    def out(s=""):
        print(s, flush=True)
        lines.append(s)

    cal_lines: list[str] = []
    tag = ""
    if args.calibrate is not None:  # the sim model recalibrated on held-out nominal flights, in memory
        from mdk_mav.offline import calibration

        names = args.calibrate or [n for n, _k, g, _p in flights if g == "sim nominal"]
        cfl = []
        for n, _k, _g, p in flights:
            if n in names and p.is_file():
                prep = runner.prepare(p, cfg, model=model)
                cfl.append(calibration.nominal_flight(prep.model, prep.cfg, prep.series, n))
        cal = calibration.calibrate_model(model, cfg, cfl, "bench: held-out nominal simulated flights")
        cal_lines = calibration.describe(cal)
        tag = f"calibrated {cal['factor']:.9g}"
    real_cal = real_model.meta.get("calibration")
    if real_model is not model and real_cal:
        cal_lines += ["real-log model " + line for line in calibration_lines(real_cal)]

    data = {}  # name -> (kind, group, {twin: Trace}, FaultTimes | None, exclude windows)
    skipped = []
    for name, kind, group, path in flights:
        t0 = time.perf_counter()
        if not path.is_file():
            skipped.append(f"{name}: {path} not found")
            continue
        m, mp = (real_model, real_path) if group == "real" else (model, model_path)
        traces, why = load_flight(path, cfg, m, mp, args.twins, args.cache, tag if m is model else "")
        if traces is None:
            skipped.append(f"{name}: cannot read ({why})")
            continue
        tr0 = next(iter(traces.values()))
        ft = op.fault_times(read_sidecar(path), float(tr0.t[0])) if group == "sim fault" else None
        t0_log = float(tr0.t[0])
        ex = [(t0_log + a, t0_log + b) for a, b in [exclude[name]]] if name in exclude else []
        data[name] = (kind, group, traces, ft, ex)
        print(f"# {name}: {len(tr0.t)} samples, {time.perf_counter() - t0:.1f} s", file=sys.stderr,
              flush=True)

    gamma = float(cfg.evolution.gamma)
    hold = float(cfg.gcs.alert_after_s)
    sim_names = [n for n, v in data.items() if v[1] in ("sim fault", "sim nominal")]  # set thresholds
    test_names = [n for n, v in data.items() if v[1] == "sim test"]

    def nominal_mask(tr, ft, ex):
        m = np.isfinite(tr.C) & (tr.t < (ft.onset if ft else math.inf))
        for a, b in ex:
            m &= ~((tr.t >= a) & (tr.t <= b))
        return m

    def rows_for(twin, feed, gcs_cfg, live=False):  # live False: the window rule on C (or on the feed)
        """{name: row} for one detector: feed(trace) -> the policy's input (None = C itself); ``live``:
        the twin's own alarm (what replay and the daemon send with the config's credibility.detector)."""
        res = {}
        for name, (_kind, _group, traces, ft, ex) in data.items():
            tr = traces[twin]
            msgs = op.operator_messages(tr, gcs_cfg, alarm=feed(tr), live=live)
            res[name] = op.flight_row(tr, msgs, ft, gamma, hold, ex)
        return res

    def sim_false(rows):
        return sum(rows[n]["false_warnings"] for n in sim_names)

    def worst_latency(rows):
        lats = []
        for n in sim_names:
            ft = data[n][3]
            if ft is None or not ft.is_fault:
                continue
            r = rows[n]
            v = r["latency_reach_s"] if r["latency_reach_s"] is not None else r["latency_onset_s"]
            lats.append(math.inf if v is None else v)
        return max(lats) if lats else math.inf

    tables = {}
    sweeps = {}
    for twin in args.twins:
        gcs_default = cfg
        variants = {"C": rows_for(twin, lambda tr: None, gcs_default)}
        live = [data[n][2][twin].detector for n in data if data[n][2][twin].alarm is not None]
        if live:
            srcs = sorted({f"{d['source']} h {d['h']:.4g}" for d in live})
            variants[f"shipped: the twin's CUSUM (k {live[0]['k']:g}; {', '.join(srcs)})"] = rows_for(
                twin, lambda tr: None, gcs_default, live=True)
        # C fast: per flight the highest threshold (0.01 steps, down to 0.5) with no false WARNING on its
        # nominal time; the table uses the lowest of those (no false WARNING on any), leave-one-out
        # judges each flight at the lowest of the others'
        def thr_for(n, twin=twin):
            tr, ft, ex = data[n][2][twin], data[n][3], data[n][4]
            for cand in np.round(np.arange(float(cfg.evolution.gamma), 0.495, -0.01), 2):
                g = cfg.replace("gcs", alert_after_s=C_FAST_AFTER_S).replace("evolution", gamma=float(cand))
                if not op.flight_row(tr, op.operator_messages(tr, g, live=False), ft, gamma, hold,
                                     ex)["false_warnings"]:
                    return float(cand)
            return None

        per = {n: thr_for(n) for n in sim_names}
        if sim_names and all(v is not None for v in per.values()):
            thr = min(per.values())
            loo_c = sum(1 for n in sim_names if min([per[m] for m in sim_names if m != n] or [thr]) > per[n])
            fast_cfg = cfg.replace("gcs", alert_after_s=C_FAST_AFTER_S).replace("evolution", gamma=thr)
            variants[f"C fast (threshold {thr:.2f}, after {C_FAST_AFTER_S:g} s; leave-one-out flights with a "
                     f"false WARNING {loo_c})"] = rows_for(twin, lambda tr: None, fast_cfg)
        # CUSUM: per channel (one-step z1, H-step zh) h from the nominal simulated time, then the (k1, kh)
        # pair with the smallest worst latency; k1 None = the one-step channel off
        det_cfg = cfg.replace("gcs", alert_after_s=0.0)
        best = None
        sweep = []

        def h_for(attr, k, names, twin=twin):
            trs = {n: data[n][2][twin] for n in names}
            return det.zero_alarm_threshold(
                [det.cusum(getattr(trs[n], attr), k, trs[n].new_segment)[
                    nominal_mask(trs[n], data[n][3], data[n][4])] for n in names])

        for k1 in [*args.k1, None]:
            for kh in args.kh:
                chans = [("zh", kh, h_for("zh", kh, sim_names))]
                if k1 is not None:
                    chans.append(("z1", k1, h_for("z1", k1, sim_names)))

                def feed(tr, chans=chans):
                    return det.cusum_alarm([(getattr(tr, a), k, h) for a, k, h in chans], tr.new_segment)

                rows = rows_for(twin, feed, det_cfg)
                # leave one flight out: each nominal simulated flight judged at the h of the others
                loo = 0
                for n in sim_names:
                    others = [m for m in sim_names if m != n]
                    ch = [(a, k, h_for(a, k, others)) for a, k, _h in chans]
                    tr = data[n][2][twin]
                    on = det.cusum_alarm([(getattr(tr, a), k, h) for a, k, h in ch], tr.new_segment)
                    loo += op.flight_row(tr, op.operator_messages(tr, det_cfg, alarm=on), data[n][3], gamma,
                                         hold, data[n][4])["false_warnings"]
                wl = worst_latency(rows)
                sweep.append((chans, rows, wl, loo))
                if best is None or (wl, loo) < (best[2], best[3]):
                    best = (chans, rows, wl, loo)
        sweeps[twin] = sweep
        if best is not None:
            name = f"CUSUM ({chan_text(best[0])}, after 0 s; leave-one-out false WARNINGs {best[3]})"
            variants[name] = best[1]
        tables[twin] = variants

    # ------------------------------------------------------------------ print
    load1 = os.getloadavg()
    out(f"# Operator table ({time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}; model {model_path.name}; "
        f"gamma {gamma:g}; policy threshold {cfg.evolution.gamma:g} after {hold:g} s, "
        f"min interval {cfg.gcs.statustext_min_interval_s:g} s, CRITICAL after "
        f"{cfg.gcs.critical_after_failures} failed evolutions)")
    out()
    if args.real_model:
        out(f"real logs: model {real_path.name} (trained on {len(real_trained)} of them)")
    for line in cal_lines:
        out(line)
    for line in skipped:
        out(f"skipped: {line}")
    for kind in NOT_SIMULATED:
        out(f"{kind}: not simulated yet (no scenario in sim/)")
    out()
    head = ("| flight | kind | airborne h | nominal h | false WARN (per h) | WARN after onset "
            "| latency onset s | latency 10 % s | missed | CRIT | recover s |")
    sep = "|" + "---|" * 11
    for twin, variants in tables.items():
        for vname, rows in variants.items():
            out(f"## {twin} twin, {vname}")
            out()
            out(head)
            out(sep)
            for name, (kind, _g, _tr, _ft, _ex) in data.items():
                r = rows[name]
                fpr = "" if r["false_per_h"] is None else f" ({r['false_per_h']:.1f})"
                crit = f"{r['criticals']}"
                if r["criticals_nominal"]:
                    crit += f" ({r['criticals_nominal']} nominal)"
                out(f"| {name} | {kind} | {r['airborne_h']:.4f} | {r['nominal_h']:.4f} | "
                    f"{r['false_warnings']}{fpr} | {fmt(r['warnings_after_onset'])} | "
                    f"{fmt(r['latency_onset_s'])} | "
                    f"{fmt(r['latency_reach_s'])} | {fmt(r['missed'])} | {crit} | {fmt(r['recover_s'], 1)} |")
            for kind in NOT_SIMULATED:
                out(f"| - | {kind} | not simulated yet | | | | | | | | |")
            for label, pick in (("real flights", lambda k: k.startswith("real")),
                                ("  of which held out from training", lambda k: k == "real (held out)")):
                tot_nom = sum(rows[n]["nominal_h"] for n in data if pick(data[n][0]))
                tot_false = sum(rows[n]["false_warnings"] for n in data if pick(data[n][0]))
                if tot_nom > 0:
                    out(f"\n{label}: {tot_false} false WARNINGs in {tot_nom * 60:.1f} nominal airborne "
                        f"minutes ({tot_false / tot_nom:.2f} per h)")
            out(f"\nsimulated nominal time: {sim_false(rows)} false WARNINGs; worst fault latency "
                f"{fmt(worst_latency(rows))} s (from 10 % / abrupt onset)")
            if test_names:
                tf = sum(rows[n]["false_warnings"] for n in test_names)
                th = sum(rows[n]["nominal_h"] for n in test_names)
                out(f"out-of-sample nominal flights ({', '.join(test_names)}): {tf} false WARNINGs in "
                    f"{th * 60:.1f} min")
            out()
        out(f"### {twin} twin: CUSUM sweep (h for 0 false WARNINGs on nominal simulated time)")
        out()
        fault_names = [n for n in sim_names if data[n][3] is not None]
        out("| channels | " + " | ".join(f"{n} latency (10 %)" for n in fault_names)
            + " | leave-one-out false WARN | test false WARN | real false WARN |")
        out("|" + "---|" * (4 + len(fault_names)))
        for chans, rows, _wl, loo in sweeps[twin]:
            lat = [fmt(rows[n]["latency_reach_s"] if rows[n]["latency_reach_s"] is not None
                       else rows[n]["latency_onset_s"]) for n in fault_names]
            rf = sum(rows[n]["false_warnings"] for n in data if data[n][1] == "real")
            tf = sum(rows[n]["false_warnings"] for n in test_names)
            out(f"| {chan_text(chans)} | " + " | ".join(lat) + f" | {loo} | {tf} | {rf} |")
        out()
    wall = time.perf_counter() - t_start
    out(f"bench: {wall:.0f} s wall, load average {load0[0]:.2f} at start, {load1[0]:.2f} at end "
        f"({os.cpu_count()} cores), torch 1 thread")
    if args.md:
        args.md.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
