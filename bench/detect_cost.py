"""What the new detectors cost the twin per sample: ThrustDetector and EventRules on a 50 Hz stream.

    nice -n 10 python3 bench/detect_cost.py [--minutes 5] [--frame 1,1] [--quick]

A synthetic octa / quad stream (motor outputs with noise, a residual, an attitude setpoint), calibrated
on a healthy half and then fed with a motor losing thrust half way, so that the alarm is on (and the
locator runs every sample) for about a quarter of the samples: per-sample ``update`` times, p50 / p99 /
max in microseconds (time.perf_counter_ns), and the ratio of p99 to issue 21's step budget of 0.5 ms.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

import numpy as np  # noqa: E402
from detect_common import header  # noqa: E402

from mdk_mav import geometry  # noqa: E402
from mdk_mav.credibility import thrust  # noqa: E402
from mdk_mav.credibility.events import EventRules  # noqa: E402

BUDGET_US = 500.0


def stream(n: int, n_motors: int, hz: float, seed: int, weak_from: float | None):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / hz
    U = 0.5 + 0.01 * rng.standard_normal((n, n_motors))
    if weak_from is not None:
        U[t >= weak_from, 0] += 0.05
    R = 0.003 * rng.standard_normal((n, 3))
    X = np.hstack([U, np.zeros((n, 3)), 0.02 * rng.standard_normal((n, 3))])
    return t, U, R, X


def percentiles(ns: list[int]) -> tuple[float, float, float]:
    a = np.asarray(ns, dtype=float) / 1000.0
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=5.0)
    ap.add_argument("--frame", default="3,1", help="FRAME_CLASS,FRAME_TYPE (default octa X)")
    ap.add_argument("--quick", action="store_true", help="1 minute")
    a = ap.parse_args(argv)
    cls, typ = (int(v) for v in a.frame.split(","))
    geom = geometry.geometry(cls, typ)
    hz = 50.0
    n = int((1.0 if a.quick else a.minutes) * 60 * hz)
    t, U, R, _ = stream(n, geom.n_motors, hz, 1, None)
    meta = thrust.calibrate([(t, U, R)], geom)
    det = thrust.ThrustDetector.from_meta(meta, geom)
    ev = EventRules(geom)
    t, U, R, X = stream(n, geom.n_motors, hz, 2, weak_from=t[-1] * 0.75)
    cost_t, cost_e, on = [], [], 0
    for i in range(n):
        c0 = time.perf_counter_ns()
        on += det.update(float(t[i]), U[i], R[i])
        c1 = time.perf_counter_ns()
        ev.update(float(t[i]), X[i], 0.01, -0.01)
        c2 = time.perf_counter_ns()
        cost_t.append(c1 - c0)
        cost_e.append(c2 - c1)
    print(header("bench/detect_cost.py"))
    print(f"{geom.label}, {n} samples at {hz:g} Hz, thrust alarm on for {on} of them "
          f"({(det.finding() or {}).get('text')})\n")
    print("| detector | p50 us | p99 us | max us | p99 / 0.5 ms step budget |")
    print("|---|---|---|---|---|")
    for name, c in (("ThrustDetector.update", cost_t), ("EventRules.update", cost_e),
                    ("both", [x + y for x, y in zip(cost_t, cost_e, strict=True)])):
        p50, p99, mx = percentiles(c)
        print(f"| {name} | {p50:.0f} | {p99:.0f} | {mx:.0f} | {p99 / BUDGET_US:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
