"""`mdk-mav simulate`: fly a simulated multirotor (rotorpy) and write a MAVLink 2 tlog plus a JSON sidecar."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

from mdk_mav.errors import MdkError

HELP = "simulate a flight (nominal or with a fault) with rotorpy and write a tlog + sidecar JSON"

# mirrors mdk_mav.sim.faults
SCENARIOS = ("nominal", "motor-degradation", "battery-sag", "wind", "payload-change", "stuck-motor")
# mirrors mdk_mav.sim.trajectory
TRAJECTORIES = ("mixed", "all", "hover", "lissajous", "minsnap", "circle", "figure8")
FRAMES = ("quad", "hexa", "octa")  # mirrors mdk_mav.sim.airframes


def add_arguments(p: argparse.ArgumentParser) -> None:
    # No argparse `choices`: a bad name must be one line (MdkError), not argparse's usage dump.
    p.add_argument("--scenario", default="nominal", help=f"one of {', '.join(SCENARIOS)} (default nominal)")
    p.add_argument("--duration", type=float, default=60.0, help="flight length in seconds (default 60)")
    p.add_argument("--seed", type=int, default=0, help="random seed: plan, fault, noise (default 0)")
    p.add_argument("-o", "--output", required=True, help="output .tlog; the sidecar goes next to it as .json")
    p.add_argument("--trajectory", default="mixed",
                   help=f"trajectory pieces: {', '.join(TRAJECTORIES)} (default mixed = hover, lissajous, "
                        "minsnap, circle; all = those + figure8)")
    p.add_argument("--speed-scale", type=float, default=1.0,
                   help="multiply the plan's slow/medium/fast speeds (0.25..2.5, default 1; "
                        "acceleration caps still apply)")
    p.add_argument("--frame", default="quad",
                   help=f"airframe: {', '.join(FRAMES)} (ArduPilot QUAD/X, HEXA/X, OCTA/X; default quad)")
    p.add_argument("--physics-hz", type=float, default=100.0, help="physics and control rate (default 100)")
    p.add_argument("--fault-onset", type=float, default=None,
                   help="fault start, seconds since the log start (default: drawn from the seed, after 60 s)")
    p.add_argument("--fault-magnitude", type=float, default=None,
                   help="motor: thrust fraction lost; battery: reachable speed fraction lost; "
                        "wind: mean m/s; payload: mass fraction added")
    p.add_argument("--fault-rotor", type=int, default=None,
                   help="motor-degradation, stuck-motor: ArduPilot motor 1..N of the frame")
    p.add_argument("--fault-profile", default=None, help="abrupt | gradual (default drawn from the seed)")
    p.add_argument("--rates", metavar="ATT,POS,MOT", default=None,
                   help="telemetry stream rates in Hz: ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW "
                        "(0.5..200 each; default 50,30,50)")
    p.add_argument("--control-rates", metavar="TARGET,NAV", default=None,
                   help="the control loop's streams in Hz: ATTITUDE_TARGET, NAV_CONTROLLER_OUTPUT (0 = not "
                        "sent, 0.5..200 each; default 0,0: off, the bundled logs' bytes)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


RATE_STREAMS = ("ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW")
CONTROL_STREAMS = ("ATTITUDE_TARGET", "NAV_CONTROLLER_OUTPUT")
RATE_RANGE = (0.5, 200.0)


def parse_control_rates(text: str | None) -> dict[str, float]:
    """``"TARGET,NAV"`` Hz -> {message: Hz} for the rates above 0 ({} for None); one-line MdkError else."""
    if text is None:
        return {}
    try:
        hz = [float(x) for x in text.split(",")]
    except ValueError:
        hz = []
    lo, hi = RATE_RANGE
    if len(hz) != 2 or not all(h == 0 or lo <= h <= hi for h in hz):
        raise MdkError(f"simulate: --control-rates must be two rates TARGET,NAV, each 0 or {lo:g}..{hi:g} "
                       f"Hz, got {text!r}")
    return {name: h for name, h in zip(CONTROL_STREAMS, hz, strict=True) if h > 0}


def parse_rates(text: str | None) -> dict[str, float] | None:
    """``"ATT,POS,MOT"`` Hz -> {message: Hz} (None for None); one-line MdkError on anything else."""
    if text is None:
        return None
    parts = text.split(",")
    try:
        hz = [float(x) for x in parts]
    except ValueError:
        hz = []
    lo, hi = RATE_RANGE
    if len(hz) != 3 or not all(lo <= h <= hi for h in hz):
        raise MdkError(f"simulate: --rates must be three rates ATT,POS,MOT in {lo:g}..{hi:g} Hz, "
                       f"got {text!r}")
    return dict(zip(RATE_STREAMS, hz, strict=True))


def run(args: argparse.Namespace, cfg) -> int:
    rates = parse_rates(args.rates)  # a bad value is one line before the slow imports
    control = parse_control_rates(args.control_rates)
    try:
        import rotorpy  # noqa: F401
        from rotorpy.trajectories import minsnap  # noqa: F401  (needs cvxopt)
    except ImportError as e:
        missing = e.name or "a module"
        raise MdkError(f"simulate needs rotorpy ({missing} not found): pip install mdk-mav[sim]") from None
    from mdk_mav.sim.scenario import SimRequest, sidecar_path, simulate

    req = SimRequest(scenario=args.scenario, duration=args.duration, seed=args.seed, output=Path(args.output),
                     trajectory=args.trajectory, physics_hz=args.physics_hz, fault_onset=args.fault_onset,
                     fault_magnitude=args.fault_magnitude, fault_rotor=args.fault_rotor,
                     fault_profile=args.fault_profile, frame=args.frame, speed_scale=args.speed_scale,
                     stream_hz={**(rates or {}), **control} or None,
                     progress=not args.no_progress and sys.stderr.isatty())
    side = simulate(req)
    # Record how the file was made, so it can be regenerated.
    import json

    argv = ["mdk-mav", "simulate", "--scenario", args.scenario, "--duration", f"{args.duration:g}",
            "--seed", str(args.seed), "--trajectory", args.trajectory, "-o", args.output]
    if args.frame != "quad":  # quad commands read as they did before frames existed
        argv += ["--frame", args.frame]
    if args.speed_scale != 1.0:
        argv += ["--speed-scale", f"{args.speed_scale:g}"]
    if args.rates is not None:
        argv += ["--rates", ",".join(f"{v:g}" for v in rates.values())]
    if control:
        argv += ["--control-rates", ",".join(f"{control.get(n, 0.0):g}" for n in CONTROL_STREAMS)]
    if args.physics_hz != 100.0:
        argv += ["--physics-hz", f"{args.physics_hz:g}"]
    for flag, val in (("--fault-onset", args.fault_onset), ("--fault-magnitude", args.fault_magnitude),
                      ("--fault-rotor", args.fault_rotor), ("--fault-profile", args.fault_profile)):
        if val is not None:
            argv += [flag, str(val)]
    side["command"] = shlex.join(argv)
    sidecar_path(req.output).write_text(json.dumps(side, indent=1) + "\n")
    f = side["fault"]
    extra = f", fault {f['kind']} at {f['onset_s']:.1f} s" if f else ""
    print(f"wrote {args.output} ({side['size_bytes'] / 1e6:.2f} MB, {args.duration:g} s{extra}) "
          f"and {sidecar_path(req.output)}")
    return 0
