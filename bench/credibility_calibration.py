"""Calibrate / check the credibility scales on simulated flights with ground truth.

    python3 bench/credibility_calibration.py [--model PATH] [--tlogs DIR] [--extra TLOG ...] [--sweep]
        [--horizon H [H ...]] [--sweep-combined] [--configured-only] [--step-cost] [--threads N]

First the configured credibility exactly as the daemon computes it (``Twin.run_segment``, evolution off:
the one-step and H-step terms of the default combined mode, the ground gate); ``--sweep-combined``
repeats that over horizon_error_k x horizon_window. Then the raw-series analysis below.

For every DIR/*.tlog (default /work/main/tlogs) with its .json sidecar: the frozen twin's C(t) with the
configured credibility settings; for nominal flights the fraction of samples with C >= gamma, for fault
flights the detection latency (first C < gamma at or after the onset) and the time below gamma before the
onset (false alarms). ``--sweep`` prints the same figures over a grid of error_k / seq_k.

``--horizon H ...``: the raw-series analysis of one Error term alone - H = 1 the paper's one-step term,
H > 1 the H-step term by itself (``horizon_mode: replace``), scaled by horizon_error_k * the model's
H-step level on DIR/val_nominal.tlog (computed here with ``credibility.horizon_error_level`` unless the
model's meta has it); ``--sweep`` then sweeps error_k / horizon_error_k. The combined default is what the
Twin part above measures. ``--extra`` adds flights outside DIR (a sidecar next to them is optional).
``--step-cost`` times ``Twin.step`` (evolution off) per H on val_nominal.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def onset_of(path: Path, t_first: float = 0.0) -> float | None:
    """Fault onset (tlog seconds) from the flight's sidecar (``sources.sidecar``: the rule replay uses);
    None for a nominal flight or no sidecar."""
    from mdk_mav.sources.sidecar import flight_onset

    return flight_onset(path, t_first)[1]


def raw_series(model, series, ccfg, horizon: int = 1):
    """Per sample: t, raw window Error, raw consistency ratio R (normalized units), window full flag.

    horizon > 1: Error from the H-step predictions (Twin's scoring: only samples that have both)."""
    from mdk_mav.credibility.formulas import channel_indices, horizon_error_channels
    from mdk_mav.credibility.meter import CredibilityMeter
    from mdk_mav.credibility.terms import horizon_predictions, inverse_std

    ch = channel_indices(ccfg.channels)
    err_ch = horizon_error_channels(ccfg.channels, ccfg.horizon_channels) if horizon > 1 else None
    m = CredibilityMeter(ccfg.window, ccfg.alpha, 1.0, 1.0, ch, inverse_std(model)[list(ch)],
                         ccfg.min_motion, ccfg.seq_mode, err_ch)
    T, E, R, F = [], [], [], []
    for seg in series.segments:
        m.reset()
        Y = model.predict(seg.X)
        Yh = horizon_predictions(model, seg.X, horizon) if horizon > 1 else None
        for k in range(len(seg.t)):
            if np.isnan(Y[k, 0]) or (Yh is not None and np.isnan(Yh[k, 0])):
                continue
            r = m.update(seg.X[k], Y[k], None if Yh is None else Yh[k])
            if r is None:
                continue
            T.append(seg.t[k])
            E.append(r[1])
            R.append(m.last_ratio)
            F.append(m.full)
    return np.array(T), np.array(E), np.array(R), np.array(F, dtype=bool)


def c_of(E, R, alpha, es, ss):
    e = np.minimum(1.0, E / es)
    s = np.clip(1.0 - R / ss, 0.0, 1.0)
    return np.clip(alpha * (1 - e) + (1 - alpha) * s, 0.0, 1.0)


def figures(flights, alpha, gamma, es, ss):
    out = {}
    for name, (T, E, R, _full, onset) in flights.items():
        C = c_of(E, R, alpha, es, ss)
        if onset is None:
            out[name] = {"frac_C_ge_gamma": float(np.mean(C >= gamma)) if len(C) else float("nan")}
        else:
            pre = T < onset
            post = ~pre & (C < gamma)
            lat = float(T[post][0] - onset) if post.any() else float("inf")
            dt = np.median(np.diff(T)) if len(T) > 1 else 0.0
            out[name] = {"latency_s": lat, "pre_onset_below_s": float(np.sum(C[pre] < gamma) * dt),
                         "pre_onset_frac_ge_gamma": float(np.mean(C[pre] >= gamma)) if pre.any() else None}
    return out


def load_flights(model, cfg, paths, horizon):
    from mdk_mav.state.logs import assemble_log

    flights = {}
    for p in paths:
        series = assemble_log(p, cfg.state)
        T, E, R, F = raw_series(model, series, cfg.credibility, horizon)
        flights[p.name] = (T, E, R, F, onset_of(p))
    return flights


def horizon_scale_level(model, cfg, val_path, horizon):
    """(mean H-step val ||e||, where it came from): the model's meta if it has it, else val_path."""
    from mdk_mav.credibility.scales import horizon_error_level, horizon_level
    from mdk_mav.errors import CheckpointError
    from mdk_mav.state.logs import assemble_log

    ccfg = cfg.credibility
    key = "position" if ccfg.horizon_channels == "position" else ccfg.channels
    try:
        return horizon_level(model.meta, key, horizon), "model meta"
    except CheckpointError:
        lv = horizon_error_level(model, assemble_log(val_path, cfg.state).segments, horizon)
        return lv[key]["mean"], f"{key}, computed on {val_path.name} (n={lv['n']})"


def step_cost(model, cfg, val_path, horizon, n):
    import time

    from mdk_mav.state.logs import assemble_log
    from mdk_mav.twin.runtime import Twin

    seg = max(assemble_log(val_path, cfg.state).segments, key=len)
    c = cfg.replace("evolution", enabled=False).replace("credibility", horizon=horizon)
    twin = Twin(model, c)
    dts = []
    for k in range(min(n, len(seg.t))):
        a = time.perf_counter()
        twin.step(seg.t[k], seg.X[k], new_segment=(k == 0))
        if k > model.history + horizon:
            dts.append(time.perf_counter() - a)
    d = np.asarray(dts) * 1e3
    return float(np.percentile(d, 50)), float(np.percentile(d, 99)), float(d.max()), len(d)


def twin_figures(model, cfg, paths, gamma):
    """The configured credibility exactly as the daemon / replay computes it: ``Twin.run_segment`` per
    segment, evolution off (one-step and H-step terms, ground gate). Per flight: nominal fraction of
    scored samples with C >= gamma, or (fault flights) latency from onset to the first C < gamma and the
    fraction C >= gamma before the onset; plus the fraction of samples the ground gate held out."""
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.twin import batch

    c = cfg.replace("evolution", enabled=False)
    out = {}
    for p in paths:
        on = onset_of(p)
        run = batch.run_twin(model, c, assemble_log(p, c.state), copy_model=False)
        T, C, G = run.t, run.C, run.ground
        ok = np.isfinite(C)
        T, C = T[ok], C[ok]
        f = {"ground_frac": round(float(G.mean()), 3)}
        if on is None:
            f["frac_C_ge_gamma"] = round(float(np.mean(C >= gamma)), 4)
        else:
            pre = T < on
            post = ~pre & (C < gamma)
            f["latency_s"] = round(float(T[post][0] - on), 2) if post.any() else float("inf")
            f["pre_onset_frac_ge_gamma"] = round(float(np.mean(C[pre] >= gamma)), 4)
        out[p.name] = f
    return out


def report(flights, ccfg, gamma, es, ss, label):
    print(label)
    for name, f in figures(flights, ccfg.alpha, gamma, es, ss).items():
        print(f"  {name}: {f}")


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model")
    ap.add_argument("--tlogs", default=str(Path(__file__).resolve().parents[1] / "tlogs"))
    ap.add_argument("--extra", nargs="*", default=[], help="more flights (e.g. an unseen nominal flight)")
    ap.add_argument("--config")
    ap.add_argument("--sweep", action="store_true")
    ap.add_argument("--horizon", type=int, nargs="+", default=None,
                    help="credibility.horizon values to measure (default: the configured one)")
    ap.add_argument("--sweep-combined", action="store_true",
                    help="sweep horizon_error_k x horizon_window of the combined credibility (Twin)")
    ap.add_argument("--configured-only", action="store_true",
                    help="only the configured credibility through the Twin (and --sweep-combined)")
    ap.add_argument("--step-cost", action="store_true", help="time Twin.step per horizon (evolution off)")
    ap.add_argument("--steps", type=int, default=3000, help="samples timed by --step-cost")
    ap.add_argument("--no-flights", action="store_true", help="only --step-cost, no credibility figures")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (the box is shared)")
    args = ap.parse_args()
    import torch

    from mdk_mav import config, process
    from mdk_mav.credibility.scales import error_levels
    from mdk_mav.model import checkpoint

    process.configure("warning")
    torch.set_num_threads(max(1, args.threads))
    cfg = config.load(args.config)
    model = checkpoint.load(args.model or checkpoint.default_model_path())
    ccfg, gamma = cfg.credibility, cfg.evolution.gamma
    lvl_e, lvl_dy = error_levels(model.meta, ccfg.channels)
    lvl_r = lvl_e / max(lvl_dy, ccfg.min_motion)
    print(f"model {model.kind}, history {model.history}; val level ||e|| {lvl_e:.4f}, ||dy|| {lvl_dy:.4f}, "
          f"R {lvl_r:.3f}; window {ccfg.window}, alpha {ccfg.alpha}, gamma {gamma}, mode {ccfg.seq_mode}")
    from mdk_mav.sources.sidecar import read_sidecar

    # the bundled model is a quad's: flights of other frames (sidecar "motors") are not its to score
    paths = [p for p in sorted(Path(args.tlogs).glob("*.tlog"))
             if not p.name.startswith("train") and (read_sidecar(p) or {}).get("motors", 4) == model.n_motors]
    paths += [Path(p) for p in args.extra]
    val_path = Path(args.tlogs) / "val_nominal.tlog"
    ss = ccfg.seq_k * lvl_r if ccfg.seq_scale == "model" else float(ccfg.seq_scale)
    if not args.no_flights:
        print(f"--- configured credibility through the Twin (horizon {ccfg.horizon}, mode "
              f"{ccfg.horizon_mode}, horizon_window {ccfg.horizon_window}, horizon_error_k "
              f"{ccfg.horizon_error_k}, error_k {ccfg.error_k}, seq_k {ccfg.seq_k}, ground_gate "
              f"{ccfg.ground_gate})")
        for name, f in twin_figures(model, cfg, paths, gamma).items():
            print(f"  {name}: {f}")
        if args.sweep_combined:
            print("--- combined sweep (Twin): horizon_error_k x horizon_window; nominal fractions, latencies")
            for hw in (30, 80):
                for hk in (15, 20, 25, 30):
                    c2 = cfg.replace("credibility", horizon_error_k=float(hk), horizon_window=hw)
                    fig = twin_figures(model, c2, paths, gamma)
                    nom = [v["frac_C_ge_gamma"] for v in fig.values() if "frac_C_ge_gamma" in v]
                    pre = [v["pre_onset_frac_ge_gamma"] for v in fig.values() if "latency_s" in v]
                    lat = [v["latency_s"] for v in fig.values() if "latency_s" in v]
                    print(f"  horizon_window {hw:>3} horizon_error_k {hk:>3}: nominal {nom} pre {pre} "
                          f"latency {lat}", flush=True)
    if args.configured_only:
        return 0
    for H in [] if args.no_flights else args.horizon or [ccfg.horizon]:
        flights = load_flights(model, cfg, paths, H)
        if H == 1:
            lvl = lvl_e
            es = ccfg.error_k * lvl_e if ccfg.error_scale == "model" else float(ccfg.error_scale)
            k_now, k_name, ks_sweep = ccfg.error_k, "error_k", (6, 8, 10, 12, 15, 20)
        else:
            lvl, src = horizon_scale_level(model, cfg, val_path, H)
            es = (ccfg.horizon_error_k * lvl if ccfg.horizon_error_scale == "model"
                  else float(ccfg.horizon_error_scale))
            k_now, k_name = ccfg.horizon_error_k, "horizon_error_k"
            ks_sweep = (3, 4, 6, 8, 10, 12, 15, 20, 25)
            print(f"--- horizon {H}: H-step val level ||e_H|| {lvl:.4f} ({src}), {lvl / lvl_e:.2f}x 1-step")
        for name, (T, E, _R, _F, on) in flights.items():
            pre = T < on if on is not None else np.ones(len(T), bool)
            early = ~pre & (T < (on if on is not None else 0.0) + 3.0)
            post_txt = (f", after onset (3 s) max E/lvl {np.max(E[early]) / lvl:.2f}" if early.any() else "")
            print(f"{name}: {len(T)} scored samples, onset {on}; E/lvl p50/95/99 "
                  f"{np.round(np.percentile(E[pre] / lvl, [50, 95, 99]), 2).tolist()}{post_txt}")
        report(flights, ccfg, gamma, es, ss, f"horizon {H}, configured: {k_name} {k_now} "
               f"(error scale {es:.4f}), seq_k {ccfg.seq_k}")
        if args.sweep:
            print(f"sweep (nominal: fraction C >= gamma per nominal flight; pre: same before each fault's "
                  f"onset; latency: s from onset to the first C < gamma); flights {list(flights)}")
            for ke in ks_sweep:
                for ks in ((5, 10, 15, 20, 30, 50, 1e9) if H == 1 else (15, 30, 1e9)):
                    fig = figures(flights, ccfg.alpha, gamma, ke * lvl, ks * lvl_r)
                    nom = [v["frac_C_ge_gamma"] for v in fig.values() if "frac_C_ge_gamma" in v]
                    pre = [v["pre_onset_frac_ge_gamma"] for v in fig.values() if "latency_s" in v]
                    lat = [v["latency_s"] for v in fig.values() if "latency_s" in v]
                    print(f"{k_name} {ke:>4} seq_k {ks:>6g}: nominal {np.round(nom, 3).tolist()} "
                          f"pre {np.round(pre, 3).tolist()} latency {np.round(lat, 2).tolist()}")
    if args.step_cost:
        for H in args.horizon or [ccfg.horizon]:
            p50, p99, mx, n = step_cost(model, cfg, val_path, H, args.steps)
            print(f"Twin.step cost, horizon {H} (threads {torch.get_num_threads()}, n={n}): "
                  f"p50 {p50:.3f} ms  p99 {p99:.3f} ms  max {mx:.2f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
