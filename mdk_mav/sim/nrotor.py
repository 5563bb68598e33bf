"""rotorpy's Multirotor and SE3Control for any rotor count (imports rotorpy: load it only to fly).

rotorpy 3.0 assumes four rotors in two places: both classes invert the 4 x N mixer in ``__init__`` (only
square for N = 4) and ``Multirotor.step`` packs the state into a fixed 20-vector (16 + 4 rotor speeds)
through an explicit ``Multirotor._pack_state``. Everything else (body wrench, state derivative, unpacking)
already loops over ``num_rotors``. A quad gets rotorpy's classes untouched, so its flights keep their bytes.
"""

from __future__ import annotations

import numpy as np
import scipy.integrate
from rotorpy.controllers.quadrotor_control import SE3Control
from rotorpy.vehicles.hummingbird_params import quad_params
from rotorpy.vehicles.multirotor import Multirotor


def mixer(params: dict) -> tuple[np.ndarray, np.ndarray]:
    """(f_to_TM, TM_to_f): rotorpy's own 4 x N map from rotor thrusts to (thrust, moments) and its
    pseudo-inverse, the least-squares split over the rotors (the plain inverse when N = 4)."""
    k = params["k_m"] / params["k_eta"]
    arms = np.hstack([np.cross(r, [0.0, 0.0, 1.0]).reshape(-1, 1)[0:2] for r in params["rotor_pos"].values()])
    f_to_tm = np.vstack((np.ones((1, params["num_rotors"])), arms,
                         (k * np.asarray(params["rotor_directions"])).reshape(1, -1)))
    return f_to_tm, np.linalg.pinv(f_to_tm)


def _fit(obj, params: dict):
    """Give an object built on the Hummingbird stand-in geometry the real rotors and mixer."""
    obj.num_rotors = params["num_rotors"]
    obj.rotor_pos = params["rotor_pos"]
    obj.rotor_dir = np.asarray(params["rotor_directions"])
    obj.f_to_TM, obj.TM_to_f = mixer(params)
    return obj


def _stand_in(params: dict) -> dict:
    return {**params, "num_rotors": 4, "rotor_pos": quad_params["rotor_pos"],
            "rotor_directions": quad_params["rotor_directions"]}


class NRotorMultirotor(Multirotor):
    def __init__(self, params: dict, **kwargs):
        super().__init__(_stand_in(params), **kwargs)
        _fit(self, params)
        self.extract_geometry()  # hub positions for the body wrench

    @staticmethod
    def _pack(state: dict) -> np.ndarray:
        return np.concatenate([state["x"], state["v"], state["q"], state["w"], state["wind"],
                               state["rotor_speeds"]]).astype(float)

    def step(self, state, control, t_step):
        # Multirotor.step with the state vector sized for N rotors; same integration, ground handling and
        # rotor speed noise.
        cmd = np.clip(self.get_cmd_motor_speeds(state, control), self.rotor_speed_min, self.rotor_speed_max)
        sol = scipy.integrate.solve_ivp(lambda t, s: self._s_dot_fn(t, s, cmd), (0.0, t_step),
                                        self._pack(state), **self.integrator_kwargs)
        state = Multirotor._unpack_state(sol["y"][:, -1])
        state["q"] = state["q"] / np.linalg.norm(state["q"])
        if self._enable_ground and self._on_ground(state):
            state = self._handle_vehicle_on_ground(state)
        state["rotor_speeds"] += np.random.normal(scale=np.abs(self.motor_noise), size=(self.num_rotors,))
        state["rotor_speeds"] = np.clip(state["rotor_speeds"], self.rotor_speed_min, self.rotor_speed_max)
        return state


class NRotorSE3Control(SE3Control):
    """SE3Control with the N-rotor mixer and yaw given up first when a rotor would saturate.

    rotorpy's attitude gain is the same on all three axes, so a yaw rate error of ~1 rad/s (a yaw manoeuvre
    ending) asks a hexa or octa, whose yaw inertia is 3-6x the Hummingbird's, for several times the yaw
    moment its rotors' drag torque can give; clipping each rotor then also spends the roll and pitch
    authority and the vehicle flips. ArduPilot's mixer keeps thrust, roll and pitch and scales the yaw
    demand down into the remaining headroom; so does this one. ``omega_max`` and ``omega_min`` are the
    speeds the autopilot believes reachable (the flight loop updates them; battery sag lowers the top).
    """

    def __init__(self, params: dict, spin_min: float = 0.0):
        super().__init__(_stand_in(params))
        _fit(self, params)
        self.omega_max = float(params["rotor_speed_max"])
        self.spin_min = spin_min  # idle output fraction of omega_max
        self.yaw_scale = 1.0  # the last step's fraction of the yaw moment demand kept

    def update(self, t, state, flat_output):
        out = super().update(t, state, flat_output)
        u1, m = out["cmd_thrust"], out["cmd_moment"]
        f_rp = self.TM_to_f @ np.array([u1, m[0], m[1], 0.0])
        f_yaw = self.TM_to_f @ np.array([0.0, 0.0, 0.0, m[2]])
        lo = self.k_eta * (self.spin_min * self.omega_max) ** 2
        hi = self.k_eta * self.omega_max**2
        with np.errstate(divide="ignore", invalid="ignore"):
            room = np.where(f_yaw > 0, (hi - f_rp) / f_yaw, np.where(f_yaw < 0, (lo - f_rp) / f_yaw, np.inf))
        s = float(np.clip(np.min(room), 0.0, 1.0))
        f = f_rp + s * f_yaw
        out["cmd_motor_thrusts"] = f
        out["cmd_motor_speeds"] = np.sign(f) * np.sqrt(np.abs(f) / self.k_eta)
        out["cmd_moment"] = np.array([m[0], m[1], s * m[2]])
        self.yaw_scale = s
        return out


def vehicle(params: dict, **kwargs) -> Multirotor:
    return Multirotor(params, **kwargs) if params["num_rotors"] == 4 else NRotorMultirotor(params, **kwargs)


def controller(params: dict, spin_min: float = 0.0) -> SE3Control:
    return SE3Control(params) if params["num_rotors"] == 4 else NRotorSE3Control(params, spin_min)
