"""Simulated rotor faults: 10 / 20 / 30 % thrust lost on each motor of a quad, hexa and octa.

    nice -n 10 python3 bench/rotor_faults.py [--cache DIR] [--frames quad,hexa,octa] [--k 0.5]
                                             [--margin 1.2] [--kinds residual,output] [--quick]

Flights (made once with the product's own ``python -m mdk_mav simulate``, 60 s each, kept in --cache):
per frame three nominal calibration flights (trajectories circle, lissajous, hover; seeds 101-103), two
nominal test flights on other manoeuvres (figure8, minsnap; seeds 201-202), and one fault flight per motor
and magnitude (``--scenario motor-degradation --fault-profile abrupt --fault-onset 30``, figure8 or
minsnap, seed 300 + 10 motor + j). The detectors are calibrated on the calibration flights only
(bench/detect_common.calibrate: the ridge stand-in for the twin fitted on them, the bias test on their
held-out residuals, the locator's healthy level), then run on the test flights, unseen manoeuvres.

Scored: a false alarm is any alarm on a nominal test flight or before a fault's onset; latency = first
alarm at or after the onset minus the onset (targets: <= 1 s at 30 %, <= 3 s at 10 %); the motor named
in that alarm's finding against the one the sidecar says failed (confusion table, "?" = cannot tell,
"-" = no alarm). ``--quick``: the quad, motors 1 and 3, 10 and 30 %.

``--twin``: the product end to end instead of the ridge stand-in (its detectors run inside the twin:
twin/detectors.py). Per frame ``train_files`` with the default config (or ``--config``) on the circle and
Lissajous calibration flights, validated on the hover one, then ``mdk-mav calibrate``'s calibration on all
three (``--calibrate-on`` val: the hover flight alone); every test flight replayed by the frozen twin
(``twin.batch.run_twin``: the replay's loop) and the GCS WARNINGs read from what it sent the operator
(``TwinRun.statustexts``). False WARNING = any on a nominal test flight or before a fault's onset; latency =
the first WARNING at or after the onset; the motor named = the first "motor N (" in a WARNING after it.
Every flight carries the autopilot's setpoints (``--control-rates 50,10``, the default model's inputs).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

import detect_common as dc  # noqa: E402

from mdk_mav.sources.sidecar import flight_onset  # noqa: E402

FRAMES = {"quad": 4, "hexa": 6, "octa": 8}
MAGNITUDES = (0.1, 0.2, 0.3)
TARGET_S = {0.1: 3.0, 0.2: 3.0, 0.3: 1.0}  # 20 %: no target of its own; held to the 10 % one
DURATION_S, ONSET_S = 60, 30
CTRL = "50,10"  # ATTITUDE_TARGET / NAV_CONTROLLER_OUTPUT Hz: the setpoints the default model reads


def plan(frame: str, quick: bool) -> list[tuple[str, list[str], dict]]:
    """(name, simulate arguments, what it is) for every flight of a frame."""
    jobs = []
    for i, traj in enumerate(("circle", "lissajous", "hover")):
        args = ["--scenario", "nominal", "--trajectory", traj, "--seed", str(101 + i)]
        jobs.append((f"{frame}_cal{i}", args, {"role": "cal"}))
    for i, traj in enumerate(("figure8", "minsnap")[: 1 if quick else 2]):
        args = ["--scenario", "nominal", "--trajectory", traj, "--seed", str(201 + i)]
        jobs.append((f"{frame}_nom{i}", args, {"role": "nominal"}))
    motors = (1, 3) if quick else range(1, FRAMES[frame] + 1)
    for m in motors:
        for j, mag in enumerate(MAGNITUDES):
            if quick and mag == 0.2:
                continue
            traj = ("figure8", "minsnap")[(m + j) % 2]
            args = ["--scenario", "motor-degradation", "--trajectory", traj, "--seed", str(300 + 10 * m + j),
                    "--fault-onset", str(ONSET_S), "--fault-magnitude", str(mag), "--fault-rotor", str(m),
                    "--fault-profile", "abrupt"]
            jobs.append((f"{frame}_m{m}_{int(round(mag * 100))}", args,
                         {"role": "fault", "motor": m, "magnitude": mag}))
    return jobs


def make(cache: Path, frame: str, name: str, args: list[str]) -> Path:
    out = cache / f"{name}.tlog"
    if not out.exists():
        cmd = [sys.executable, "-m", "mdk_mav", "simulate", "--frame", frame, "--duration", str(DURATION_S),
               "--no-progress", "--control-rates", CTRL, "-o", str(out), *args]
        subprocess.run(cmd, check=True, capture_output=True)
    return out


def evaluate(frame: str, flights: dict, jobs, kind: str, settings: dict) -> list[dict]:
    model, meta = dc.calibrate([flights[n] for n, _, w in jobs if w["role"] == "cal"], kind, settings)
    rows = []
    for name, _, what in jobs:
        if what["role"] == "cal":
            continue
        f = flights[name]
        R = None if model is None else model.residual(f)
        out = dc.run(f, dc.fresh(meta, f), R, onset=f.onset, look_s=TARGET_S.get(what.get("magnitude"), 3.0))
        nominal = what["role"] == "nominal"
        rows.append({"frame": frame, "flight": name, **what,
                     "false_alarm": out["alarm"] is not None if nominal else out["false"] is not None,
                     "false_text": ((out["finding"] if nominal else out["false_finding"]) or {}).get("text",
                                                                                                      ""),
                     "latency": None if nominal or out["alarm"] is None else out["alarm"] - f.onset,
                     "named": dc.named(out["later"]), "named_first": dc.named(out["finding"]),
                     "alarmed": not nominal and out["alarm"] is not None,
                     "text": (out["later"] or {}).get("text")})
    return rows


def report(rows: list[dict], frames: list[str]) -> None:
    nominal = [r for r in rows if r["role"] == "nominal"]
    faults = [r for r in rows if r["role"] == "fault"]
    fa = [r for r in rows if r["false_alarm"]]
    which = ", ".join(f"{r['flight']} ({r['false_text']})" for r in fa)
    print(f"false alarms: {len(fa)} (nominal test flights {len(nominal)}, plus the {len(faults)} fault "
          f"flights' first {ONSET_S} s){': ' if fa else ''}{which}\n")
    print("| frame | magnitude | alarmed | latency median / max (s) | within target | motor named right |")
    print("|---|---|---|---|---|---|")
    for fr in frames:
        for mag in MAGNITUDES:
            rs = [r for r in faults if r["frame"] == fr and r["magnitude"] == mag]
            if not rs:
                continue
            lat = sorted(r["latency"] for r in rs if r["latency"] is not None)
            med = "-" if not lat else f"{lat[len(lat) // 2]:.2f} / {lat[-1]:.2f}"
            ok = sum(1 for r in rs if r["latency"] is not None and r["latency"] <= TARGET_S[mag])
            named = sum(1 for r in rs if r["named"] == r["motor"])
            print(f"| {fr} | {int(mag * 100)} % | {len(lat)}/{len(rs)} | {med} | {ok}/{len(rs)} "
                  f"(<= {TARGET_S[mag]:g} s) | {named}/{len(rs)} |")
    for fr in frames:
        rs = [r for r in faults if r["frame"] == fr]
        if not rs:
            continue
        ms = sorted({r["motor"] for r in rs})
        print(f"\nconfusion, {fr} (rows: the motor that failed; columns: the motor named, ? = cannot tell, "
              "- = no alarm)\n")
        cols = [*range(1, FRAMES[fr] + 1), "?", "-"]
        print("| failed | " + " | ".join(str(c) for c in cols) + " |")
        print("|---" * (len(cols) + 1) + "|")
        for m in ms:
            cnt = {c: 0 for c in cols}
            for r in rs:
                if r["motor"] == m:
                    cnt["-" if not r["alarmed"] else ("?" if r["named"] is None else r["named"])] += 1
            print(f"| {m} | " + " | ".join(str(cnt[c] or ".") for c in cols) + " |")


def twin_rows(frame: str, flights: dict, jobs, cfg, calibrate_on: str, seed: int) -> tuple[list[dict], str]:
    """--twin: train + calibrate the product's twin for a frame, replay every test flight (rows as
    ``evaluate`` gives them) and a line saying how the twin was made."""
    from mdk_mav.offline import runner
    from mdk_mav.training import calibrate as calibration
    from mdk_mav.training.pipeline import train_files
    from mdk_mav.twin.batch import run_twin

    cal = [n for n, _, w in jobs if w["role"] == "cal"]
    train, val = [str(flights[n]) for n in cal[:-1]], [str(flights[cal[-1]])]
    model, report = train_files(train, cfg.replace("train", seed=seed), val_paths=val, progress=False)
    rcfg = runner.replay_config(cfg, no_evolve=True)
    if calibrate_on == "all":  # what `mdk-mav calibrate MODEL cal*.tlog` does, on the training flights too
        cfl = [calibration.nominal_flight(model, rcfg, runner.prepare(p, rcfg.replace(
            "credibility", calibration="off"), model=model).series, Path(p).name) for p in val + train]
        calibration.calibrate_model(model, rcfg, cfl, "bench: the three calibration flights")
    one = (report["comparison"]["mdk"]["rmse_pose"] / min(report["comparison"][b]["rmse_pose"]
                                                          for b in ("persistence", "constvel"))
           if model.kind == "mdk" else float("nan"))
    made = (f"{frame}: {model.kind} ({model.mcfg.formulation}, extras {'+'.join(model.extras) or 'none'}) "
            f"trained on {', '.join(Path(p).stem for p in train)}, validated on {Path(val[0]).stem} (1-step "
            f"{one:.2f}x the better baseline there), calibrated on {calibrate_on}; thrust test "
            f"{'on' if (model.meta.get('calibration') or {}).get('detector', {}).get('thrust') else 'off'}")
    rows = []
    for name, _, what in jobs:
        if what["role"] == "cal":
            continue
        prep = runner.prepare(flights[name], rcfg, model=model)
        run = run_twin(model, prep.cfg, prep.series)
        onset = flight_onset(flights[name])[1] if what["role"] == "fault" else None  # the tlog clock
        warns = [(t, text) for t, sev, text in run.statustexts() if sev == 4]  # MAV_SEVERITY_WARNING
        nominal = what["role"] == "nominal"
        before = warns if nominal else [w for w in warns if w[0] < onset]
        after = [] if nominal else [w for w in warns if w[0] >= onset]
        named = None
        for _, text in after:
            m = re.search(r"motor (\d+) \(", text)
            if m:
                named = int(m.group(1))
                break
        rows.append({"frame": frame, "flight": name, **what, "false_alarm": bool(before),
                     "false_text": before[0][1] if before else "",
                     "latency": after[0][0] - onset if after else None, "named": named, "named_first": named,
                     "alarmed": bool(after), "text": after[0][1] if after else None})
    return rows, made


def twin_main(a, cache: Path, frames: list[str]) -> int:
    from mdk_mav import config

    cfg = config.load(a.config)
    print(dc.header("bench/rotor_faults.py --twin"))
    print(f"config {a.config or 'defaults'}; {DURATION_S} s flights, abrupt onset at {ONSET_S} s; the "
          "product's twin trained on circle + lissajous, validated on hover; tests on figure8 / minsnap\n")
    rows, made = [], []
    for fr in frames:
        jobs = plan(fr, a.quick)
        flights = {name: make(cache, fr, name, args) for name, args, _ in jobs}
        r, m = twin_rows(fr, flights, jobs, cfg, a.calibrate_on, a.seed)
        rows += r
        made.append(m)
    print("\n".join(made) + "\n")
    report(rows, frames)
    print("\n| flight | first WARNING after the onset (s) | its text |\n|---|---|---|")
    for r in rows:
        if r["role"] == "fault":
            lat = "-" if r["latency"] is None else f"{r['latency']:.2f}"
            print(f"| {r['flight']} | {lat} | {r['text'] or ''} |")
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", default="/tmp/mdk-rotor-faults-ctl")
    ap.add_argument("--frames", default="quad,hexa,octa")
    dc.add_args(ap)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--twin", action="store_true", help="the product's twin instead of the ridge stand-in")
    ap.add_argument("--config", default=None, help="--twin: the config to train and replay with")
    ap.add_argument("--calibrate-on", choices=("all", "val"), default="all",
                    help="--twin: calibrate on the three calibration flights (default) or the hover one")
    ap.add_argument("--seed", type=int, default=0, help="--twin: training seed")
    a = ap.parse_args(argv)
    if a.twin:
        from mdk_mav import process

        process.configure("error", "never")
        cache = Path(a.cache)
        cache.mkdir(parents=True, exist_ok=True)
        return twin_main(a, cache, ["quad"] if a.quick else [f for f in a.frames.split(",") if f])
    settings = dc.settings_of(a)
    cache = Path(a.cache)
    cache.mkdir(parents=True, exist_ok=True)
    frames = ["quad"] if a.quick else [f for f in a.frames.split(",") if f]
    print(dc.header("bench/rotor_faults.py"))
    print(f"{dc.describe(a)}; {DURATION_S} s flights, abrupt onset at {ONSET_S} s; calibration on circle / "
          "lissajous / hover, tests on figure8 / minsnap\n")
    by_kind: dict[str, list[dict]] = {k: [] for k in a.kinds.split(",")}
    for fr in frames:
        jobs = plan(fr, a.quick)
        flights = {}
        for name, args, what in jobs:
            path = make(cache, fr, name, args)
            onset = flight_onset(path)[1] if what["role"] == "fault" else None
            flights[name] = dc.load_flight(path, onset=onset)
        for kind in by_kind:
            by_kind[kind] += evaluate(fr, flights, jobs, kind, settings)
    for kind, rows in by_kind.items():
        print(f"## input: {kind}\n")
        report(rows, frames)
        print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
