"""The physics loop: rotorpy's Multirotor stepped by hand under its SE3 controller, faults injected per step.

Control chain per step (all in rotorpy's ENU world / FLU body, rotor order r1..rN of the airframe):

    SE3Control -> omega_cmd -> u = clip(omega_cmd / omega_max_believed, spin_armed, 1)   (the ESC output; PWM)
               -> omega_motor = u * omega_max_true * sqrt(thrust_scale)  -> Multirotor.step

omega_max_true falls in battery-sag and the autopilot's voltage compensation knows it (so u, the PWM,
rises for the same thrust); thrust_scale < 1 on the faulty rotor in motor-degradation (the autopilot does
not know, so it sees the rotor underperform and pushes its output up).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from mdk_mav import log
from mdk_mav.errors import SimDiverged
from mdk_mav.sim.airframes import QUAD, Airframe, rotorpy_params
from mdk_mav.sim.faults import (
    Battery,
    BatterySag,
    MotorFault,
    PayloadChange,
    StuckMotor,
    WindGust,
    terminal_voltage,
)
from mdk_mav.sim.trajectory import FlightPlan

logger = log.get(__name__)

PHYSICS_HZ = 100.0  # rotorpy's own default simulation rate; control runs at the same rate
SPIN_ARMED = 0.08  # armed idle output (ArduPilot MOT_SPIN_ARM-like)
INTEGRATOR = {"method": "RK45", "rtol": 1e-3, "atol": 1e-3}
OMEGA_MAX_NOMINAL = 1000.0  # rad/s: hover sits near mid-throttle (~0.47), like a typical ArduPilot quad


def vehicle_params(motor_noise_std: float = 2.0, frame: Airframe = QUAD) -> dict:
    """rotorpy's AscTec Hummingbird (or its hexa / octa relative), with the top rotor speed lowered so hover
    needs ~47 % of it."""
    return rotorpy_params(frame, OMEGA_MAX_NOMINAL, motor_noise_std)


@dataclass
class FlightRecord:
    """Physics-rate samples; t[k] is the state before step k, u[k] the output applied during it."""

    t: np.ndarray
    pos: np.ndarray  # (n, 3) ENU m
    vel: np.ndarray  # (n, 3) ENU m/s
    quat: np.ndarray  # (n, 4) [i j k w], body FLU -> world ENU
    rates: np.ndarray  # (n, 3) FLU rad/s
    rotor: np.ndarray  # (n, N) actual rotor speeds rad/s (rotorpy order)
    u: np.ndarray  # (n, N) motor output fraction 0..1 (rotorpy order)
    armed: np.ndarray  # (n,) bool
    wind: np.ndarray  # (n, 3) ENU m/s
    ref: np.ndarray  # (n, 3) reference position ENU
    voltage: np.ndarray  # (n,) V
    current: np.ndarray  # (n,) A
    soc: np.ndarray  # (n,)
    omega_max: np.ndarray  # (n,) reachable rotor speed rad/s
    wall_s: float = 0.0
    info: dict = field(default_factory=dict)
    # What the SE3 controller commanded at each step (what an autopilot's ATTITUDE_TARGET and
    # NAV_CONTROLLER_OUTPUT carry); None in records built by hand. Disarmed: the current attitude, 0, 0.
    cmd_q: np.ndarray | None = None  # (n, 4) [i j k w] desired attitude, body FLU -> world ENU
    cmd_rates: np.ndarray | None = None  # (n, 3) FLU rad/s: the rate command (PD on the attitude error)
    cmd_thrust: np.ndarray | None = None  # (n,) collective thrust / the rotors' nominal maximum, 0..1


@dataclass
class Disturbances:
    motor: MotorFault | None = None
    sag: BatterySag | None = None
    wind: WindGust | None = None
    payload: PayloadChange | None = None
    stuck: StuckMotor | None = None

    @property
    def fault(self):
        """The one fault or disturbance of the flight (None: nominal)."""
        return self.motor or self.sag or self.wind or self.payload or self.stuck


def fly(plan: FlightPlan, dist: Disturbances, *, seed: int, physics_hz: float = PHYSICS_HZ,
        battery: Battery | None = None, motor_noise_std: float = 2.0, progress: bool = False,
        frame: Airframe = QUAD) -> FlightRecord:
    from mdk_mav.sim import nrotor

    # rotorpy draws motor noise and Dryden turbulence from numpy's global generator: seed it for the
    # flight and hand the caller's generator state back afterwards, so a flight leaves no trace on it.
    saved = np.random.get_state()
    np.random.seed(seed % (2**32))
    try:
        return _fly(plan, dist, nrotor, physics_hz=physics_hz, battery=battery,
                    motor_noise_std=motor_noise_std, progress=progress, frame=frame)
    finally:
        np.random.set_state(saved)


def _fly(plan: FlightPlan, dist: Disturbances, nrotor, *, physics_hz: float,
         battery: Battery | None, motor_noise_std: float, progress: bool, frame: Airframe) -> FlightRecord:
    params = vehicle_params(motor_noise_std, frame)
    nr = frame.n_rotors
    dt = 1.0 / physics_hz
    n = int(round(plan.duration * physics_hz)) + 1
    start = {"x": np.zeros(3), "v": np.zeros(3), "q": np.array([0.0, 0.0, 0.0, 1.0]), "w": np.zeros(3),
             "wind": np.zeros(3), "rotor_speeds": np.zeros(nr)}
    # One RK45 step per physics step: rotorpy's default tolerances (atol 1e-6) make it sub-step ~3x for the
    # 5 ms motor lag at no visible gain in tracking (RK45 at 100 Hz: 19 vs 8 evaluations per step).
    vehicle = nrotor.vehicle(params, initial_state=start, control_abstraction="cmd_motor_speeds", aero=True,
                             enable_ground=True, integrator_kwargs=INTEGRATOR)
    ctrl = nrotor.controller(params, SPIN_ARMED)
    mass0 = float(vehicle.mass)
    # the same 3S pack chemistry, its capacity grown with the rotor count (similar minutes of flight)
    bat = battery or Battery(capacity_mah=Battery.capacity_mah * nr / 4)
    gust = None
    if dist.wind is not None:
        from rotorpy.wind.dryden_winds import DrydenGust

        sigma = np.asarray(dist.wind.sigma, float)
        gust = DrydenGust(dt=dt, avg_wind=np.zeros(3), sig_wind=sigma, altitude=3.0)

    widths = {"pos": 3, "vel": 3, "quat": 4, "rates": 3, "rotor": nr, "u": nr, "wind": 3, "ref": 3}
    rec = {k: np.zeros((n, d)) for k, d in widths.items()}
    scal = {k: np.zeros(n) for k in ("voltage", "current", "soc", "omega_max")}
    cmds = {"cmd_q": np.zeros((n, 4)), "cmd_rates": np.zeros((n, 3)), "cmd_thrust": np.zeros(n)}
    thrust_max = nr * float(params["k_eta"]) * OMEGA_MAX_NOMINAL**2  # N, all rotors at the nominal top speed
    armed_arr = np.zeros(n, dtype=bool)
    t_arr = np.arange(n) * dt
    state = {k: np.array(v, dtype=float) for k, v in start.items()}
    soc = bat.soc0
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=int(plan.duration), unit="sim-s", desc="simulate", leave=False)
    wall0 = time.perf_counter()
    shown = 0
    yaw_limited = 0  # armed steps in which the N-rotor mixer cut the yaw demand
    for k in range(n):
        t = t_arr[k]
        flat = plan.update(t)
        armed = plan.armed(t)
        sag = dist.sag.fraction(t) if dist.sag is not None else 0.0
        omega_max = OMEGA_MAX_NOMINAL * (1.0 - sag)
        if armed:
            if nr != 4:  # the N-rotor mixer budgets yaw within the speeds the autopilot believes reachable
                ctrl.omega_max = omega_max
            out = ctrl.update(t, state, flat)
            cmd = out["cmd_motor_speeds"]
            cmds["cmd_q"][k], cmds["cmd_rates"][k] = out["cmd_q"], out["cmd_w"]
            cmds["cmd_thrust"][k] = min(max(float(out["cmd_thrust"]) / thrust_max, 0.0), 1.0)
            yaw_limited += int(getattr(ctrl, "yaw_scale", 1.0) < 1.0)
            u = np.clip(cmd / omega_max, SPIN_ARMED, 1.0)
        else:
            u = np.zeros(nr)
            cmds["cmd_q"][k] = state["q"]  # disarmed: no target; the attitude as it is, no rate, no thrust
        motor_cmd = u * omega_max
        if dist.motor is not None:
            motor_cmd = motor_cmd * dist.motor.speed_scale(t)
        if dist.stuck is not None and armed:
            motor_cmd = dist.stuck.apply(t, motor_cmd)
        wind = np.zeros(3)
        if gust is not None:
            turb = np.asarray(gust.update(t, state["x"]), float)
            wind = dist.wind.weight(t) * (np.asarray(dist.wind.mean_enu, float) + turb)
        frac = state["rotor_speeds"] / OMEGA_MAX_NOMINAL
        current = bat.current(frac, armed)
        volt = terminal_voltage(bat, soc, current, sag)

        rec["pos"][k], rec["vel"][k], rec["quat"][k] = state["x"], state["v"], state["q"]
        rec["rates"][k], rec["rotor"][k], rec["u"][k] = state["w"], state["rotor_speeds"], u
        rec["wind"][k], rec["ref"][k] = wind, flat["x"]
        scal["voltage"][k], scal["current"][k] = volt, current
        scal["soc"][k], scal["omega_max"][k] = soc, omega_max
        armed_arr[k] = armed
        if k == n - 1:
            break

        state["wind"] = wind
        vehicle.rotor_speed_max = omega_max
        if dist.payload is not None:
            vehicle.mass = mass0 * dist.payload.mass_scale(t)
            vehicle.weight = np.array([0.0, 0.0, -vehicle.mass * vehicle.g])
        state = vehicle.step(state, {"cmd_motor_speeds": motor_cmd}, dt)
        soc -= current * dt / 3600.0 / (bat.capacity_mah / 1000.0)
        x = state["x"]
        if not np.all(np.isfinite(x)) or np.max(np.abs(x[:2])) > 40 or x[2] > 40:
            raise SimDiverged(f"simulation diverged at t={t:.2f} s (position {np.round(x, 2).tolist()})")
        if bar is not None and int(t) > shown:
            bar.update(int(t) - shown)
            shown = int(t)
    if bar is not None:
        bar.close()
    wall = time.perf_counter() - wall0
    logger.info("sim_flown", sim_s=round(plan.duration, 1), wall_s=round(wall, 1),
                realtime_factor=round(plan.duration / max(wall, 1e-9), 2), physics_hz=physics_hz)
    info = {"yaw_limited_fraction": round(yaw_limited / max(int(armed_arr.sum()), 1), 4)} if nr != 4 else {}
    return FlightRecord(t=t_arr, armed=armed_arr, wall_s=wall, info=info, **rec, **scal, **cmds)
