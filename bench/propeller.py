"""Real propeller damage: does the thrust-asymmetry detector find a cut propeller, and stay quiet otherwise?

    nice -n 10 python3 bench/propeller.py [--logs DIR] [--k 0.5] [--margin 1.2] [--quick]
    nice -n 10 python3 bench/propeller.py --twin [--config configs/real_10hz.yaml] [--seeds 0] [--quick]

Data: /work/shared/logs/ardupilot_cuav (SOURCES.md there): one ArduCopter 4.1.3 QUAD/X, four healthy
flights (two hovers, two straight lines) and two with one propeller cut 20 mm before take-off (motor 1's
output runs high: the suspect). There is no onset inside a flight, so "in time" means within 10 s of
take-off (the airborne gate's first sample).

Protocol, by flight: leave one healthy flight out in turn. The three others are the healthy data: the
ridge stand-in for the twin (bench/detect_common.py) is fitted on them, the bias test calibrated on their
held-out residuals (each from a ridge fitted on the other two; ``bias.choose_bias``: budget 1 per hour,
margin ``--margin``), the locator's healthy output level taken from them. The held-out healthy flight
must raise no alarm; each damaged flight must raise one within 10 s of take-off and name motor 1.

The detector is the product's (``credibility.thrust.ThrustDetector``, its DEFAULTS unless overridden)
on three channel sets (``--kinds``): ``residual`` = the ridge's one-step residual of roll, pitch and yaw
(what the twin will feed it), ``output`` = the roll and pitch demand of the motor outputs (the quad-X
mixer), ``both`` = the product's default. All are located by the output differential against the healthy
level. Before the folds, a table of what separates the flights (each against the healthy flights other
than itself). ``--quick``: two folds.

``--twin``: the product end to end instead of the ridge stand-in - per fold and seed ``train_files`` (what
`mdk-mav train A B C --val D -c CONFIG` runs: the recipe trains on the three healthy flights and
calibrates the credibility scales, the CUSUM, the thrust test and the healthy reference on the held-out
one), then the product's replay of the held-out healthy flight and both damaged ones (``runner.prepare``,
``run_twins``, ``outputs.write_outputs``: what `mdk-mav replay LOG --model CKPT` writes), tabling the
GCS WARNINGs as the operator receives them (times from take-off), the findings, the verdict and the
twin's one-step error against constant velocity. Pass: 0 WARNINGs on the held-out healthy flight; on each
damaged flight a WARNING within 10 s of take-off whose text names motor 1. The held-out healthy flight is
the calibration flight there, so its silence is nearly by construction; ``--strict`` is the harder split:
per healthy test flight T and calibration flight C != T, train on the other two, calibrate on C, replay T
(unseen by training and calibration) and the damaged flights (4 x 3 folds).

``--cost CKPT``: what the detectors add to a live step - ``Twin.step`` sample by sample (the daemon's
path) over the damaged hover with the checkpoint (a calibrated one runs all three), timing the whole step
and the detectors' part (``TwinDetectors.update``) per sample.

``--sim``: the quick start's flights (tlogs/) through the bundled model, as shipped (uncalibrated: the
CUSUM at its default h, the clear events, no thrust test) and calibrated in memory on the nominal
val_nominal + sample_short (`mdk-mav calibrate` would store the same): per flight the WARNINGs before and
after the fault onset (the sidecar's), the first after it, and the findings.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

import detect_common as dc  # noqa: E402
import numpy as np  # noqa: E402

from mdk_mav.credibility import motors  # noqa: E402

HEALTHY = ("hover_good_1", "hover_good_2", "line_good_1", "line_good_2")
DAMAGED = ("hover_cut20mm_1", "line_cut20mm_1")
SUSPECT = 1  # motor 1 runs ~100 us above the others in the damaged flights (SOURCES.md)
DEADLINE_S = 10.0


def fold(flights: dict, held: str, kind: str, settings: dict) -> list[dict]:
    train = [flights[n] for n in HEALTHY if n != held]
    model, meta = dc.calibrate(train, kind, settings)
    rows = []
    for name in (held, *DAMAGED):
        f = flights[name]
        R = None if model is None else model.residual(f)
        out = dc.run(f, dc.fresh(meta, f), R, look_s=DEADLINE_S)
        t_rel = None if out["alarm"] is None else out["alarm"] - f.takeoff
        healthy = name in HEALTHY
        motor = dc.named(out["later"])
        ok = (t_rel is None) if healthy else (t_rel is not None and t_rel <= DEADLINE_S and motor == SUSPECT)
        rows.append({"held": held, "flight": name, "healthy": healthy, "alarm_s": t_rel,
                     "episodes": out["episodes"], "text": (out["finding"] or {}).get("text"),
                     "later": (out["later"] or {}).get("text"), "motor": motor, "ok": ok})
    return rows


def separation(flights: dict) -> None:
    """What separates the flights, each against healthy flights other than itself: the motor outputs'
    differential (each motor minus the mean of the four, us) and its wrench, the locator on the whole
    flight, and the ridge stand-in's mean signed residual and one-step RMSE against persistence."""
    print("| flight | output - healthy, m1 m2 m3 m4 (us) | roll / pitch / yaw demand (us) | locator, "
          "whole flight | ridge residual mean roll / pitch / yaw (deg/step) | ridge RMSE / persistence "
          "(deg) |")
    print("|---|---|---|---|---|---|")
    for name in (*HEALTHY, *DAMAGED):
        f = flights[name]
        ref = [flights[n] for n in HEALTHY if n != name]

        def rel(g):
            u = g.X[g.air, : g.n_motors]
            return np.mean(u - u.mean(axis=1, keepdims=True), axis=0)

        d = (rel(f) - np.mean([rel(g) for g in ref], axis=0)) * 1000.0
        level = motors.output_level([(g.t, g.motors_or_nan()) for g in ref], f.geom)
        w = np.nanmean(motors.wrench(f.motors_or_nan(), f.geom), axis=0) - np.asarray(level.mean)
        loc = motors.locate(w, level.noise(30.0), f.geom)
        R = dc.Ridge().fit(ref).residual(f)[:, :3]
        ok = np.all(np.isfinite(R), axis=1)
        Y = dc.change(f)[:, :3][ok]
        rmse = np.degrees(np.sqrt(np.mean(R[ok] ** 2)))
        pers = np.degrees(np.sqrt(np.mean(Y ** 2)))
        demand = " / ".join(f"{v * 1000:+.0f}" for v in w)
        res = " / ".join(f"{v:+.3f}" for v in np.degrees(R[ok].mean(axis=0)))
        print(f"| {name} | {' '.join(f'{v:+.0f}' for v in d)} | {demand} | {loc.text()}, {loc.strength:.1f} "
              f"noise units | {res} | {rmse:.3f} / {pers:.3f} |")
    print()


# --------------------------------------------------------------------------------- --twin: the product


def _takeoff(run) -> float:
    """The first airborne sample of the twin's own gate (its take-off)."""
    import numpy as np

    air = np.flatnonzero(~np.asarray(run.ground, dtype=bool))
    return float(run.t[air[0]]) if len(air) else float(run.t[0])


def twin_fold(logs: Path, held: str, cfg, seed: int, out: Path, evolve: bool, test: str | None = None,
              with_train: bool = False) -> list[dict]:
    """Train on the healthy flights but ``held`` (and ``test``), calibrated on ``held``; replay ``test``
    (default ``held``) and the damaged flights; one row per replayed flight."""
    from mdk_mav.offline import outputs, runner
    from mdk_mav.training.pipeline import train_files

    test = test or held
    train = [str(logs / f"{n}.BIN") for n in HEALTHY if n not in (held, test)]
    cfg = cfg.replace("train", seed=seed)
    model, report = train_files(train, cfg, val_paths=[str(logs / f"{held}.BIN")], progress=False)
    vs = report.get("vs_baselines") or {}
    rcfg = runner.replay_config(cfg, no_evolve=not evolve)
    if with_train:  # a proposal measured: calibrate on the training flights too (what `calibrate` would do)
        from mdk_mav.training import calibrate as calibration

        cfl = [calibration.nominal_flight(model, rcfg, runner.prepare(p, rcfg.replace(
            "credibility", calibration="off"), model=model).series, Path(p).name)
            for p in [str(logs / f"{held}.BIN"), *train]]
        calibration.calibrate_model(model, rcfg, cfl, "bench: held-out + training flights")
    rows = []
    for name in (test, *DAMAGED):
        prep = runner.prepare(logs / f"{name}.BIN", rcfg, model=model)
        evo, frozen = runner.run_twins(prep)
        d = out / f"{held}_{test}_s{seed}" / name
        outputs.check_outdir(d, force=True)
        summ = outputs.write_outputs(prep, d, evo, frozen, plot=False)
        t_off = _takeoff(frozen) - float(evo.t[0])
        warns = [x for x in summ["alerts"]["statustexts"] if x["severity"] == "WARNING"]
        first = warns[0] if warns else None
        named = [x for x in warns if f"motor {SUSPECT} (" in x["text"] and x["t_rel_s"] - t_off <= DEADLINE_S]
        healthy = name in HEALTHY
        ok = not warns if healthy else bool(named)
        sk = (summ["detectors"]["scores"].get("skill") or {})
        rows.append({"held": held if test == held else f"cal {held}", "seed": seed, "flight": name,
                     "healthy": healthy, "warnings": len(warns),
                     "criticals": summ["alerts"]["criticals"],
                     "first_s": None if first is None else first["t_rel_s"] - t_off,
                     "first": None if first is None else first["text"][5:],
                     "named_s": None if not named else named[0]["t_rel_s"] - t_off,
                     "verdict": summ["verdict"]["line"], "skill": sk.get("ratio"),
                     "val_vs": vs.get("ok"), "ok": ok})
    return rows


def cost_main(a, logs: Path) -> int:
    import time

    import numpy as np

    from mdk_mav import config, process
    from mdk_mav.model import checkpoint
    from mdk_mav.offline import runner
    from mdk_mav.twin.evolution import limit_torch_threads
    from mdk_mav.twin.runtime import Twin

    process.configure("error", "never")
    limit_torch_threads()
    model = checkpoint.load(a.cost)
    cfg = runner.replay_config(config.load(None), no_evolve=True)
    prep = runner.prepare(logs / "hover_cut20mm_1.BIN", cfg, model=model)
    twin = Twin(model, prep.cfg)
    det, inner = twin.detectors, []
    update = det.update

    def timed(*args):
        t0 = time.perf_counter()
        out = update(*args)
        inner.append(time.perf_counter() - t0)
        return out

    det.update = timed
    whole = []
    for _ in range(a.repeat):
        for seg in prep.series.segments:
            E = seg.E
            for k in range(len(seg.t)):
                t0 = time.perf_counter()
                twin.step(seg.t[k], seg.X[k], k == 0, None if E is None else E[k])
                whole.append(time.perf_counter() - t0)
    w, d = np.asarray(whole) * 1e3, np.asarray(inner) * 1e3
    print(dc.header("bench/propeller.py --cost"))
    print(f"{a.cost}: thrust test {'on' if det.thrust is not None else 'off'}, events "
          f"{'on' if det.events is not None else 'off'}, CUSUM {'on' if det.cusum is not None else 'off'}; "
          f"{len(w)} steps (hover_cut20mm_1 x {a.repeat}, frozen twin, stepped as live)")
    for name, v in (("Twin.step", w), ("detectors", d)):
        print(f"{name}: p50 {np.percentile(v, 50):.3f} ms, p99 {np.percentile(v, 99):.3f} ms, "
              f"max {v.max():.3f} ms")
    print(f"detectors / step at p50: {np.percentile(d, 50) / np.percentile(w, 50):.2f}")
    return 0


def sim_main(a) -> int:
    import copy

    from mdk_mav import config, process
    from mdk_mav.offline import outputs, runner
    from mdk_mav.training import calibrate as calibration
    from mdk_mav.twin.evolution import limit_torch_threads

    process.configure("error", "never")
    limit_torch_threads()
    tl = ROOT / "tlogs"
    cfg = runner.replay_config(config.load(None), no_evolve=not a.evolve)
    base, _ = runner.load_model(None)
    cal = copy.deepcopy(base)
    cfl = [calibration.nominal_flight(cal, cfg, runner.prepare(tl / f"{n}.tlog", cfg.replace(
        "credibility", calibration="off"), model=cal).series, n) for n in ("val_nominal", "sample_short")]
    lines = calibration.describe(calibration.calibrate_model(cal, cfg, cfl, "bench: nominal sim flights"))
    print(dc.header("bench/propeller.py --sim"))
    print(f"bundled model, {'evolving' if a.evolve else 'frozen'} twin; times from the fault onset (sidecar)")
    print("calibrated copy: " + "\n  ".join(lines) + "\n")
    print("| model | flight | WARNINGs before onset | after | first after onset (s) | first WARNING after "
          "onset | verdict |")
    print("|---|---|---|---|---|---|---|")
    out = Path(a.out) if a.out else None
    for tag, model in (("bundled (uncalibrated)", base), ("calibrated in memory", cal)):
        for name in ("fault_motor", "fault_motor_abrupt", "fault_stuck", "fault_payload", "fault_battery",
                     "fault_wind", "val_nominal", "sample_short"):
            prep = runner.prepare(tl / f"{name}.tlog", cfg, model=model)
            evo, frozen = runner.run_twins(prep)
            d = (out or Path("/tmp")) / f"propeller-sim-{tag.split()[0]}" / name
            outputs.check_outdir(d, force=True)
            summ = outputs.write_outputs(prep, d, evo, frozen, plot=False)
            onset = summ["fault_onset_t"]
            t0 = float(evo.t[0])
            on_rel = None if onset is None else onset - t0
            w = [x for x in summ["alerts"]["statustexts"] if x["severity"] == "WARNING"]
            before = [x for x in w if on_rel is not None and x["t_rel_s"] < on_rel]
            after = [x for x in w if on_rel is None or x["t_rel_s"] >= on_rel]
            first = after[0] if after and on_rel is not None else None
            fb = "; ".join(f"{x['text'][5:]} at {x['t_rel_s'] - (on_rel or 0):+.1f} s" for x in before)
            print(f"| {tag} | {name} | {len(before)}{' (' + fb + ')' if fb else ''} | {len(after)} | "
                  f"{'-' if first is None else format(first['t_rel_s'] - on_rel, '.2f')} | "
                  f"{'-' if first is None else first['text'][5:]} | {summ['verdict']['line']} |", flush=True)
    return 0


def twin_main(a, logs: Path) -> int:
    import tempfile

    from mdk_mav import config, process
    from mdk_mav.twin.evolution import limit_torch_threads

    process.configure("error", "never")
    limit_torch_threads()
    cfg = config.load(a.config)
    seeds = [int(x) for x in a.seeds.split(",")]
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="propeller-twin-"))
    held_out = HEALTHY[:2] if a.quick else HEALTHY
    folds = [(c, t) for t in held_out for c in HEALTHY if c != t] if a.strict else [(h, h) for h in held_out]
    print(dc.header("bench/propeller.py --twin"))
    if a.calibrate_on_train:
        print("calibrated on the held-out flight and the training flights together")
    print(f"recipe {a.config}, seeds {seeds}, {'evolving' if a.evolve else 'frozen'} twin; times from "
          f"take-off (the twin's gate); outputs in {out}\n")
    print("| held out | seed | flight | WARNINGs | first WARNING (s) | first WARNING | motor "
          f"{SUSPECT} named (s) | twin / const. vel. one-step | verdict | pass |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    rows = []
    for held, test in folds:
        for seed in seeds:
            for r in twin_fold(logs, held, cfg, seed, out, a.evolve, test, a.calibrate_on_train):
                rows.append(r)
                f = "-" if r["first_s"] is None else f"{r['first_s']:.1f}"
                m = "-" if r["named_s"] is None else f"{r['named_s']:.1f}"
                sk = "-" if r["skill"] is None else f"{r['skill']:.2f}"
                print(f"| {r['held']} | {r['seed']} | {r['flight']} | {r['warnings']} | {f} | "
                      f"{r['first'] or '-'} | {m} | {sk} | {r['verdict']} | {'yes' if r['ok'] else 'NO'} |",
                      flush=True)
    h = [r for r in rows if r["healthy"]]
    d = [r for r in rows if not r["healthy"]]
    print(f"\nheld-out healthy flights with a WARNING: {sum(1 for r in h if r['warnings'])}/{len(h)} "
          f"({sum(r['warnings'] for r in h)} WARNINGs); damaged flights warned naming motor {SUSPECT} within "
          f"{DEADLINE_S:g} s of take-off: {sum(1 for r in d if r['ok'])}/{len(d)}; any WARNING within "
          f"{DEADLINE_S:g} s: {sum(1 for r in d if r['first_s'] is not None and r['first_s'] <= DEADLINE_S)}"
          f"/{len(d)}; verdict unlike on damaged {sum(1 for r in d if r['verdict'].startswith('unlike'))}"
          f"/{len(d)}, looks healthy on healthy {sum(1 for r in h if r['verdict'].startswith('looks'))}"
          f"/{len(h)}")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", default=str(ROOT.parent / "shared" / "logs" / "ardupilot_cuav"))
    dc.add_args(ap)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--twin", action="store_true", help="the product's train / calibrate / replay per fold")
    ap.add_argument("--config", default=str(ROOT / "configs" / "real_10hz.yaml"), help="--twin: the recipe")
    ap.add_argument("--seeds", default="0", help="--twin: training seeds, comma-separated")
    ap.add_argument("--out", default=None, help="--twin: keep each fold's checkpoint and replay outputs here")
    ap.add_argument("--evolve", action="store_true", help="--twin: the evolving twin (default: frozen)")
    ap.add_argument("--sim", action="store_true", help="the bundled model on the quick start's flights")
    ap.add_argument("--cost", metavar="CKPT", help="time the detectors in Twin.step with this checkpoint")
    ap.add_argument("--repeat", type=int, default=3, help="--cost: passes over the flight")
    ap.add_argument("--calibrate-on-train", action="store_true",
                    help="--twin: recalibrate each fold on its held-out and its training flights together")
    ap.add_argument("--strict", action="store_true",
                    help="--twin: train on two, calibrate on the third, test on the fourth healthy flight")
    a = ap.parse_args(argv)
    if a.sim:
        return sim_main(a)
    if a.cost:
        return cost_main(a, Path(a.logs))
    logs = Path(a.logs)
    if not logs.is_dir():
        print(f"propeller: no logs at {logs}", file=sys.stderr)
        return 2
    if a.twin:
        return twin_main(a, logs)
    settings = dc.settings_of(a)
    flights = {n: dc.load_flight(logs / f"{n}.BIN") for n in HEALTHY + DAMAGED}
    held_out = HEALTHY[:2] if a.quick else HEALTHY
    print(dc.header("bench/propeller.py"))
    print(f"{dc.describe(a)}; times from take-off\n")
    separation(flights)
    summary = []
    for kind in a.kinds.split(","):
        print(f"## input: {kind}\n")
        print(f"| held out | flight | alarm (s after take-off) | episodes | first WARNING | "
              f"at {DEADLINE_S:g} s | pass |")
        print("|---|---|---|---|---|---|---|")
        rows = [r for h in held_out for r in fold(flights, h, kind, settings)]
        for r in rows:
            s = "-" if r["alarm_s"] is None else f"{r['alarm_s']:.1f}"
            later = "" if r["later"] == r["text"] else r["later"] or ""
            print(f"| {r['held']} | {r['flight']} | {s} | {r['episodes']} | {r['text'] or '-'} | {later} | "
                  f"{'yes' if r['ok'] else 'NO'} |")
        fa = sum(1 for r in rows if r["healthy"] and r["alarm_s"] is not None)
        hit = [r for r in rows if not r["healthy"]]
        timely = sum(1 for r in hit if r["alarm_s"] is not None and r["alarm_s"] <= DEADLINE_S)
        named = sum(1 for r in hit if r["motor"] == SUSPECT)
        summary.append(f"{kind}: false alarms on held-out healthy flights {fa}/{len(held_out)}; damaged "
                       f"flights alarmed within {DEADLINE_S:g} s {timely}/{len(hit)}, motor {SUSPECT} named "
                       f"{named}/{len(hit)}; all criteria {sum(r['ok'] for r in rows)}/{len(rows)}")
        print()
    print("\n".join(summary))
    return 0


if __name__ == "__main__":
    sys.exit(main())
