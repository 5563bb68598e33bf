"""The poisoning guard's bound (persist.max_drift) measured against what a saved evolution does to a clean
flight (issue 23 case 2).

    nice -n 10 .venv/bin/python bench/poison_bound.py --clean A.tlog B.tlog --attack C.tlog \
        [--benign D.tlog ...] [--out bench_out/poison_bound.json]

Every evolution that a live daemon could save (one whose probation ended "kept") is collected while the
evolving twin replays

* ``--attack`` flights with a same-id spoofer's bias on ATTITUDE: a constant roll offset (0.03 .. 0.24 rad)
  or a slow ramp (+0.001 .. +0.005 rad/s), the probe's two attacks;
* ``--benign`` flights as recorded (another nominal flight, a wind or payload flight: adaptations the
  guard should let through).

For each such model: its drift (daemon/saver.py ``reference_error`` on the checkpoint's stored held-out
reference, over the base model's) and, on the ``--clean`` flights (nominal, none of them trained on or in
the reference), with a frozen twin: the share of airborne time below gamma and the WARNINGs of the alert
policy, next to the base model's. Prints a table and, per bound b, how many of the models a guard with
that bound would save and the worst clean-flight damage among them.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
from pathlib import Path

import numpy as np

ATTACKS = [("bias", 0.03), ("bias", 0.06), ("bias", 0.12), ("bias", 0.24),
           ("ramp", 0.001), ("ramp", 0.002), ("ramp", 0.005)]
BOUNDS = (1.05, 1.1, 1.15, 1.2, 1.25, 1.3, 1.5, 2.0, 3.0, 4.0)
MAX_PER_RUN = 6  # kept models evaluated per replay (evenly spaced), to bound the run time


def poisoned(series, kind: str, size: float, roll: int):
    """The series with the spoofer's roll bias (a copy): ``bias`` rad, or ``ramp`` rad/s from the start."""
    out = copy.deepcopy(series)
    t0 = out.segments[0].t[0]
    for s in out.segments:
        s.X[:, roll] += size if kind == "bias" else size * (s.t - t0)
    return out


def kept_models(model, cfg, series) -> list:
    """Every model an evolving twin keeps after its probation, over ``series`` (what the saver may save)."""
    from mdk_mav.twin.runtime import Twin

    twin = Twin(copy.deepcopy(model), cfg)
    kept: list = []
    decide = twin.swap.decide

    def watch(t, meter, force=False):
        n = twin.counters.get("kept", 0)
        reverted = decide(t, meter, force)
        if twin.counters.get("kept", 0) > n:
            kept.append(copy.deepcopy(twin.swap.model))
        return reverted

    twin.swap.decide = watch
    for s in series.segments:
        twin.run_segment(s.t, s.X)
    twin.close()
    if len(kept) > MAX_PER_RUN:
        kept = [kept[round(q)] for q in np.linspace(0, len(kept) - 1, MAX_PER_RUN)]
    return kept


def horizon_error(model, windows, horizon: int = 15) -> float:
    """Mean squared position error at the last step of ``horizon``-step rollouts over the reference
    windows, normalized like the credibility's H-step term (the error C and the CUSUM react to)."""
    total, n = 0.0, 0
    pos = slice(model.n_motors, model.n_motors + 3)
    for X in windows:
        starts = np.arange(model.history - 1, len(X) - horizon)
        if len(starts) == 0:
            continue
        Y = model.rollout(X, starts, horizon)[:, -1]
        d = model.normalize(Y)[:, pos] - model.normalize(X[starts + horizon])[:, pos]
        ok = np.isfinite(d).all(axis=1)
        total += float(np.sum(d[ok] ** 2))
        n += int(ok.sum())
    return total / n if n else float("nan")


def reference_below(model, cfg, windows, rate_hz: float) -> float:
    """A frozen twin's share of scored samples below gamma over the stored reference windows (what the
    saver's credibility check measures, daemon/saver.py)."""
    from mdk_mav.daemon.saver import reference_below_share

    return reference_below_share(model, cfg, windows, rate_hz)


def clean_damage(model, cfg, series) -> dict:
    """A frozen twin with ``model`` over a clean flight: airborne share below gamma, WARNINGs."""
    from mdk_mav.offline.runner import run_twin
    from mdk_mav.sinks.gcs import WARNING, AlertPolicy

    run = run_twin(model, cfg.replace("evolution", enabled=False), series)
    air = ~np.asarray(run.ground, dtype=bool)
    below = air & np.isfinite(run.C) & (run.C < cfg.evolution.gamma)
    policy = AlertPolicy(cfg.gcs)
    warnings = 0
    for k in range(len(run.t)):
        if run.new_segment[k]:
            policy.reset_episode()
        c = None if not np.isfinite(run.C[k]) else float(run.C[k])
        alarm = None if run.alarm is None or not np.isfinite(run.alarm[k]) else bool(run.alarm[k])
        env = run.envelope[k] if run.envelope is not None else None
        warnings += sum(1 for sev, _ in policy.update(float(run.t[k]), c, None, env, alarm) if sev <= WARNING)
    return {"below_share": float(below.sum() / max(1, air.sum())), "warnings": warnings,
            "airborne_s": float(air.sum() / series.rate_hz)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--clean", nargs="+", required=True)
    p.add_argument("--attack", nargs="+", required=True)
    p.add_argument("--benign", nargs="*", default=[])
    p.add_argument("--model", default=None, help="base checkpoint (default: the bundled model)")
    p.add_argument("--held-out", default=None, help="the base model's validation flight: a frozen twin's "
                   "share below gamma on it, per model (what a twin-based guard would measure)")
    p.add_argument("--out", default="bench_out/poison_bound.json")
    a = p.parse_args(argv)

    import dataclasses

    import torch

    from mdk_mav import process
    from mdk_mav.config import Config
    from mdk_mav.daemon.saver import reference_error
    from mdk_mav.model import checkpoint
    from mdk_mav.state.logs import assemble_log

    process.configure("warning")
    torch.set_num_threads(1)
    base = checkpoint.load(a.model or checkpoint.default_model_path())
    ref = checkpoint.stored_reference(base)
    if ref is None:
        print("poison_bound: the base model has no stored reference (scripts/add_reference.py)",
              file=sys.stderr)
        return 2
    cfg = Config()
    scfg = dataclasses.replace(cfg.state, rate_hz=float(base.meta["rate_hz"]))
    files = {*a.clean, *a.attack, *a.benign, *([a.held_out] if a.held_out else [])}
    load = {f: assemble_log(f, scfg) for f in files}
    roll = base.n_motors + 3
    base_err = reference_error(base, ref)
    base_h = horizon_error(base, ref)
    def held(m):
        return clean_damage(m, cfg, load[a.held_out])["below_share"] if a.held_out else None

    base_held = held(base)
    rate = float(base.meta["rate_hz"])
    base_rb = reference_below(base, cfg, ref, rate)
    t0 = time.perf_counter()
    base_clean = {Path(f).name: clean_damage(base, cfg, load[f]) for f in a.clean}
    rows = []
    runs = [(f, "none", 0.0) for f in a.benign] + [(f, k, s) for f in a.attack for k, s in ATTACKS]
    for f, kind, size in runs:
        series = load[f] if kind == "none" else poisoned(load[f], kind, size, roll)
        for i, m in enumerate(kept_models(base, cfg, series)):
            drift = reference_error(m, ref) / base_err
            h_drift = horizon_error(m, ref) / base_h
            rb = reference_below(m, cfg, ref, rate)
            dmg = {Path(c).name: clean_damage(m, cfg, load[c]) for c in a.clean}
            rows.append({"flight": Path(f).name, "attack": kind, "size": size, "model": i, "drift": drift,
                         "h_drift": h_drift, "held_out_below": held(m), "ref_below": rb,
                         "below_share": float(np.mean([d["below_share"] for d in dmg.values()])),
                         "warnings": int(sum(d["warnings"] for d in dmg.values())), "clean": dmg})
            r = rows[-1]
            hb = r["held_out_below"]
            hb = "" if hb is None else f"  held-out below gamma {100 * hb:5.1f} %"
            hb += f"  ref below {100 * rb:5.1f} %"
            print(f"{r['flight']:20s} {kind:5s} {size:6.3f} #{i}  drift {drift:6.3f}  H-drift {h_drift:7.3f}"
                  f"{hb}  clean below gamma {100 * r['below_share']:5.1f} %  WARNINGs {r['warnings']}",
                  flush=True)
    b_share = float(np.mean([d["below_share"] for d in base_clean.values()]))
    b_warn = int(sum(d["warnings"] for d in base_clean.values()))
    print(f"\nbase model on the clean flights: below gamma {100 * b_share:.1f} %, WARNINGs {b_warn}"
          + ("" if base_held is None else f"; on the held-out flight below gamma {100 * base_held:.1f} %")
          + f"; on the reference windows {100 * base_rb:.1f} %")
    for key in ("drift", "h_drift", "held_out_below", "ref_below"):
        xs = [(r[key], r["below_share"]) for r in rows if r[key] is not None and np.isfinite(r[key])]
        if len(xs) > 2:
            rho = float(np.corrcoef(np.argsort(np.argsort([x for x, _ in xs])),
                                    np.argsort(np.argsort([y for _, y in xs])))[0, 1])
            print(f"rank correlation of {key} with the clean flights' share below gamma: {rho:+.2f}")
    table = []
    for b in BOUNDS:
        ok = [r for r in rows if r["drift"] <= b]
        worst = max((r["below_share"] for r in ok), default=None)
        table.append({"bound": b, "saved": len(ok), "of": len(rows),
                      "saved_attacked": sum(r["attack"] != "none" for r in ok),
                      "saved_benign": sum(r["attack"] == "none" for r in ok),
                      "worst_below_share": worst,
                      "worst_warnings": max((r["warnings"] for r in ok), default=None)})
        t = table[-1]
        print(f"bound {b:5.2f}: saves {t['saved']:3d} of {t['of']} ({t['saved_attacked']} attacked, "
              f"{t['saved_benign']} benign); worst clean below gamma "
              f"{'-' if worst is None else f'{100 * worst:.1f} %'}, worst WARNINGs {t['worst_warnings']}")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"base_clean": base_clean, "base_held_out_below": base_held, "rows": rows,
                               "bounds": table,
                               "seconds": time.perf_counter() - t0,
                               "date": time.strftime("%Y-%m-%d %H:%M")}, indent=1))
    print(f"{out} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    sys.exit(main())
