"""One line per bench/vehicle.py run (its --json): the held-out flights summarised.

    python3 bench/vehicle_summary.py RUN.json [RUN2.json ...] [--exclude NAME,NAME] [--per-flight]

Per run and model kind: the one-step and 0.5 s ratio to the better of persistence / constant velocity
(mean over the held-out nominal flights of the per-flight mean over seeds, and the worst flight), the
same against the model's own prior, the share of nominal scored time with C >= gamma, and on the fault
flight (sidecar) the frozen twin's C before / after the onset, its first C < gamma, the evolving twin's
triggers / accepted evolutions after the onset.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np


def _m(v):
    a = [x for x in v if x is not None and isinstance(x, (int, float)) and math.isfinite(x)]
    return float(np.mean(a)) if a else float("nan")


def per_flight(res: list[dict], kind: str) -> dict[str, dict]:
    out: dict[str, dict] = {}
    for r in res:
        if r["kind"] != kind:
            continue
        for name, v in r["scores"].items():
            if not v["model"].get("n"):
                continue
            d = out.setdefault(name, {k: [] for k in ("r1", "rh", "p1", "ph", "c_ok", "c_pre", "c_post",
                                                      "detect_s", "trig", "acc", "below_post", "rho_h",
                                                      "alarm_s")})
            best1 = min(v["persistence"]["z1"], v["constvel"]["z1"])
            besth = min(v["persistence"]["zh"], v["constvel"]["zh"])
            d["r1"].append(v["model"]["z1"] / best1)
            d["rh"].append(v["model"]["zh"] / besth)
            if "prior" in v:
                d["p1"].append(v["model"]["z1"] / v["prior"]["z1"])
                d["ph"].append(v["model"]["zh"] / v["prior"]["zh"])
            c = v.get("cred") or {}
            d["c_ok"].append(c.get("c_ok"))
            d["rho_h"].append(c.get("rho_h_median"))
            for k, src in (("c_pre", "c_pre"), ("c_post", "c_post"), ("detect_s", "detect_s"),
                           ("trig", "triggers_post"), ("acc", "accepted_post"), ("below_post", "below_post"),
                           ("alarm_s", "alarm_s")):
                if src in c:
                    d[k].append(c[src])
    return {n: {k: _m(v) for k, v in d.items()} | {"runs": len(d["r1"])} for n, d in out.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--exclude", default="", help="flights (name prefixes) left out of the nominal means")
    ap.add_argument("--per-flight", action="store_true")
    ap.add_argument("--pooled", action="store_true",
                    help="bench/realflight.py's per-(fold, seed) pooled ratios")
    args = ap.parse_args(argv)
    if args.pooled:
        main_pooled(args.runs)
        return 0
    skip = [s for s in args.exclude.split(",") if s]
    print("| run | model | 1-step / best base: mean (worst) | 0.5 s: mean (worst) | "
          "vs own prior 1-step / 0.5 s "
          "| C ≥ γ nominal | ρ_H median | fault: C pre / post, detect s, triggers / accepted |")
    print("|---|---|---|---|---|---|---|---|")
    for path in args.runs:
        d = json.loads(path.read_text())
        kinds = sorted({r["kind"] for r in d["results"]})
        for kind in kinds:
            pf = per_flight(d["results"], kind)
            nominal = {n: v for n, v in pf.items() if not (v["c_pre"] == v["c_pre"])  # no fault
                       and not any(n.startswith(s) for s in skip)}
            fault = {n: v for n, v in pf.items() if v["c_pre"] == v["c_pre"]}
            if not nominal:
                continue

            def agg(k, nominal=nominal):
                v = [x[k] for x in nominal.values() if x[k] == x[k]]
                return (np.mean(v), np.max(v)) if v else (float("nan"), float("nan"))

            (a1, w1), (ah, wh), (p1, _), (ph, _) = agg("r1"), agg("rh"), agg("p1"), agg("ph")
            c_ok, rho = agg("c_ok")[0], agg("rho_h")[0]
            ft = "-"
            for v in fault.values():
                ft = (f"{v['c_pre']:.3f} / {v['c_post']:.3f}, {v['detect_s']:.2f} s, "
                      f"{v['trig']:.1f} / {v['acc']:.1f}")
            print(f"| {path.stem} | {kind} | {a1:.3f} ({w1:.3f}) | {ah:.3f} ({wh:.3f}) | "
                  f"{p1:.3f} / {ph:.3f} | "
                  f"{100 * c_ok:.1f} % | {rho:.2f} | {ft} |")
            if args.per_flight:
                for n, v in sorted(pf.items()):
                    print(f"|   | {n} | {v['r1']:.3f} | {v['rh']:.3f} | {v['p1']:.3f} / {v['ph']:.3f} | "
                          f"{100 * v['c_ok']:.1f} % | {v['rho_h']:.2f} | |")
    return 0



def pooled(res: list[dict], kind: str) -> dict:
    """bench/realflight.py's protocol: per (fold, seed) the pose RMSE over the rows of all the fold's test
    flights, its ratio to the better baseline on the same rows; mean +- std over (fold, seed)."""
    r1, rh, p1, ph = [], [], [], []
    for r in res:
        if r["kind"] != kind:
            continue
        sc = [v for v in r["scores"].values() if v["model"].get("n")]
        if not sc:
            continue

        def pool(who, key, sc=sc):
            n = sum(v[who]["n"] for v in sc)
            return math.sqrt(sum(v[who]["n"] * v[who][key] ** 2 for v in sc) / n)

        r1.append(pool("model", "z1") / min(pool("persistence", "z1"), pool("constvel", "z1")))
        rh.append(pool("model", "zh") / min(pool("persistence", "zh"), pool("constvel", "zh")))
        if all("prior" in v for v in sc):
            p1.append(pool("model", "z1") / pool("prior", "z1"))
            ph.append(pool("model", "zh") / pool("prior", "zh"))
    f = lambda v: f"{np.mean(v):.3f} ± {np.std(v):.3f}" if v else "-"  # noqa: E731
    return {"n": len(r1), "one": f(r1), "roll": f(rh), "prior": f"{f(p1)} / {f(ph)}"}


def main_pooled(paths: list[Path]) -> None:
    print("| run | model | runs | 1-step / best base | 0.5 s / best base | vs own prior 1-step / 0.5 s |")
    print("|---|---|---|---|---|---|")
    for path in paths:
        d = json.loads(path.read_text())
        for kind in sorted({r["kind"] for r in d["results"]}):
            p = pooled(d["results"], kind)
            print(f"| {path.stem} | {kind} | {p['n']} | {p['one']} | {p['roll']} | {p['prior']} |")


if __name__ == "__main__":
    raise SystemExit(main())
