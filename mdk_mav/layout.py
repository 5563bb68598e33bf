"""The state layout for a frame with N motors: N motor channels first, then x y z roll pitch yaw.

The paper's 10-D state is the quad case (N = 4). Everything that indexes a state asks this module for its
slices instead of writing 4 or 10, so a hexa (12-D) or octa (14-D) state flows through the same
code. Pose channels sit at the end, so they are also the last six columns whatever N is.
"""

from __future__ import annotations

MIN_MOTORS, MAX_MOTORS = 4, 8
POSE_FIELDS = ("x", "y", "z", "roll", "pitch", "yaw")
N_POSE = len(POSE_FIELDS)


def check_n_motors(n_motors) -> int:
    n = int(n_motors)
    if n != n_motors or not MIN_MOTORS <= n <= MAX_MOTORS:
        raise ValueError(f"n_motors must be an integer in {MIN_MOTORS}..{MAX_MOTORS}, got {n_motors!r}")
    return n


def state_dim(n_motors: int = 4) -> int:
    return int(n_motors) + N_POSE


def n_motors_of(dim: int) -> int:
    """Motors of a state of ``dim`` channels (the inverse of ``state_dim``)."""
    return check_n_motors(int(dim) - N_POSE)


def state_fields(n_motors: int = 4) -> tuple[str, ...]:
    return tuple(f"m{i}" for i in range(1, int(n_motors) + 1)) + POSE_FIELDS


def motors(n_motors: int = 4) -> slice:
    return slice(0, int(n_motors))


def pose(n_motors: int = 4) -> slice:
    return slice(int(n_motors), int(n_motors) + N_POSE)


def position(n_motors: int = 4) -> slice:
    return slice(int(n_motors), int(n_motors) + 3)


def attitude(n_motors: int = 4) -> slice:
    return slice(int(n_motors) + 3, int(n_motors) + N_POSE)


def index(name: str, n_motors: int = 4) -> int:
    """Column of a field ("x", "yaw", "m6", ...) in an N-motor state."""
    return state_fields(n_motors).index(name)


# Extra signals beside the state (issue 21): the autopilot's setpoints, body rates and velocities, where the
# source has them. They ride on the state's grid (state.series.Segment.E, Sample.e), NaN where a group is
# not available or stale; the state X itself never depends on them.
EXTRA_GROUPS: dict[str, tuple[str, str, str]] = {
    "att_target": ("roll_des", "pitch_des", "yaw_des"),  # attitude setpoint, rad (yaw_des next to yaw)
    "rates": ("p", "q", "r"),  # body rates FRD, rad/s
    "rates_target": ("p_des", "q_des", "r_des"),  # rate setpoint, rad/s
    "velocity": ("vn", "ve", "vd"),  # NED velocity, m/s
}
EXTRA_FIELDS: tuple[str, ...] = tuple(f for g in EXTRA_GROUPS.values() for f in g)
N_EXTRA = len(EXTRA_FIELDS)


def extra_slice(group: str) -> slice:
    """Columns of one extra group in E (``"rates"`` -> slice(3, 6))."""
    i = list(EXTRA_GROUPS).index(group)
    return slice(3 * i, 3 * i + 3)


# the autopilot's commands (they enter the Koopman control u next to the motors); the others are state
CONTROL_GROUPS = ("att_target", "rates_target")


def extra_columns(groups) -> list[int]:
    """Columns of EXTRA_FIELDS the groups occupy, in the contract's order (ValueError on an unknown one)."""
    unknown = [g for g in groups if g not in EXTRA_GROUPS]
    if unknown:
        raise ValueError(f"unknown extra signal group(s) {', '.join(unknown)} "
                         f"(known: {', '.join(EXTRA_GROUPS)})")
    cols = []
    for i, g in enumerate(EXTRA_GROUPS):
        if g in groups:
            cols += [3 * i, 3 * i + 1, 3 * i + 2]
    return cols
