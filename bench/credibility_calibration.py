"""Calibrate / check the credibility scales on simulated flights with ground truth.

    python3 bench/credibility_calibration.py [--model PATH] [--tlogs DIR] [--sweep]

For every DIR/*.tlog (default /work/main/tlogs) with its .json sidecar: the frozen twin's C(t) with the
configured credibility settings; for nominal flights the fraction of samples with C >= gamma, for fault
flights the detection latency (first C < gamma at or after the onset) and the time below gamma before the
onset (false alarms). ``--sweep`` prints the same figures over a grid of error_k / seq_k.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def onset_of(meta: dict) -> float | None:
    """Fault onset (tlog seconds) from a sidecar; None for a nominal flight."""
    for key in ("onset_tlog", "fault_onset_tlog_s", "onset_tlog_s"):
        if key in meta and meta[key] is not None:
            return float(meta[key])
    f = meta.get("fault") or meta.get("faults")
    if isinstance(f, list):
        f = f[0] if f else None
    if isinstance(f, dict):
        return onset_of(f)
    return None


def raw_series(model, series, ccfg):
    """Per sample: t, raw window Error, raw consistency ratio R (normalized units), window full flag."""
    from mdk_mav.twin.credibility import CredibilityMeter, channel_indices, inverse_std

    ch = channel_indices(ccfg.channels)
    m = CredibilityMeter(ccfg.window, ccfg.alpha, 1.0, 1.0, ch, inverse_std(model)[list(ch)],
                         ccfg.min_motion, ccfg.seq_mode)
    T, E, R, F = [], [], [], []
    for seg in series.segments:
        m.reset()
        Y = model.predict(seg.X)
        for k in range(len(seg.t)):
            if np.isnan(Y[k, 0]):
                continue
            r = m.update(seg.X[k], Y[k])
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


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model")
    ap.add_argument("--tlogs", default=str(Path(__file__).resolve().parents[1] / "tlogs"))
    ap.add_argument("--config")
    ap.add_argument("--sweep", action="store_true")
    args = ap.parse_args()
    from mdk_mav import config, log
    from mdk_mav.state.assembly import assemble_tlog
    from mdk_mav.twin import checkpoint
    from mdk_mav.twin.credibility import error_levels

    log.setup("warning")
    cfg = config.load(args.config)
    model = checkpoint.load(args.model or checkpoint.default_model_path())
    ccfg, gamma = cfg.credibility, cfg.evolution.gamma
    lvl_e, lvl_dy = error_levels(model.meta, ccfg.channels)
    lvl_r = lvl_e / max(lvl_dy, ccfg.min_motion)
    print(f"model {model.kind}, history {model.history}; val level ||e|| {lvl_e:.4f}, ||dy|| {lvl_dy:.4f}, "
          f"R {lvl_r:.3f}; window {ccfg.window}, alpha {ccfg.alpha}, gamma {gamma}, mode {ccfg.seq_mode}")
    flights = {}
    for p in sorted(Path(args.tlogs).glob("*.tlog")):
        side = p.with_suffix(".json")
        meta = json.loads(side.read_text()) if side.exists() else {}
        if p.name.startswith("train"):
            continue
        series = assemble_tlog(p, cfg.state)
        T, E, R, F = raw_series(model, series, ccfg)
        on = onset_of(meta)
        if on is None and isinstance(meta.get("fault"), dict) and "onset_s" in meta["fault"]:
            on = float(meta["fault"]["onset_s"]) + float(meta.get("time", {}).get("first_tlog", 0.0))
        flights[p.name] = (T, E, R, F, on)
        pre = T < on if on is not None else np.ones(len(T), bool)
        post = ~pre
        early = post & (T < (on if on is not None else 0.0) + 3.0)
        post_txt = (f", after onset (3 s) max E/lvl {np.max(E[early]) / lvl_e:.2f} R/lvl "
                    f"{np.max(R[early]) / lvl_r:.2f}" if early.any() else "")
        q = [50, 95, 99]
        print(f"{p.name}: {series.rate_hz:g} Hz, {len(T)} scored samples, onset {on}; E/lvl p50/95/99 "
              f"{np.round(np.percentile(E[pre] / lvl_e, q), 2).tolist()}{post_txt}; R/lvl p50/95/99 "
              f"{np.round(np.percentile(R[pre] / lvl_r, q), 2).tolist()}")
    es, ss = (ccfg.error_k * lvl_e, ccfg.seq_k * lvl_r)
    if ccfg.error_scale != "model":
        es = float(ccfg.error_scale)
    if ccfg.seq_scale != "model":
        ss = float(ccfg.seq_scale)
    print(f"configured: error_k {ccfg.error_k}, seq_k {ccfg.seq_k}")
    for name, f in figures(flights, ccfg.alpha, gamma, es, ss).items():
        print(f"  {name}: {f}")
    if args.sweep:
        print("sweep (nominal: fraction C >= gamma per nominal flight; pre: same before each fault's onset; "
              "latency: s from onset to the first C < gamma)")
        for ke in (6, 8, 10, 12, 15, 20):
            for ks in (5, 10, 15, 20, 30, 50, 1e9):
                fig = figures(flights, ccfg.alpha, gamma, ke * lvl_e, ks * lvl_r)
                nom = [v["frac_C_ge_gamma"] for v in fig.values() if "frac_C_ge_gamma" in v]
                pre = [v["pre_onset_frac_ge_gamma"] for v in fig.values() if "latency_s" in v]
                lat = [v["latency_s"] for v in fig.values() if "latency_s" in v]
                print(f"error_k {ke:>4} seq_k {ks:>6g}: nominal {np.round(nom, 3).tolist()} "
                      f"pre {np.round(pre, 3).tolist()} latency {np.round(lat, 2).tolist()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
