"""Scenarios: draw a flight plan and its disturbances from (scenario, seed), fly it, write tlog + sidecar.

Every random choice comes from generators seeded by ``seed`` (numpy's global generator is seeded too,
for the noise rotorpy draws internally), so the same command writes the same bytes.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mdk_mav import __version__, log
from mdk_mav.errors import MdkError, SimDiverged
from mdk_mav.sim import airframes, frames
from mdk_mav.sim.faults import (
    SCENARIOS,
    BatterySag,
    MotorFault,
    PayloadChange,
    StuckMotor,
    WindGust,
    level_time,
)
from mdk_mav.sim.flight import OMEGA_MAX_NOMINAL, PHYSICS_HZ, Disturbances, fly
from mdk_mav.sim.mavwriter import Timing, scaled_noise, stream_rates, write_tlog
from mdk_mav.sim.trajectory import SPEED_SCALE_RANGE, TRAJECTORY_MODES, FlightPlan, build_plan

logger = log.get(__name__)

SIDECAR_FORMAT = "mdk-mav-sim/1"
MIN_DURATION_S = 10.0
MIN_NOMINAL_BEFORE_FAULT_S = 60.0
WIND_MAX_MPS = 15.0
EPOCH_BASE = 1714557600.0  # 2024-05-01T10:00:00Z; shifted by the seed so flights don't share a clock


@dataclass
class SimRequest:
    scenario: str
    duration: float
    seed: int
    output: Path
    trajectory: str = "mixed"
    physics_hz: float = PHYSICS_HZ
    fault_onset: float | None = None  # seconds since the start of the log
    fault_magnitude: float | None = None
    fault_rotor: int | None = None  # ArduPilot motor number 1..N
    fault_profile: str | None = None  # abrupt | gradual
    progress: bool = False
    frame: str = "quad"  # quad | hexa | octa (airframes.AIRFRAMES)
    speed_scale: float = 1.0  # x the plan's slow / medium / fast speeds
    stream_hz: dict | None = None  # some streams' rates replaced, e.g. {"LOCAL_POSITION_NED": 20.0}
    noise_scale: float = 1.0  # x every SensorNoise sigma


def validate(req: SimRequest) -> None:
    if req.scenario not in SCENARIOS:
        raise MdkError(f"simulate: unknown scenario {req.scenario!r} (choose from {', '.join(SCENARIOS)})")
    if req.trajectory not in TRAJECTORY_MODES:
        raise MdkError(f"simulate: unknown trajectory {req.trajectory!r} "
                       f"(choose from {', '.join(TRAJECTORY_MODES)})")
    if not math.isfinite(req.duration) or req.duration < MIN_DURATION_S:
        raise MdkError(f"simulate: --duration must be at least {MIN_DURATION_S:g} s, got {req.duration:g}")
    if req.duration > 7200:
        raise MdkError(f"simulate: --duration {req.duration:g} s is over the 2 h limit")
    if not 50 <= req.physics_hz <= 2000:
        raise MdkError(f"simulate: --physics-hz must be within 50..2000, got {req.physics_hz:g}")
    # wind's magnitude is its mean speed in m/s (the --fault-magnitude help); the others lose a fraction
    hi, unit = (WIND_MAX_MPS, " m/s") if req.scenario == "wind" else (0.9, "")
    if req.fault_magnitude is not None and not 0.0 < req.fault_magnitude < hi:
        raise MdkError(f"simulate: --fault-magnitude must be within (0, {hi:g}){unit} for {req.scenario}, "
                       f"got {req.fault_magnitude:g}")
    n = airframes.get(req.frame).n_rotors
    if req.fault_rotor is not None and not 1 <= req.fault_rotor <= n:
        raise MdkError(f"simulate: --fault-rotor must be an ArduPilot motor 1..{n} of the {req.frame}, "
                       f"got {req.fault_rotor}")
    if req.fault_profile is not None and req.fault_profile not in ("abrupt", "gradual"):
        raise MdkError(f"simulate: --fault-profile must be abrupt or gradual, got {req.fault_profile!r}")
    if req.fault_onset is not None and not 0.0 < req.fault_onset < req.duration:
        raise MdkError(f"simulate: --fault-onset {req.fault_onset:g} s is outside the flight "
                       f"(0..{req.duration:g} s)")
    lo, hi = SPEED_SCALE_RANGE
    if not (math.isfinite(req.speed_scale) and lo <= req.speed_scale <= hi):
        raise MdkError(f"simulate: --speed-scale must be within {lo:g}..{hi:g}, got {req.speed_scale:g}")
    try:
        stream_rates(req.stream_hz)
    except ValueError as e:
        raise MdkError(f"simulate: {e}") from None
    if not (math.isfinite(req.noise_scale) and 0.0 <= req.noise_scale <= 50.0):
        raise MdkError(f"simulate: noise scale must be within 0..50, got {req.noise_scale:g}")
    if req.output.suffix != ".tlog":
        raise MdkError(f"simulate: output {req.output} should end in .tlog")


def _flight_window(plan: FlightPlan) -> tuple[float, float]:
    """(arm time, landing start): the span in which faults may start and ramps run."""
    arm = next(p.t0 for p in plan.pieces if p.armed)
    land = next(p.t0 for p in plan.pieces if p.kind == "landing")
    return arm, land


def draw_disturbances(req: SimRequest, plan: FlightPlan) -> tuple[Disturbances, dict | None]:
    """The scenario's fault from the seed (overridden by the request's explicit values)."""
    frame = airframes.get(req.frame)
    rng = np.random.default_rng([req.seed, 3])
    arm, land = _flight_window(plan)
    if req.scenario == "nominal":
        return Disturbances(), None
    if req.fault_onset is not None:
        onset = float(req.fault_onset)
    else:
        lo = arm + MIN_NOMINAL_BEFORE_FAULT_S + 5.0
        hi = max(lo, min(lo + 30.0, 0.5 * (arm + land)))
        if lo > land - 20.0:
            raise MdkError(f"simulate: --duration {req.duration:g} s is too short for a fault after "
                           f"{MIN_NOMINAL_BEFORE_FAULT_S:g} s of flight; give --fault-onset or a longer "
                           "duration")
        onset = float(rng.uniform(lo, hi))
    info: dict = {"kind": req.scenario}
    if req.scenario == "motor-degradation":
        ap_motor = req.fault_rotor or int(rng.integers(1, frame.n_rotors + 1))
        mag = req.fault_magnitude if req.fault_magnitude is not None else float(rng.uniform(0.2, 0.4))
        profile = req.fault_profile or ("abrupt" if rng.random() < 0.5 else "gradual")
        ramp = 0.0 if profile == "abrupt" else float(rng.uniform(5.0, 20.0))
        rp = frame.ap_to_rotorpy[ap_motor - 1]
        fault = MotorFault(rotor=rp, magnitude=mag, onset=onset, ramp_s=ramp, n_rotors=frame.n_rotors)
        info.update(magnitude=mag, profile=profile, ramp_s=ramp,
                    rotor={"ardupilot_motor": ap_motor, "servo_channel": ap_motor, "rotorpy_index": rp,
                           "position": frame.position(ap_motor)},
                    model="thrust of the rotor x (1 - magnitude * ramp); its speed command x sqrt of that")
        return Disturbances(motor=fault), info
    if req.scenario == "battery-sag":
        mag = req.fault_magnitude if req.fault_magnitude is not None else float(rng.uniform(0.28, 0.4))
        ramp = max(land - onset, 1.0)
        profile = req.fault_profile or "gradual"
        if profile == "abrupt":
            ramp = 0.0
        info.update(magnitude=mag, profile=profile, ramp_s=ramp, rotor=None,
                    omega_max_nominal_rad_s=OMEGA_MAX_NOMINAL,
                    omega_max_final_rad_s=OMEGA_MAX_NOMINAL * (1 - mag),
                    model="rotor_speed_max and pack voltage x (1 - magnitude * ramp)")
        return Disturbances(sag=BatterySag(magnitude=mag, onset=onset, ramp_s=ramp)), info
    if req.scenario == "payload-change":
        mag = req.fault_magnitude if req.fault_magnitude is not None else float(rng.uniform(0.2, 0.35))
        profile = req.fault_profile or "abrupt"
        ramp = 0.0 if profile == "abrupt" else float(rng.uniform(3.0, 10.0))
        info.update(magnitude=mag, profile=profile, ramp_s=ramp, rotor=None,
                    model="vehicle mass x (1 + magnitude * ramp); the controller keeps the take-off mass")
        return Disturbances(payload=PayloadChange(magnitude=mag, onset=onset, ramp_s=ramp)), info
    if req.scenario == "stuck-motor":
        ap_motor = req.fault_rotor or int(rng.integers(1, frame.n_rotors + 1))
        rp = frame.ap_to_rotorpy[ap_motor - 1]
        info.update(magnitude=None, profile="abrupt", ramp_s=0.0,
                    rotor={"ardupilot_motor": ap_motor, "servo_channel": ap_motor, "rotorpy_index": rp,
                           "position": frame.position(ap_motor)},
                    model="the rotor's speed command frozen at its value at the onset; PWM still commanded; "
                          "a quad comes down (checks.min_altitude_cruise_m)")
        return Disturbances(stuck=StuckMotor(rotor=rp, onset=onset)), info
    # wind
    speed = req.fault_magnitude if req.fault_magnitude is not None else float(rng.uniform(4.0, 7.0))
    heading = float(rng.uniform(0.0, 2 * math.pi))
    mean = (speed * math.cos(heading), speed * math.sin(heading), 0.0)
    sh = float(rng.uniform(0.8, 1.8))
    sigma = (sh, sh, float(rng.uniform(0.3, 0.6)))
    ramp = float(rng.uniform(3.0, 8.0))
    info.update(magnitude=speed, profile="gradual", ramp_s=ramp, rotor=None)
    return Disturbances(wind=WindGust(mean_enu=mean, sigma=sigma, onset=onset, ramp_s=ramp)), info


def _checks(plan: FlightPlan, rec, frame: airframes.Airframe) -> dict:
    t = rec.t
    cruise = np.zeros(len(t), dtype=bool)
    for p in plan.pieces:
        if p.kind not in ("ground", "takeoff", "landing"):
            cruise |= (t >= p.t0) & (t < p.t0 + p.T)
    euler = frames.rotorpy_quat_to_ned_euler(rec.quat)
    tilt = np.degrees(np.arccos(np.clip(np.cos(euler[:, 0]) * np.cos(euler[:, 1]), -1, 1)))
    err = np.linalg.norm(rec.pos - rec.ref, axis=1)
    armed_u = rec.u[rec.armed]
    return {
        "min_altitude_cruise_m": round(float(rec.pos[cruise, 2].min()), 3) if cruise.any() else None,
        "max_altitude_m": round(float(rec.pos[:, 2].max()), 3),
        "max_abs_xy_m": round(float(np.abs(rec.pos[:, :2]).max()), 3),
        "max_tilt_deg": round(float(tilt.max()), 2),
        "mean_tracking_error_m": round(float(err[cruise].mean()), 3) if cruise.any() else None,
        "max_tracking_error_m": round(float(err[cruise].max()), 3) if cruise.any() else None,
        "max_speed_mps": round(float(np.linalg.norm(rec.vel, axis=1).max()), 3),
        "motor_output_mean": np.round(frame.rotorpy_to_ap(armed_u.mean(axis=0)), 4).tolist(),
        "motor_output_std": np.round(frame.rotorpy_to_ap(armed_u.std(axis=0)), 4).tolist(),
        "motor_saturated_fraction": round(float(np.mean(armed_u >= 0.999)), 4),
        **rec.info,  # hexa / octa: yaw_limited_fraction
    }


def _vehicle(frame: airframes.Airframe, physics_hz: float) -> dict:
    from mdk_mav.sim.flight import vehicle_params

    p = vehicle_params(frame=frame)
    model = "rotorpy Hummingbird" if frame.n_rotors == 4 else f"rotorpy Hummingbird rotors on a {frame.label}"
    return {"model": model, "rotor_speed_max_rad_s": OMEGA_MAX_NOMINAL,
            "controller": "rotorpy SE3Control" + ("" if frame.n_rotors == 4 else ", pseudo-inverse mixer"),
            "physics_hz": physics_hz, "control_hz": physics_hz,
            "mass_kg": p["mass"], "arm_m": round(float(np.linalg.norm(p["rotor_pos"]["r1"])), 4),
            "inertia_kg_m2": [round(p[k], 6) for k in ("Ixx", "Iyy", "Izz")], "frame": frame.describe()}


def _motor_convention(frame: airframes.Airframe) -> str:
    n = frame.n_rotors
    rotors = ", ".join(f"r{i + 1}" for i in frame.ap_to_rotorpy)
    return f"SERVO_OUTPUT_RAW servo1..{n} = ArduPilot {frame.label} motors 1..{n} = rotorpy rotors {rotors}"


def _versions() -> dict:
    from importlib import metadata

    out = {"mdk_mav": __version__}
    for pkg in ("rotorpy", "pymavlink", "numpy", "scipy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def simulate(req: SimRequest) -> dict:
    """Fly and write ``req.output`` and its sidecar ``.json``; returns the sidecar content."""
    validate(req)
    frame = airframes.get(req.frame)
    plan = build_plan(req.duration, req.seed, req.trajectory, req.speed_scale)
    dist, fault = draw_disturbances(req, plan)
    rec = fly(plan, dist, seed=req.seed, physics_hz=req.physics_hz, progress=req.progress, frame=frame)
    checks = _checks(plan, rec, frame)
    # a quad with a frozen rotor cannot hold its attitude: it comes down, and that flight is the point
    crash_ok = req.scenario == "stuck-motor"
    if not crash_ok and checks["min_altitude_cruise_m"] is not None and checks["min_altitude_cruise_m"] < 0.2:
        raise SimDiverged(f"simulate: the vehicle came down to {checks['min_altitude_cruise_m']} m in cruise "
                          f"(seed {req.seed}); try another seed or a milder fault")
    trng = np.random.default_rng([req.seed, 5])
    timing = Timing(epoch0=EPOCH_BASE + (req.seed % 1000) * 3600.0,
                    boot_offset_s=float(trng.uniform(15.0, 45.0)))
    stats = write_tlog(rec, req.output, seed=req.seed, timing=timing, noise=scaled_noise(req.noise_scale),
                       frame=frame, stream_hz=req.stream_hz)
    first = stats["first_tlog"]

    def when(t_sim: float) -> dict:
        return {"onset_s": round(timing.epoch0 + t_sim - first, 6),
                "onset_tlog": round(timing.epoch0 + t_sim, 6),
                "onset_time_boot_ms": int(round((timing.boot_offset_s + t_sim) * 1000))}

    if fault is not None:
        onset_sim = dist.fault.onset
        fault.update(when(onset_sim))
        if fault["kind"] != "wind":  # the moment the latency of a gradual fault is measured from
            lv = level_time(onset_sim, float(fault.get("ramp_s") or 0.0), fault.get("magnitude"), 0.1)
            fault["level_10pct_s"] = None if lv is None else when(lv)["onset_s"]
    wind = None
    if dist.wind is not None:
        w = dist.wind
        wind = {"model": "mean wind faded in (half-cosine) + rotorpy DrydenGust turbulence", **when(w.onset),
                "ramp_s": round(w.ramp_s, 3), "mean_enu_mps": np.round(w.mean_enu, 3).tolist(),
                "mean_ned_mps": np.round(frames.enu_to_ned(w.mean_enu), 3).tolist(),
                "speed_mps": round(float(np.linalg.norm(w.mean_enu)), 3),
                "sigma_mps": np.round(w.sigma, 3).tolist(), "sigma_frame": "ENU axes"}
    arm, land = _flight_window(plan)
    side = {
        "format": SIDECAR_FORMAT,
        "tlog": req.output.name,
        "scenario": req.scenario,
        "seed": req.seed,
        "duration_s": req.duration,
        "trajectory": req.trajectory,
        "speed_scale": req.speed_scale,
        "frame": frame.name,
        "motors": frame.n_rotors,
        "command": None,  # filled by the CLI
        "vehicle": _vehicle(frame, req.physics_hz),
        "time": {"first_tlog": first, "last_tlog": stats["last_tlog"], "epoch0_tlog": timing.epoch0,
                 "boot_offset_s": round(timing.boot_offset_s, 6),
                 "note": "tlog = epoch0_tlog + t_sim + latency; "
                         "time_boot_ms = (boot_offset_s + t_sim) * 1000",
                 "arm_s": round(timing.epoch0 + arm - first, 3),
                 "landing_start_s": round(timing.epoch0 + land - first, 3)},
        "fault": fault,
        "wind": wind,
        "pieces": [{**p, "start_s": round(timing.epoch0 + p["start_s"] - first, 3),
                    "end_s": round(timing.epoch0 + p["end_s"] - first, 3)} for p in plan.describe()],
        "messages": stats["counts"],
        "stream_hz": stats["stream_hz"],
        "conventions": {
            "position": "LOCAL_POSITION_NED, origin at the take-off point, metres, z down",
            "attitude": "ATTITUDE roll/pitch/yaw: ZYX Euler angles of the FRD body in NED (ArduPilot)",
            "sim_frames": "rotorpy world ENU, body FLU; v_ned = (v_n, v_e, -v_u); R_ned_frd = P R_enu_flu D",
            "motors": _motor_convention(frame),
            "pwm": "pwm_us = 1000 + 1000 * clip(omega_cmd / omega_max, 0, 1); "
                   "1000 when disarmed, >= 1080 armed",
            "battery": "SYS_STATUS voltage: 3S pack, (OCV(soc) - R_int * I) * (1 - sag)",
        },
        "noise": stats["noise"],
        "checks": checks,
        "size_bytes": stats["bytes"],
        "sim_wall_s": round(rec.wall_s, 2),
        "versions": _versions(),
    }
    sidecar_path(req.output).write_text(json.dumps(side, indent=1) + "\n")
    logger.info("sim_written", tlog=str(req.output), bytes=stats["bytes"], scenario=req.scenario,
                seed=req.seed, wall_s=round(rec.wall_s, 1))
    return side


def sidecar_path(tlog: Path) -> Path:
    return Path(tlog).with_suffix(".json")
