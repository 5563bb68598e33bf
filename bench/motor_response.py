"""Does the twin use its motor inputs as the vehicle does? (issue 21 item 2 / the brief's question 4)

    nice -n 10 python3 bench/motor_response.py MODEL.pt [MODEL2.pt ...] [--flight TLOG] [--delta 0.01]

On a simulated quad X (rotorpy's Hummingbird, the mixer known: sim/nrotor.py) a motor differential that
rolls right (more output on the left motors: ArduPilot motors 2 and 3 up, 1 and 4 down, by ``delta`` of
the output range) gives a roll acceleration of

    alpha = (1 / Ixx) sum_i M_x,i * dF_i/du_i * dir_i * delta,   dF/du = 2 k_eta omega_max^2 u

(about 690 rad/s^2 per unit of output at hover, u ~ 0.47). The same differential on the current motor
outputs of the model's input (the window's newest row and the Koopman control u) moves its one-step roll
prediction by d roll; its implied acceleration is 2 d roll / dt^2 (the command acts over one grid step).
Printed per model: the share of airborne windows where the implied acceleration has the right sign (> 0),
its median over the physical value, and the same for pitch (motors 1 and 3 up, 2 and 4 down: nose up).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.append(str(ROOT / "bench"))

# ArduPilot quad X: 1 front-right, 2 back-left, 3 front-left, 4 back-right
ROLL_RIGHT = np.array([-1.0, 1.0, 1.0, -1.0])
NOSE_UP = np.array([1.0, -1.0, 1.0, -1.0])


def physical_gain(u_hover: np.ndarray, direction: np.ndarray, axis: int) -> float:
    """Angular acceleration (rad/s^2) per unit of ``direction`` (AP motor order) at outputs u (AP order)."""
    from mdk_mav.sim import frames, nrotor
    from mdk_mav.sim.flight import OMEGA_MAX_NOMINAL, vehicle_params

    p = vehicle_params()
    f2tm, _ = nrotor.mixer(p)
    inertia = (p["Ixx"], p["Iyy"])[axis]
    # rotorpy rotor r -> AP motor: dF_r/du = 2 k_eta omega_max^2 u
    idx = frames.ROTORPY_INDEX_FOR_AP_MOTOR
    g = 0.0
    for ap, r in enumerate(idx):
        dfdu = 2.0 * p["k_eta"] * OMEGA_MAX_NOMINAL**2 * float(u_hover[ap])
        moment = f2tm[1 + axis, r]  # FLU M_x (roll), M_y (pitch: FLU +y is left, FRD pitch up = -M_y? below)
        g += moment * dfdu * direction[ap]
    # FLU M_x is FRD roll (same x axis); FLU M_y about the left axis is minus FRD pitch (about the right)
    return g / inertia * (1.0 if axis == 0 else -1.0)


def response(model, X: np.ndarray, rate: float, delta: float, direction: np.ndarray, axis: int):
    """Implied angular accelerations (rad/s^2) of the model's one-step prediction under the differential,
    per window ending at each sample with a full history (rows airborne): training/response.py's."""
    from mdk_mav.training.response import accelerations

    Xa = model.check_states(X)
    ends = np.arange(model.history - 1, len(Xa) - 1)
    return accelerations(model, Xa, rate, delta, direction, axis, ends), Xa[ends, :4]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+")
    ap.add_argument("--flight", default=str(ROOT / "tlogs" / "val_nominal.tlog"))
    ap.add_argument("--rate", type=float, default=0.0, help="grid rate (0: the model's)")
    ap.add_argument("--delta", type=float, default=0.01)
    args = ap.parse_args(argv)
    import extras_io as xio

    from mdk_mav import process
    from mdk_mav.config import Config
    from mdk_mav.model import checkpoint

    process.configure("warning")
    print("| model | formulation, extras | roll: right sign | roll: median model / physics | "
          "pitch: right sign | pitch: median model / physics |")
    print("|---|---|---|---|---|---|")
    for mp in args.models:
        model = checkpoint.load(mp)
        rate = args.rate or float(model.meta.get("rate_hz") or 20.0)
        _, parts, r = xio.airborne_with_extras(args.flight, Config(), rate)
        cells = []
        for axis, direction in ((0, ROLL_RIGHT), (1, NOSE_UP)):
            acc, u = [], []
            for _, X in parts:
                if len(X) > model.history + 1:
                    a, uu = response(model, X, r, args.delta, direction, axis)
                    acc.append(a)
                    u.append(uu)
            acc, u = np.concatenate(acc), np.concatenate(u)
            phys = np.array([physical_gain(row, direction, axis) for row in u]) * args.delta
            cells += [f"{100 * np.mean(acc > 0):.0f} %", f"{np.median(acc / phys):.2f}"]
        form = f"{model.mcfg.formulation}, {'+'.join(model.extras) or 'none'}" + (
            ", measured prior" if getattr(model, "measured_prior", False) else "")
        rate_note = f" ({r:g} Hz)" if len(args.models) == 1 else ""
        form += rate_note
        print(f"| {Path(mp).name} | {form} | " + " | ".join(cells) + " |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
