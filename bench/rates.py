"""What running a model off its own grid does to the twin (the grid-rate rule, docs/FORMATS.md "Grid rate").

For each tlog (made with ``mdk-mav simulate --rates ATT,POS,MOT``, the same flight at other stream rates),
the frozen twin of a model (default: the bundled one) runs on:

* ``zoh@model``   - the model's own grid, each stream's latest sample at or before the grid point (what the
                    assembler does, live and offline: "resampled" when the streams are faster);
* ``interp@model``- the model's own grid, streams linearly interpolated (offline only: it needs the next
                    sample, and for slower streams it invents the samples in between);
* ``zoh@stream``  - the slowest stream's own grid (what ``replay --force-rate`` does, and what replay did
                    before the rule: a model run on a grid it was not trained on);

and prints the one-step pose RMSE (normalized by the model's std) of the twin, persistence and constant
velocity on the same samples, and the share of the scored samples (C defined, off the ground) with
C >= gamma. It also prints what ``runner.prepare`` (replay) decides for the file. Usage::

    nice python bench/rates.py /tmp/rates/*.tlog [--model CKPT]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def streams(path: Path):
    """{name: (boot seconds, values)} of the vehicle's ATTITUDE, LOCAL_POSITION_NED, SERVO_OUTPUT_RAW."""
    from pymavlink import mavutil

    conn = mavutil.mavmmaplog(str(path))
    out: dict[str, tuple[list, list]] = {"att": ([], []), "pos": ([], []), "mot": ([], [])}
    while True:
        m = conn.recv_msg()
        if m is None:
            break
        k = m.get_type()
        if k == "ATTITUDE":
            out["att"][0].append(m.time_boot_ms * 1e-3)
            out["att"][1].append((m.roll, m.pitch, m.yaw))
        elif k == "LOCAL_POSITION_NED":
            out["pos"][0].append(m.time_boot_ms * 1e-3)
            out["pos"][1].append((m.x, m.y, m.z))
        elif k == "SERVO_OUTPUT_RAW" and m.port == 0:
            out["mot"][0].append(m.time_usec * 1e-6)
            out["mot"][1].append([(getattr(m, f"servo{c}_raw") - 1000.0) / 1000.0 for c in (1, 2, 3, 4)])
    conn.close()
    res = {}
    for k, (t, v) in out.items():
        v = np.asarray(v, dtype=float)
        if k == "att":
            v[:, 2] = np.unwrap(v[:, 2])
        if k == "mot":
            v = np.clip(v, 0.0, 1.0)
        res[k] = (np.asarray(t), v)
    return res


def median_rate(t: np.ndarray) -> float:
    return float(1.0 / np.median(np.diff(t)))


def grid_state(st: dict, rate: float, how: str) -> tuple[np.ndarray, np.ndarray]:
    t0 = max(s[0][0] for s in st.values())
    t1 = min(s[0][-1] for s in st.values())
    g = np.arange(np.ceil(t0 * rate), np.floor(t1 * rate) + 1) / rate
    cols = []
    for k in ("mot", "pos", "att"):
        t, v = st[k]
        if how == "zoh":
            cols.append(v[np.clip(np.searchsorted(t, g + 1e-6, side="right") - 1, 0, len(t) - 1)])
        else:
            cols.append(np.column_stack([np.interp(g, t, v[:, j]) for j in range(v.shape[1])]))
    return g, np.hstack(cols)


def measure(model, cfg, t: np.ndarray, X: np.ndarray) -> dict:
    from mdk_mav.sinks import report
    from mdk_mav.twin.batch import run_twin

    run = run_twin(model, cfg, [(t, X)])
    P, V = report.persistence_pred(X), report.constvel_pred(X)
    ground = np.asarray(run.ground, dtype=bool)
    mask = report.common_mask(run.y_hat, P, V) & ~ground
    inv = report.inverse_std(model.normalize, X.shape[1])
    pose = {k: report.rmse_block(Y, X, mask, inv)["normalized_pose"]
            for k, Y in (("twin", run.y_hat), ("persistence", P), ("constvel", V))}
    scored = np.isfinite(run.C) & ~ground
    pct = 100.0 * float(np.mean(run.C[scored] >= cfg.evolution.gamma)) if scored.any() else float("nan")
    return {**pose, "pct_C_ge_gamma": pct, "samples": int(mask.sum())}


def main(argv=None) -> int:
    from mdk_mav import config, process
    from mdk_mav.errors import MdkError
    from mdk_mav.offline import runner
    from mdk_mav.state.checks import model_rate

    process.configure(level="warning")
    import torch

    torch.set_num_threads(1)
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("tlogs", nargs="+", type=Path)
    ap.add_argument("--model", default=None)
    a = ap.parse_args(argv)
    model, mpath = runner.load_model(a.model)
    mrate = model_rate(model)
    cfg = config.Config().replace("evolution", enabled=False, background=False)
    print(f"model {mpath} ({model.kind}, grid {mrate:g} Hz), frozen twin, gamma {cfg.evolution.gamma:g}")
    print(f"{'log':<22}{'streams Hz (att/pos/mot)':<26}{'variant':<14}{'grid Hz':>8}{'twin':>8}{'persist':>9}"
          f"{'constvel':>9}{'C>=gamma %':>11}{'n':>6}")
    for p in a.tlogs:
        st = streams(p)
        rates = {k: median_rate(s[0]) for k, s in st.items()}
        slow = min(rates.values())
        desc = "/".join(f"{rates[k]:.1f}" for k in ("att", "pos", "mot"))
        try:
            prep = runner.prepare(p, cfg, model=model)
            decision = f"replay: grid {prep.series.rate_hz:g} Hz (resampled={prep.rates['resampled']})"
        except MdkError as e:
            decision = f"replay: refused ({str(e).split(': ', 2)[1][:60]}...)"
        variants = [("zoh@model", mrate, "zoh"), ("interp@model", mrate, "interp")]
        if abs(slow - mrate) > 0.01 * mrate:
            variants.append(("zoh@stream", slow, "zoh"))
        for name, rate, how in variants:
            t, X = grid_state(st, rate, how)
            r = measure(model, cfg, t, X)
            print(f"{p.stem:<22}{desc:<26}{name:<14}{rate:>8.3f}{r['twin']:>8.4f}{r['persistence']:>9.4f}"
                  f"{r['constvel']:>9.4f}{r['pct_C_ge_gamma']:>11.1f}{r['samples']:>6}")
        print(f"{'':<22}{decision}")
        sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
