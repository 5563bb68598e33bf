"""Simulated flight sets for the generalisation bench and the bundled model's recipe, generated once and
cached (``mdk_mav.sim.scenario.simulate``, the code behind ``mdk-mav simulate``; seeds fixed, so a flight
is the same bytes on the same numpy/scipy/rotorpy versions).

A cached tlog is named by its flight name plus a hash of its request and of the simulator's source, so a
changed simulator or request regenerates it and a stale file is never reused.
"""

from __future__ import annotations

import hashlib
import json
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# The issue's example of other stream rates: a log with streams at 40 / 20 / 25 Hz.
RATES_402025 = {"ATTITUDE": 40.0, "LOCAL_POSITION_NED": 20.0, "SERVO_OUTPUT_RAW": 25.0}
RATES_402540 = {"ATTITUDE": 40.0, "LOCAL_POSITION_NED": 25.0, "SERVO_OUTPUT_RAW": 40.0}
RATES_10 = {"ATTITUDE": 10.0, "LOCAL_POSITION_NED": 10.0, "SERVO_OUTPUT_RAW": 10.0}
RATES_25 = {"ATTITUDE": 25.0, "LOCAL_POSITION_NED": 25.0, "SERVO_OUTPUT_RAW": 25.0}

# Training: tlogs/train_nominal.tlog (660 s, the four original shapes at the plan's own speeds, streams at
# 50/30/50 Hz; validation tlogs/val_nominal.tlog, 240 s) plus these: slower and faster, a light breeze and
# more sensor noise, every stream at the quick-start demo's 50/30/50 Hz (the simulator's default), so the
# recipe's 30.303 Hz grid is at or below every training stream. The bench trains on exactly the bundled
# model's recipe (scripts/train_default_model.py), so its seed-0 model is that recipe's model.
TLOGS_TRAIN = ("train_nominal.tlog",)
TLOGS_VAL = ("val_nominal.tlog",)
TRAIN = {
    "tr_slow": dict(trajectory="mixed", speed_scale=0.6, seed=1102),
    "tr_fast": dict(trajectory="mixed", speed_scale=1.4, seed=1103),
    "tr_breeze_noisy": dict(scenario="wind", trajectory="mixed", seed=1105, fault_onset=12.0,
                            fault_magnitude=2.0, noise_scale=2.0),
}
# The recipe's grid: the demo's native one (LOCAL_POSITION_NED at 30 Hz assembles at 30.303 Hz).
TRAIN_RATE_HZ = 30.303
# The 2026-12-19 20 Hz candidate's set (0.6x at 25 Hz streams, 1.4x at 40/25/40 Hz), kept to rerun it.
TRAIN_20HZ = {
    "tr_slow_25hz": dict(trajectory="mixed", speed_scale=0.6, seed=1102, stream_hz=RATES_25),
    "tr_fast_402540": dict(trajectory="mixed", speed_scale=1.4, seed=1103, stream_hz=RATES_402540),
    "tr_breeze_noisy": TRAIN["tr_breeze_noisy"],
}

# Held out: never trained or validated on. Each changes one thing the training set did not have.
HELD_OUT = {
    "figure8 (unseen shape)": dict(trajectory="figure8", seed=2101),
    "2x speed": dict(trajectory="mixed", speed_scale=2.0, seed=2102),
    "gusty wind 5 m/s": dict(scenario="wind", trajectory="mixed", seed=2103, fault_onset=12.0,
                             fault_magnitude=5.0),
    # lighter gusts: the C >= gamma target read where the wind is not one of the project's faults
    "gusty wind 2.5 m/s": dict(scenario="wind", trajectory="mixed", seed=2107, fault_onset=12.0,
                               fault_magnitude=2.5),
    "streams 40/20/25 Hz": dict(trajectory="mixed", seed=2104, stream_hz=RATES_402025),
    "sensor noise x4": dict(trajectory="mixed", seed=2105, noise_scale=4.0),
    # the 2014 ArduPilot DataFlash logs in ../shared assemble at 10 Hz
    "streams 10 Hz": dict(trajectory="mixed", seed=2106, stream_hz=RATES_10),
}
TRAIN_S = 60.0
HELD_OUT_S = 75.0


def _sim_hash() -> str:
    h = hashlib.sha256()
    for p in sorted((ROOT / "mdk_mav" / "sim").glob("*.py")):
        h.update(p.name.encode() + p.read_bytes())
    return h.hexdigest()[:10]


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_")


def cached_path(cache: Path, name: str, spec: dict, duration: float, sim_hash: str) -> Path:
    key = json.dumps({**spec, "duration": duration, "sim": sim_hash}, sort_keys=True)
    return cache / f"{_slug(name)}-{hashlib.sha256(key.encode()).hexdigest()[:10]}.tlog"


def nice10() -> None:
    """Niceness 10 (a shared 2-core box), not more: ``nice -n 10`` plus this in every worker would
    otherwise stack to 19 and starve the run behind everyone else's."""
    try:
        os.nice(max(0, 10 - os.nice(0)))
    except OSError:
        pass


def _fly(args) -> tuple[str, float]:
    path, spec, duration = args
    nice10()
    from mdk_mav.sim.scenario import SimRequest, simulate

    t0 = time.perf_counter()
    req = SimRequest(scenario=spec.get("scenario", "nominal"), duration=duration, seed=spec["seed"],
                     output=Path(path), **{k: v for k, v in spec.items() if k not in ("scenario", "seed")})
    simulate(req)
    return path, time.perf_counter() - t0


def ensure(flights: dict[str, dict], duration: float, cache: Path, jobs: int = 2,
           say=print) -> dict[str, Path]:
    """{name: tlog} for every flight, simulating the ones not in ``cache`` (``jobs`` at a time)."""
    cache.mkdir(parents=True, exist_ok=True)
    sim_hash = _sim_hash()
    paths = {name: cached_path(cache, name, spec, duration, sim_hash) for name, spec in flights.items()}
    todo = [(str(paths[n]), flights[n], duration) for n in flights if not paths[n].is_file()]
    if todo:
        say(f"simulating {len(todo)} flight(s) of {duration:g} s into {cache} ({jobs} at a time)")
        with ProcessPoolExecutor(max_workers=max(1, jobs)) as pool:
            for path, wall in pool.map(_fly, todo):
                say(f"  {Path(path).name}: {wall:.0f} s wall")
    return paths


# ------------------------------------------------------------- issue 21: one manoeuvre in, others out
# Streams as in the issue (ATTITUDE / LOCAL_POSITION_NED / SERVO_OUTPUT_RAW at 40 / 20 / 25 Hz) plus the
# control loop's streams (ATTITUDE_TARGET 20 Hz, NAV_CONTROLLER_OUTPUT 10 Hz; sim/mavwriter.py), 150 s
# each. Training and validation flights are of ONE manoeuvre; every held-out flight is another manoeuvre,
# another stream rate, or the figure-eight with a rotor losing 30 % of its thrust at 100 s.
CTRL = {"ATTITUDE_TARGET": 20.0, "NAV_CONTROLLER_OUTPUT": 10.0}
ISSUE_HZ = {**RATES_402025, **CTRL}
VEHICLE = {
    "lissajous_a": dict(trajectory="lissajous", seed=3102, stream_hz=ISSUE_HZ),
    "lissajous_b": dict(trajectory="lissajous", seed=3112, stream_hz=ISSUE_HZ),
    "circle_a": dict(trajectory="circle", seed=3101, stream_hz=ISSUE_HZ),
    "circle_b": dict(trajectory="circle", seed=3111, stream_hz=ISSUE_HZ),
    "figure8": dict(trajectory="figure8", seed=3103, stream_hz=ISSUE_HZ),
    "figure8_rotor30": dict(scenario="motor-degradation", trajectory="figure8", seed=3103, stream_hz=ISSUE_HZ,
                            fault_onset=100.0, fault_magnitude=0.3, fault_profile="abrupt", fault_rotor=1),
    "minsnap": dict(trajectory="minsnap", seed=3106, stream_hz=ISSUE_HZ),
    "hover": dict(trajectory="hover", seed=3107, stream_hz=ISSUE_HZ),
    "mixed": dict(trajectory="mixed", seed=3108, stream_hz=ISSUE_HZ),
    "figure8_10hz": dict(trajectory="figure8", seed=3109, stream_hz={**RATES_10, **CTRL}),
    "figure8_503050": dict(trajectory="figure8", seed=3110, stream_hz=CTRL),
}
VEHICLE_S = 150.0
