"""Frame and actuator conventions between rotorpy and an ArduPilot-style telemetry stream.

rotorpy works in a z-up world and a z-up body: the weight is ``[0, 0, -m g]`` and each rotor thrusts
along body +z. We read its world axes as ENU (x east, y north, z up) and its body axes as FLU
(x forward, y left, z up); the quaternion ``q = [i, j, k, w]`` (scipy, scalar last) rotates body
vectors into the world (``v_world = R(q) v_body``).

MAVLink/ArduPilot use NED (x north, y east, z down) and an FRD body (x forward, y right, z down),
with ZYX Euler angles ``R_ned_frd = Rz(yaw) Ry(pitch) Rx(roll)``. So

    v_ned     = P v_enu,                 P = [[0, 1, 0], [1, 0, 0], [0, 0, -1]]
    v_frd     = D v_flu,                 D = diag(1, -1, -1)
    R_ned_frd = P R_enu_flu D
    yaw_ned   = pi/2 - yaw_enu           (yaw_ned = +90 deg: nose east)

Motor numbering. rotorpy's Hummingbird/Crazyflie rotors r1..r4 sit at FLU (+x +y), (+x -y), (-x -y),
(-x +y), i.e. front-left, front-right, rear-right, rear-left, with ``rotor_directions = [1, -1, 1, -1]``:
a +1 rotor pushes the body's yaw moment positive (counter-clockwise from above), so it spins clockwise.
That is exactly ArduPilot's QUAD/X layout: motor 1 front-right CCW, 2 rear-left CCW, 3 front-left CW,
4 rear-right CW. Hence ArduPilot motor n (servo output n) is rotorpy rotor
``ROTORPY_INDEX_FOR_AP_MOTOR[n-1]``.

PWM. A motor's output is the commanded rotor speed as a fraction of the speed the autopilot believes is
reachable, mapped linearly: ``pwm = 1000 + 1000 * clip(omega_cmd / omega_max, 0, 1)`` microseconds.
"""

from __future__ import annotations

import numpy as np

P_ENU_TO_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
D_FLU_TO_FRD = np.diag([1.0, -1.0, -1.0])

# ArduPilot motor 1..4 -> rotorpy rotor index 0..3 (r1 front-left, r2 front-right, r3 rear-right,
# r4 rear-left)
ROTORPY_INDEX_FOR_AP_MOTOR = (1, 3, 0, 2)
# rotorpy rotor index -> ArduPilot motor number
AP_MOTOR_FOR_ROTORPY_INDEX = tuple(ROTORPY_INDEX_FOR_AP_MOTOR.index(i) + 1 for i in range(4))

PWM_MIN = 1000
PWM_MAX = 2000


def enu_to_ned(v: np.ndarray) -> np.ndarray:
    """World vectors, shape (3,) or (n, 3)."""
    return np.asarray(v, dtype=float) @ P_ENU_TO_NED.T


def flu_to_frd(v: np.ndarray) -> np.ndarray:
    """Body vectors (e.g. body rates), shape (3,) or (n, 3)."""
    return np.asarray(v, dtype=float) @ D_FLU_TO_FRD.T


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Scalar-last unit quaternions (n, 4) or (4,) -> rotation matrices (n, 3, 3) or (3, 3)."""
    q = np.asarray(q, dtype=float)
    single = q.ndim == 1
    q = np.atleast_2d(q)
    q = q / np.linalg.norm(q, axis=1, keepdims=True)
    x, y, z, w = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    R = np.empty((len(q), 3, 3))
    R[:, 0, 0] = 1 - 2 * (y * y + z * z)
    R[:, 0, 1] = 2 * (x * y - z * w)
    R[:, 0, 2] = 2 * (x * z + y * w)
    R[:, 1, 0] = 2 * (x * y + z * w)
    R[:, 1, 1] = 1 - 2 * (x * x + z * z)
    R[:, 1, 2] = 2 * (y * z - x * w)
    R[:, 2, 0] = 2 * (x * z - y * w)
    R[:, 2, 1] = 2 * (y * z + x * w)
    R[:, 2, 2] = 1 - 2 * (x * x + y * y)
    return R[0] if single else R


def enu_flu_to_ned_frd(R_enu_flu: np.ndarray) -> np.ndarray:
    return P_ENU_TO_NED @ R_enu_flu @ D_FLU_TO_FRD


def euler_zyx(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (n, 3, 3) or (3, 3) -> (roll, pitch, yaw) with R = Rz(yaw) Ry(pitch) Rx(roll)."""
    R = np.asarray(R, dtype=float)
    single = R.ndim == 2
    R = R.reshape(-1, 3, 3)
    roll = np.arctan2(R[:, 2, 1], R[:, 2, 2])
    pitch = -np.arcsin(np.clip(R[:, 2, 0], -1.0, 1.0))
    yaw = np.arctan2(R[:, 1, 0], R[:, 0, 0])
    out = np.stack([roll, pitch, yaw], axis=1)
    return out[0] if single else out


def euler_to_quat_wxyz(euler: np.ndarray) -> np.ndarray:
    """ZYX Euler angles (roll, pitch, yaw), shape (3,) or (n, 3) -> unit quaternions [w, x, y, z] (MAVLink's
    order, e.g. ATTITUDE_TARGET.q) of R = Rz(yaw) Ry(pitch) Rx(roll); the inverse of ``euler_zyx``."""
    e = np.asarray(euler, dtype=float)
    single = e.ndim == 1
    e = np.atleast_2d(e)
    cr, sr = np.cos(e[:, 0] / 2), np.sin(e[:, 0] / 2)
    cp, sp = np.cos(e[:, 1] / 2), np.sin(e[:, 1] / 2)
    cy, sy = np.cos(e[:, 2] / 2), np.sin(e[:, 2] / 2)
    q = np.stack([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                  cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy], axis=1)
    return q[0] if single else q


def rotorpy_quat_to_ned_euler(q: np.ndarray) -> np.ndarray:
    """rotorpy attitude quaternion(s) (ENU world, FLU body) -> ArduPilot (roll, pitch, yaw) in NED/FRD."""
    return euler_zyx(enu_flu_to_ned_frd(quat_to_matrix(q)))


def pwm_from_fraction(u: np.ndarray) -> np.ndarray:
    """Motor output fraction in [0, 1] -> integer PWM microseconds in [1000, 2000]."""
    u = np.clip(np.asarray(u, dtype=float), 0.0, 1.0)
    return np.rint(PWM_MIN + (PWM_MAX - PWM_MIN) * u).astype(int)


def rotorpy_to_ap_order(m: np.ndarray) -> np.ndarray:
    """Per-rotor values (..., 4) in rotorpy order -> ArduPilot motor order 1..4."""
    return np.asarray(m)[..., list(ROTORPY_INDEX_FOR_AP_MOTOR)]


def wrap_pi(a: np.ndarray) -> np.ndarray:
    return (np.asarray(a, dtype=float) + np.pi) % (2 * np.pi) - np.pi
