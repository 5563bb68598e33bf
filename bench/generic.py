"""The generic twin's model (mdk_mav/model/generic.py) against persistence and constant velocity, at any rate.

    nice -n 10 python3 bench/generic.py [--sims DIR] [--fit] [--levels] [--no-credibility] [--out FILE]

Data (nothing here is trained on a vehicle; the four constants are physical):
  * simulated flights (``python -m mdk_mav simulate``, 60 s, made into --sims when missing): the FIT set
    (circle, lissajous, figure8, hover; seed 1) and the TEST set (mixed, minsnap, all; seed 2), each at
    10, 20, 30 and 50 Hz (``--rates R,R,R``: the same flight, telemetry at that rate);
  * the shared real logs: CUAV (six flights, 10 Hz), Erle (twelve, 10 Hz), the ArduPilot SITL logs before
    their motor stops (t < onset - 1 s, SOURCES.md there), the PX4 ULogs with airborne samples.
Scoring: on the nominal airborne samples (``training.data.airborne_spans``, what replay scores), common rows
for every model (from the 3rd sample of a span), one-step predictions and rollouts of 0.5 s (round(0.5 *
rate) steps, the recorded motors and - for the generic model - the recorded setpoints as commands), scored
at their last step. Units: pose RMSE in the generic model's fixed z-scores (one reference for all models),
position RMSE in m, attitude RMSE in deg (yaw wrapped).

``--fit`` searches tau_pos and tau_att on the FIT sims (all rates together: the objective is the mean over
rates of one-step + 0.5 s pose RMSE, so one set must serve every rate), and the weights of the measured
velocity and rates and the setpoint loop (omega, zeta, yaw setpoint on/off) on the SITL logs before the
fault (written by ArduPilot itself; the simulator writes no setpoint); CUAV, Erle and PX4 stay unseen;
``--levels`` writes mdk_mav/data/generic_levels.json (one-step and H-step error levels per rate on the FIT
sims, with the constants of this run). Without them the bench measures
the constants in generic.py. Credibility: the Twin (frozen, default config) with the generic model on the
healthy flights (CUAV good, Erle 5-12-2014_218 "the longest healthy one", the TEST sims): share of scored
airborne samples with C >= 0.9.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

SHARED = ROOT.parent / "shared"
RATES = (10, 20, 30, 50)
FIT = ("circle", "lissajous", "figure8", "hover")
TEST = ("mixed", "minsnap", "all", "mixed-hexa")
# motor stop (s from the first record) of the SITL logs, SOURCES.md
SITL_ONSET = {"quad-x_m2": 18.2, "quad-x_m4": 18.1, "quad-plus_m1": 18.1, "quad-plus_m3": 17.0,
              "hexa-x_m2": 18.1, "hexa-x_m3": 17.0, "hexa-plus_m1": 18.1, "hexa-plus_m3": 17.0}
HEALTHY_REAL = ["ardupilot_cuav/hover_good_1.BIN", "ardupilot_cuav/hover_good_2.BIN",
                "ardupilot_cuav/line_good_1.BIN", "ardupilot_cuav/line_good_2.BIN",
                "ardupilot_erle/5-12-2014_218.BIN"]


def sim_path(d: Path, kind: str, traj: str, rate: int) -> Path:
    return d / f"{kind}_{traj}_{rate}_s{1 if kind == 'fit' else 2}.tlog"


def make_sims(d: Path) -> None:
    """The simulated flights: each flown once (``python -m mdk_mav simulate``'s own steps, scenario
    nominal) and its telemetry written at every rate, so the rates differ in nothing else. A "-hexa" name
    flies the hexa."""
    from mdk_mav.sim import airframes
    from mdk_mav.sim import scenario as sc
    from mdk_mav.sim.mavwriter import Timing, scaled_noise, write_tlog

    d.mkdir(parents=True, exist_ok=True)
    for kind, trajs in (("fit", FIT), ("test", TEST)):
        seed = 1 if kind == "fit" else 2
        for traj in trajs:
            todo = [r for r in RATES if not sim_path(d, kind, traj, r).exists()]
            if not todo:
                continue
            print(f"simulating {kind} {traj} (seed {seed}) at {todo} Hz", flush=True)
            name, _, fr = traj.partition("-")
            frame = airframes.get(fr or "quad")
            req = sc.SimRequest("nominal", 60.0, seed, sim_path(d, kind, traj, todo[0]), trajectory=name,
                                frame=fr or "quad")
            plan = sc.build_plan(req.duration, req.seed, req.trajectory, req.speed_scale)
            dist, _ = sc.draw_disturbances(req, plan)
            rec = sc.fly(plan, dist, seed=seed, physics_hz=req.physics_hz, frame=frame)
            trng = np.random.default_rng([seed, 5])
            timing = Timing(epoch0=sc.EPOCH_BASE + (seed % 1000) * 3600.0,
                            boot_offset_s=float(trng.uniform(15.0, 45.0)))
            for r in todo:
                hz = {k: float(r) for k in ("ATTITUDE", "LOCAL_POSITION_NED", "SERVO_OUTPUT_RAW")}
                write_tlog(rec, sim_path(d, kind, traj, r), seed=seed, timing=timing, noise=scaled_noise(1.0),
                           frame=frame, stream_hz=hz)


def airborne(path: Path, t_max: float | None = None):
    """[(X, E)] nominal airborne spans of a log (cut at ``t_max`` s after the first sample), its rate, N."""
    from mdk_mav.config import Config
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.training.data import airborne_spans

    cfg = Config()
    s = assemble_log(path, cfg.state)
    t0 = s.segments[0].t[0] if s.segments else 0.0
    out = []
    for i, a, b in airborne_spans(s, cfg)[0]:
        seg = s.segments[i]
        t, X = seg.t[a:b], seg.X[a:b]
        E = seg.E[a:b] if seg.E is not None else np.full((len(X), 12), np.nan)
        keep = np.ones(len(t), bool) if t_max is None else (t - t0) < t_max
        if keep.sum() > 8:
            out.append((X[keep], E[keep]))
    n = s.segments[0].X.shape[1] - 6 if s.segments else 4
    return out, float(s.rate_hz), n, s


def models(n: int, rate: float, params: dict | None = None) -> dict:
    from mdk_mav.model.baselines import ConstVel, Persistence
    from mdk_mav.model.generic import Generic

    g = Generic(n_motors=n, rate_hz=rate, params=params)
    return {"generic": g, "generic (no extras)": g, "persistence": Persistence(n_motors=n),
            "constant velocity": ConstVel(n_motors=n)}


def score(spans, rate: float, n: int, params: dict | None = None, names=None) -> dict:
    """{model: {"one": pose z RMSE, "h": at 0.5 s, "pos_m", "att_deg" (one step), "n"}} on common rows."""
    ms = models(n, rate, params)
    ref = ms["generic"]
    H = max(1, round(0.5 * rate))
    out = {}
    for name, m in ms.items():
        if names and name not in names:
            continue
        e1, eh, pos, att = [], [], [], []
        for X, E in spans:
            Ei = None if name != "generic" else E
            if len(X) <= 3:
                continue
            rows = np.hstack([X, Ei]) if Ei is not None else X  # rows: the state and its extras
            Y = m.predict(rows)[2:]
            e1.append(ref.normalize(X[2:]) - ref.normalize(Y))
            d = X[2:] - Y
            pos.append(d[:, n : n + 3])
            a = d[:, n + 3 :]
            a[:, 2] = (a[:, 2] + np.pi) % (2 * np.pi) - np.pi
            att.append(np.degrees(a))
            if len(X) > 2 + H:
                starts = np.arange(1, len(X) - H)
                R = m.rollout(rows, starts, H)
                eh.append(ref.normalize(X[starts + H]) - ref.normalize(R[:, -1]))
        if not e1:
            continue
        pose = slice(n, n + 6)
        r = lambda parts, sl=pose: float(np.sqrt(np.mean(np.concatenate(parts)[:, sl] ** 2)))  # noqa: E731
        out[name] = {"one": r(e1), "h": r(eh) if eh else float("nan"),
                     "pos_m": float(np.sqrt(np.mean(np.concatenate(pos) ** 2))),
                     "att_deg": float(np.sqrt(np.mean(np.concatenate(att) ** 2))), "n": sum(map(len, e1))}
    return out


def load_sets(sims: Path) -> dict:
    """name -> [(spans, rate, n, label)] for the fit sims per rate, test sims per rate, real logs."""
    sets: dict[str, list] = {}
    for kind, trajs in (("fit", FIT), ("test", TEST)):
        for rate in RATES:
            by_n: dict[int, list] = {}
            for traj in trajs:
                sp, r, n, _ = airborne(sim_path(sims, kind, traj, rate))
                by_n.setdefault(n, []).extend(sp)
            sets[f"sim {kind} {rate} Hz"] = [(sp, float(rate), n) for n, sp in sorted(by_n.items())]
    for folder in ("ardupilot_cuav", "ardupilot_erle", "ardupilot_sitl", "px4"):
        d = SHARED / "logs" / folder
        if not d.is_dir():
            continue
        groups: dict[tuple, list] = {}
        for p in sorted(d.iterdir()):
            if p.suffix.lower() not in (".bin", ".ulg"):
                continue
            t_max = SITL_ONSET[p.stem] - 1.0 if folder == "ardupilot_sitl" else None
            try:
                sp, r, n, _ = airborne(p, t_max)
            except Exception as e:  # noqa: BLE001 -- a log the product refuses is reported, not fatal
                print(f"  {p.name}: {e}", flush=True)
                continue
            if sp:
                groups.setdefault((round(r), n), []).extend(sp)
        sets[f"real {folder}"] = [(sp, float(r), n) for (r, n), sp in groups.items()]
    return sets


def _objective(groups, p) -> float:
    v = [score(sp, r, n, p, ["generic"])["generic"] for sp, r, n in groups]
    return float(np.mean([x["one"] + x["h"] for x in v]))


GRID = {"tau_pos": (0.5, 1.0, 2.0, 4.0, 8.0, 1e3), "tau_att": (0.05, 0.1, 0.2, 0.3, 0.5, 1.0, 1e3),
        "w_vel": (0.0, 0.25, 0.5, 0.75, 1.0), "w_rate": (0.0, 0.25, 0.5, 0.75, 1.0),
        "omega": (4.0, 6.0, 8.0, 12.0, 16.0, 24.0), "zeta": (0.5, 0.7, 0.9, 1.2), "yaw_des": (0.0, 1.0)}


def fit(sets: dict) -> dict:
    """Coordinate descent over GRID: the kinematic constants on the FIT sims (all rates at once), the
    setpoint loop on the SITL logs before the fault (the simulator writes no setpoint)."""
    from mdk_mav.model.generic import PARAMS

    best = dict(PARAMS)
    sims = [sets[f"sim fit {r} Hz"][0] for r in RATES]
    sitl = sets.get("real ardupilot_sitl") or []
    for _ in range(2):
        for key in ("tau_pos", "tau_att"):
            best[key] = min(GRID[key], key=lambda v, k=key: _objective(sims, {**best, k: v}))
        # how much to trust an instantaneous rate / velocity sample, and the setpoint loop: on logs the
        # autopilot wrote (the simulator's telemetry is cleaner than any autopilot's log at 10 Hz)
        for key in ("w_vel", "w_rate", "omega", "zeta", "yaw_des") if sitl else ():
            best[key] = min(GRID[key], key=lambda v, k=key: _objective(sitl, {**best, k: v}))
    print(f"fitted: {best}; objective sims {_objective(sims, best):.4f}"
          + (f", SITL {_objective(sitl, best):.4f}" if sitl else ""))
    print(f"PARAMS = {best}")
    return best


def levels(sets: dict, params: dict | None = None) -> dict:
    """data/generic_levels.json: per rate the one-step levels and the H-step ones on the FIT sims."""
    from mdk_mav.credibility.scales import horizon_error_level
    from mdk_mav.model.generic import Generic

    table = {}
    for rate in RATES:
        spans, r, n = sets[f"sim fit {rate} Hz"][0]
        g = Generic(n_motors=n, rate_hz=r, params=params)
        lv = g.error_level([np.hstack([X, E]) for X, E in spans])
        one = {k: {s: round(v, 5) for s, v in lv[k].items()} for k in ("pose", "all", "dy_pose", "dy_all")}
        hs = {}
        for H in (5, 10, 15, 20, 30):
            h = horizon_error_level(g, [np.hstack([X, E]) for X, E in spans], H)
            hs[str(H)] = {k: {s: round(v, 5) for s, v in h[k].items()} for k in ("pose", "all", "position")}
        table[float(rate)] = {"one": one, "h": hs}
    import json

    from mdk_mav.model import generic

    generic.LEVELS_FILE.write_text(json.dumps({
        "made_by": f"bench/generic.py --levels, {time.strftime('%Y-%m-%d')} (the FIT sims: {', '.join(FIT)}, "
                   f"seed 1, at {'/'.join(map(str, RATES))} Hz; constants {params or generic.PARAMS})",
        "units": "state z-score (Generic.normalize, SCALES), Euclidean norm",
        "levels": {str(k): v for k, v in table.items()}}, indent=1) + "\n")
    generic.levels_table.cache_clear()
    print(f"wrote {generic.LEVELS_FILE}")
    return table


from mdk_mav.offline.warmup import WARMUP_S, warmup  # noqa: E402  (moved to the product: replay uses it)


def credibility(sims: Path) -> list[tuple[str, float, int, float]]:
    """(flight, rate, scored airborne samples after the warm-up, share with C >= 0.9, WARNING texts) for the
    healthy flights; the generic twin's levels from each flight's first WARMUP_S airborne seconds."""
    from mdk_mav.config import Config
    from mdk_mav.model.generic import Generic
    from mdk_mav.offline.runner import replay_config
    from mdk_mav.twin.batch import run_twin

    cfg = replay_config(Config(), no_evolve=True)
    paths = [SHARED / "logs" / p for p in HEALTHY_REAL if (SHARED / "logs" / p).exists()]
    paths += [sim_path(sims, "test", tr, r) for tr in TEST for r in RATES]
    out = []
    for p in paths:
        _, rate, n, s = airborne(p)
        g = Generic(n_motors=n, rate_hz=rate).at_rate(rate, (cfg.credibility.horizon,))
        warm, end = warmup(s, cfg)
        g.levels_from(warm, (cfg.credibility.horizon,))
        run = run_twin(g, cfg, s)
        C = np.asarray(run.C, dtype=float)
        scored = np.isfinite(C) & ~np.asarray(run.ground, dtype=bool) & (np.asarray(run.t) > (end or -1e18))
        share = float(np.mean(C[scored] >= 0.9)) if scored.any() else float("nan")
        warn = sum(1 for _, sev, _ in run.statustexts() if sev <= 4)
        out.append((p.name, rate, int(scored.sum()), share, warn))
        print(f"  C: {p.name} {rate:.0f} Hz: {share:.1%} of {int(scored.sum())} scored samples >= 0.9, "
              f"{warn} WARNING-or-worse texts", flush=True)
    return out


def table(sets: dict) -> list[str]:
    lines = ["| data | rate | n | model | one-step pose z | 0.5 s pose z | one-step pos m | "
             "one-step att deg |",
             "|---|---|---|---|---|---|---|---|"]
    for name, groups in sets.items():
        if name.startswith("sim fit"):
            continue
        for sp, r, n in groups:
            res = score(sp, r, n)
            for m, v in res.items():
                lines.append(f"| {name} ({n} motors) | {r:.0f} Hz | {v['n']} | {m} | {v['one']:.4f} | "
                             f"{v['h']:.4f} | {v['pos_m']:.3f} | {v['att_deg']:.2f} |")
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sims", default="/tmp/mdk-generic-sims", help="simulated flights (made when missing)")
    ap.add_argument("--fit", action="store_true", help="grid-search the constants and print them")
    ap.add_argument("--levels", action="store_true", help="write mdk_mav/data/generic_levels.json")
    ap.add_argument("--no-credibility", action="store_true", help="skip the Twin runs on healthy flights")
    ap.add_argument("--out", help="append the tables to this file (e.g. docs/RESULTS.md)")
    a = ap.parse_args(argv)
    import torch

    from mdk_mav import process

    process.configure()
    torch.set_num_threads(1)
    t0 = time.time()
    sims = Path(a.sims)
    make_sims(sims)
    sets = load_sets(sims)
    params = fit(sets) if a.fit else None
    if a.levels:
        levels(sets, params)
    head = (f"bench/generic.py, {time.strftime('%Y-%m-%d %H:%M')}, {platform.node()} "
            f"({os.cpu_count()} cores, load {os.getloadavg()[0]:.1f})")
    lines = [head, "", *table(sets)]
    if not a.no_credibility:
        cred = credibility(sims)
        lines += ["", f"Levels from each flight's first {WARMUP_S:.0f} s airborne; C judged after them.",
                  "", "| healthy flight | rate | scored airborne samples after the warm-up | C >= 0.9 | "
                  "WARNING texts (whole flight) |",
                  "|---|---|---|---|---|"]
        lines += [f"| {f} | {r:.0f} Hz | {k} | {s:.1%} | {w} |" for f, r, k, s, w in cred]
    lines.append(f"\n(wall {time.time() - t0:.0f} s)")
    print("\n".join(lines))
    if a.out:
        with open(a.out, "a") as fh:
            fh.write("\n" + "\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
