"""Real propeller damage: does the thrust-asymmetry detector find a cut propeller, and stay quiet otherwise?

    nice -n 10 python3 bench/propeller.py [--logs DIR] [--k 0.5] [--margin 1.2] [--quick]

Data: /work/shared/logs/ardupilot_cuav (SOURCES.md there): one ArduCopter 4.1.3 QUAD/X, four healthy
flights (two hovers, two straight lines) and two with one propeller cut 20 mm before take-off (motor 1's
output runs high: the suspect). There is no onset inside a flight, so "in time" means within 10 s of
take-off (the airborne gate's first sample).

Protocol, by flight: leave one healthy flight out in turn. The three others are the healthy data: the
ridge stand-in for the twin (bench/detect_common.py) is fitted on them, the bias test calibrated on their
held-out residuals (each from a ridge fitted on the other two; ``bias.choose_bias``: budget 1 per hour,
margin ``--margin``), the locator's healthy output level taken from them. The held-out healthy flight
must raise no alarm; each damaged flight must raise one within 10 s of take-off and name motor 1.

Two inputs to the same detector (``motors.ThrustAsymmetry``): ``residual`` = the ridge's one-step
residual of roll, pitch, yaw and z (what the twin will feed it); ``output`` = the motor-output
differential itself, projected through the quad-X mixer onto roll, pitch and yaw. Both are located by
the output differential against the healthy level. ``--quick``: two folds.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

import detect_common as dc  # noqa: E402

HEALTHY = ("hover_good_1", "hover_good_2", "line_good_1", "line_good_2")
DAMAGED = ("hover_cut20mm_1", "line_cut20mm_1")
SUSPECT = 1  # motor 1 runs ~100 us above the others in the damaged flights (SOURCES.md)
DEADLINE_S = 10.0


def fold(flights: dict, held: str, kind: str, k: tuple, margin: tuple, smooth: tuple) -> list[dict]:
    train = [flights[n] for n in HEALTHY if n != held]
    model, cal, level = dc.calibrate(train, kind, k, margin, smooth)
    rows = []
    for name in (held, *DAMAGED):
        f = flights[name]
        det, R = dc.detector_for(f, kind, model, cal, level)
        out = dc.run(f, det, R, look_s=DEADLINE_S)
        t_rel = None if out["alarm"] is None else out["alarm"] - f.takeoff
        healthy = name in HEALTHY
        motor = dc.named(out["later"])
        ok = (t_rel is None) if healthy else (t_rel is not None and t_rel <= DEADLINE_S and motor == SUSPECT)
        rows.append({"held": held, "flight": name, "healthy": healthy, "alarm_s": t_rel,
                     "episodes": out["episodes"], "text": (out["finding"] or {}).get("text"),
                     "later": (out["later"] or {}).get("text"), "motor": motor, "ok": ok})
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--logs", default=str(ROOT.parent / "shared" / "logs" / "ardupilot_cuav"))
    ap.add_argument("--k", type=float, default=0.5, help="reference of the residual channels, std")
    ap.add_argument("--margin", type=float, default=1.2, help="threshold margin of the residual channels")
    ap.add_argument("--k-out", type=float, default=2.0, help="reference of the output-wrench channels, std")
    ap.add_argument("--margin-out", type=float, default=2.0, help="threshold margin of the output channels")
    ap.add_argument("--smooth-out", type=float, default=1.0, help="boxcar of the output channels, s")
    ap.add_argument("--kinds", default="both,residual,output")
    ap.add_argument("--lam", type=float, default=dc.LAM, help="the ridge stand-in's penalty")
    ap.add_argument("--vertical", action="store_true", help="add the z residual channel")
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    logs = Path(a.logs)
    if not logs.is_dir():
        print(f"propeller: no logs at {logs}", file=sys.stderr)
        return 2
    dc.LAM = a.lam
    if a.vertical:
        dc.CHANNELS = dc.RESIDUALS
    flights = {n: dc.load_flight(logs / f"{n}.BIN") for n in HEALTHY + DAMAGED}
    held_out = HEALTHY[:2] if a.quick else HEALTHY
    print(dc.header("bench/propeller.py"))
    print(f"residual channels k = {a.k} std, margin {a.margin}; output channels k = {a.k_out}, margin "
          f"{a.margin_out}, boxcar {a.smooth_out:g} s; budget 1 per airborne hour; ridge penalty {a.lam:g}; "
          "times from take-off\n")
    summary = []
    for kind in a.kinds.split(","):
        print(f"## input: {kind}\n")
        print(f"| held out | flight | alarm (s after take-off) | episodes | first WARNING | "
              f"at {DEADLINE_S:g} s | pass |")
        print("|---|---|---|---|---|---|---|")
        k, m = dc.per_channel(kind, a.k, a.k_out), dc.per_channel(kind, a.margin, a.margin_out)
        sm = dc.per_channel(kind, 0.0, a.smooth_out)
        rows = [r for h in held_out for r in fold(flights, h, kind, k, m, sm)]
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
