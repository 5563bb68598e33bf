"""A twin of the vehicle, not of its flights (issue 21): train on some flights, score on flights unlike them,
every model next to persistence and constant velocity on the same rows, seeds, credibility included.

    nice -n 10 python3 bench/vehicle.py sim  --train lissajous_a --val lissajous_b [--test a,b,..]
    nice -n 10 python3 bench/vehicle.py erle [--splits A,B,C]
    nice -n 10 python3 bench/vehicle.py cuav
      [--recipe NAME] [--set section.key=value ...] [--kinds mdk,dmdc,koopman] [--seeds 3] [--first N]
      [--cred-set section.key=value ...] [--no-cred] [--json OUT] [--tag TEXT]

Data: sim = bench/flights.py VEHICLE (one manoeuvre per flight, 150 s, streams 40/20/25 Hz plus the control
loop's ATTITUDE_TARGET / NAV_CONTROLLER_OUTPUT; the product simulator), erle = the twelve Erle logs in
bench/realflight.py's three splits (validation: two training flights drawn with the seed), cuav = the four
healthy CUAV flights, leave one out (validation: one of the other three, drawn with the seed), plus the two
damaged flights for a model of three. Every log goes through the product's assembly and training cut; the
control loop's signals come from bench/extras_io.py (research reader). Models: ``twin.train.build`` +
``train_segments`` (the product's training) + ``offline.calibration.after_training`` on the validation
flights (what ``mdk-mav train`` does); cached under /tmp/veh/models by data, config, seed and source.

Scores per test flight: pose RMSE (z-scores of the training data, one reference for every model) one step
and at 0.5 s, and the ratio to the better of persistence / constant velocity on the same rows; the frozen
twin's C (default credibility + --cred-set): share of scored samples with C >= gamma, and, on samples where
the twin's window error exceeds its kinematic prior's ("worse than its prior", twin/prior.py), the share
with C < gamma; on a fault flight (sidecar), C before / after the onset, the first C < gamma after it, and
the evolving twin's triggers and accepted evolutions after it.
"""

from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import pickle
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.append(str(ROOT / "bench"))

import extras_io as xio  # noqa: E402
import flights as fl  # noqa: E402

CACHE = Path(os.environ.get("VEH_CACHE", "/tmp/veh"))
SHARED = Path("/work/shared/logs")
ERLE_SPLITS = {
    "A": ("15-12-2014_16.BIN", "6-11-2014_Loiter_RTL.bin", "10-11-2014_105.BIN"),
    "B": ("5-12-2014_218.BIN", "6-11-2014_GPS_issues2.BIN", "22-12-2014_37.BIN"),
    "C": ("10-11-2014_104.BIN", "6-3-2014_7.BIN", "6-11-2014_GPS_issues1.BIN", "6-3-2014_6.BIN"),
}
CUAV_GOOD = ("hover_good_1.BIN", "hover_good_2.BIN", "line_good_1.BIN", "line_good_2.BIN")
CUAV_BAD = ("hover_cut20mm_1.BIN", "line_cut20mm_1.BIN")
LOSS = ["train.motor_loss_weight=0.1", "train.rollout_steps=5", "model.dropout=0.0", "train.huber_delta=1.0"]
W = ["model.formulation=damped", *LOSS, "model.rollout=window", "train.loss_weights=[0.1,0.1,0.8]",
     "train.weight_decay=0.01"]
RECIPES = {
    "default": [],
    "damped": ["model.formulation=damped"],
    "kinematic": ["model.formulation=kinematic"],
    "W": W,  # bench/realflight.py recipe W without its 10 Hz delays (set model.taus for them)
}
SRC = ("model/forecaster.py", "model/mdk.py", "model/baselines.py", "model/features.py", "training/fit.py",
       "training/pipeline.py", "config.py", "settings/model.py", "settings/train.py", "layout.py")
ROLLOUT_S = 0.5


def say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def config(sets: list[str]):
    import yaml

    from mdk_mav.config import Config

    by: dict[str, dict] = {}
    for item in sets:
        key, _, value = item.partition("=")
        section, _, name = key.partition(".")
        by.setdefault(section, {})[name] = yaml.safe_load(value)
    cfg = Config()
    for section, values in by.items():
        cfg = cfg.replace(section, **values)
    return cfg.replace("train", threads=1)


# ------------------------------------------------------------------------------------------------ data
def flight(path: Path, cfg, rate: float | None) -> dict:
    """{"full": [(t, X+E)], "parts": [(t, X+E)], "rate": Hz, "fault": sidecar fault or None}, cached."""
    key = hashlib.sha256(f"{path}{path.stat().st_size}{rate}{cfg.state}{cfg.credibility}".encode()
                         + (ROOT / "bench/extras_io.py").read_bytes()).hexdigest()[:16]
    f = CACHE / "data" / f"{path.stem}-{key}.pkl"
    if f.exists():
        return pickle.loads(f.read_bytes())
    full, parts, r = xio.airborne_with_extras(path, cfg, rate)
    side = path.with_suffix(".json")
    fault = json.loads(side.read_text()).get("fault") if side.exists() else None
    out = {"full": full, "parts": parts, "rate": r, "fault": fault, "name": path.name}
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_bytes(pickle.dumps(out))
    return out


def folds(args, cfg) -> list[dict]:
    """[{"name", "train": [flight], "val": [flight], "test": [flight]}] for the data set."""
    if args.data == "sim":
        fit = args.train.split(",") + args.val.split(",")
        names = args.test.split(",") if args.test else [n for n in fl.VEHICLE if n not in fit]
        want = {n: fl.VEHICLE[n] for n in fit + names}  # only these are simulated when missing
        paths = fl.ensure(want, fl.VEHICLE_S, CACHE / "flights", 1, say)
        tr = [flight(paths[n], cfg, None) for n in args.train.split(",")]
        rate = tr[0]["rate"]
        tr = [flight(paths[n], cfg, rate) for n in args.train.split(",")]
        va = [flight(paths[n], cfg, rate) for n in args.val.split(",")]
        te = []
        for n in names:  # slower streams run at their own rate (the replay's --force-rate)
            own = flight(paths[n], cfg, None)["rate"]
            te.append(flight(paths[n], cfg, min(rate, own)))
        return [{"name": f"{args.train} (val {args.val})", "train": tr, "val": va, "test": te}]
    if args.data == "erle":
        logs = sorted(p for p in (SHARED / "ardupilot_erle").iterdir() if p.suffix.lower() == ".bin")
        first = flight(logs[0], cfg, None)["rate"]
        fls = {p.name: flight(p, cfg, first) for p in logs}
        out = []
        for s in args.splits.split(","):
            test = ERLE_SPLITS[s]
            rest = sorted(n for n in fls if n not in test and fls[n]["parts"])
            out.append({"name": s, "test": [fls[n] for n in test], "rest": [fls[n] for n in rest]})
        return out
    logs = {n: flight(SHARED / "ardupilot_cuav" / n, cfg, None) for n in CUAV_GOOD + CUAV_BAD}
    rate = logs[CUAV_GOOD[0]]["rate"]
    logs = {n: flight(SHARED / "ardupilot_cuav" / n, cfg, rate) for n in logs}
    out = [{"name": f"-{n}", "test": [logs[n]], "rest": [logs[m] for m in CUAV_GOOD if m != n]}
           for n in CUAV_GOOD]
    out.append({"name": "damaged", "test": [logs[n] for n in CUAV_BAD],
                "rest": [logs[m] for m in CUAV_GOOD]})
    return out


def split_rest(fold: dict, seed: int, n_val: int) -> tuple[list, list]:
    from mdk_mav.training.data import pick_val_flights

    rest = fold["rest"]
    held = pick_val_flights([f["name"] for f in rest], n_val / len(rest), seed)
    return [f for i, f in enumerate(rest) if i not in held], [f for i, f in enumerate(rest) if i in held]


# --------------------------------------------------------------------------------------------- training
def _source_hash() -> str:
    h = hashlib.sha256()
    for s in SRC:
        h.update((ROOT / "mdk_mav" / s).read_bytes())
    return h.hexdigest()[:12]


_SOURCE = _source_hash()  # at start: the code this process imported (files edited later do not count)


def source_hash() -> str:
    return _SOURCE


def trained(kind: str, cfg, sets: list[str], train: list, val: list, seed: int, rate: float):
    """A model trained (and calibrated on ``val``) through the product's code, cached."""
    import torch
    from mdk_mav.offline.calibration import after_training

    from mdk_mav.model import checkpoint
    from mdk_mav.training import pipeline as tr

    key = hashlib.sha256(repr((kind, sorted(sets), [f["name"] for f in train], [f["name"] for f in val],
                               seed, rate, source_hash())).encode()).hexdigest()[:20]
    f = CACHE / "models" / f"{kind}-{key}.pt"
    if f.exists():
        return checkpoint.load(f), json.loads(f.with_suffix(".json").read_text())
    torch.set_num_threads(1)
    c = cfg.replace("train", seed=seed)
    tr.seed_everything(seed, 1)
    model = tr.build(c, kind, 4)
    t0 = time.perf_counter()
    rep = tr.train_segments(model, [X for fl_ in train for _, X in fl_["parts"]],
                            [X for fl_ in val for _, X in fl_["parts"]], c, rate, progress=False)
    info = {"seconds": time.perf_counter() - t0, "epochs_run": rep.get("epochs_run"),
            "gate": (model.meta["metrics"].get("gate") or {}).get("gate")}
    cal = after_training(model, c, [fl_["full"] for fl_ in val], [fl_["name"] for fl_ in val], [])
    info["calibration_factor"] = None if cal is None else cal["factor"]
    f.parent.mkdir(parents=True, exist_ok=True)
    checkpoint.save(model, f)
    f.with_suffix(".json").write_text(json.dumps(info))
    return model, info


# ---------------------------------------------------------------------------------------------- scoring
def errors(model, parts: list, first: int, horizon: int, ref) -> dict:
    """Pose residuals on the common rows (bench/realflight.py's errors, rows carrying extras)."""
    from mdk_mav.model import features as ft

    e1, eh = [], []
    d = ref.dim
    for _, X in parts:
        if len(X) <= first + horizon:
            continue
        Y = model.predict(X)[first:]
        starts = np.arange(first - 1, len(X) - horizon)
        R = model.rollout(X, starts, horizon)[:, -1]
        for Xt, Yp, z in ((X[first:, :d], Y, e1), (X[starts + horizon, :d], R, eh)):
            r = Xt - Yp
            r[:, -1] = ft.wrap_angle(r[:, -1])
            z.append(r[:, -6:] / ref.state_std.numpy()[-6:])
    if not e1:
        return {"n": 0}
    Z1, Zh = np.concatenate(e1), np.concatenate(eh)
    return {"n": len(Z1), "z1": float(np.sqrt(np.mean(Z1**2))), "zh": float(np.sqrt(np.mean(Zh**2)))}


def rolling(v: np.ndarray, n: int) -> np.ndarray:
    """Trailing mean over n samples ignoring NaN (NaN where none)."""
    ok = np.isfinite(v)
    c = np.concatenate([[0.0], np.cumsum(np.where(ok, v, 0.0))])
    k = np.concatenate([[0], np.cumsum(ok)])
    i = np.arange(1, len(v) + 1)
    lo = np.maximum(0, i - n)
    cnt = k[i] - k[lo]
    return np.where(cnt > 0, (c[i] - c[lo]) / np.maximum(cnt, 1), np.nan)


def credibility(model, cfg, fl_: dict, evolve: bool) -> dict:
    """The frozen twin's C on the whole flight (and the evolving twin's events on a fault flight)."""
    from mdk_mav.offline.runner import run_twin
    from mdk_mav.twin.prior import Prior

    gamma = cfg.evolution.gamma
    run = run_twin(model, cfg.replace("evolution", enabled=False), fl_["full"])
    scored = np.array([e is None for e in run.excluded], dtype=bool) & np.isfinite(run.C)
    Xf = model.check_states(np.concatenate([x for _, x in fl_["full"]]))  # rows with the model's extras
    X = Xf[:, : model.dim]
    p = Prior.of(model)
    Yp = np.full_like(X, np.nan)
    Yp[2:] = [p.next(Xf[k - 2], Xf[k - 1])[: model.dim] for k in range(2, len(X))]
    Yp[run.new_segment | np.roll(run.new_segment, 1)] = np.nan
    inv = 1.0 / model.state_std.numpy()
    pose = slice(model.n_motors, model.dim)

    def norm(Y):
        r = (X - Y)[:, pose]
        r[:, -1] = np.arctan2(np.sin(r[:, -1]), np.cos(r[:, -1]))
        return np.where(scored, np.linalg.norm(r * inv[pose], axis=1), np.nan)

    win = int(cfg.credibility.window)
    e_t, e_p = rolling(norm(run.y_hat), win), rolling(norm(Yp), win)
    worse = scored & (e_t > e_p)
    H = int(cfg.credibility.horizon)
    worse_h = np.zeros_like(worse)
    rho_h = np.full(len(X), np.nan)
    if run.y_hat_h is not None and H > 1:  # the same over the H-step predictions (horizon_window)
        Yph = np.full_like(X, np.nan)
        seg_id = np.cumsum(run.new_segment)
        for k in range(H + 1, len(X)):
            s0 = k - H  # the rollout start: rows s0 - 1, s0, both in the sample's segment
            if seg_id[s0 - 1] == seg_id[k]:
                Yph[k] = p.rollout(Xf[s0 - 1], Xf[s0], H)
        hw = int(cfg.credibility.horizon_window) or win
        eth, eph = rolling(norm(run.y_hat_h), hw), rolling(norm(Yph), hw)
        rho_h = eth / eph
        worse_h = scored & (eth > eph)
    out = {"n_c": int(scored.sum()), "c_ok": float(np.mean(run.C[scored] >= gamma)) if scored.any() else None,
           "worse": float(worse.mean() / max(scored.mean(), 1e-12)) if scored.any() else None,
           "c_low_when_worse": float(np.mean(run.C[worse] < gamma)) if worse.any() else None,
           "rho_median": float(np.nanmedian(e_t[scored] / e_p[scored])) if scored.any() else None,
           "worse_h": float(worse_h.mean() / max(scored.mean(), 1e-12)) if scored.any() else None,
           "c_low_when_worse_h": float(np.mean(run.C[worse_h] < gamma)) if worse_h.any() else None,
           "rho_h_median": float(np.nanmedian(rho_h[scored])) if np.isfinite(rho_h[scored]).any() else None,
           "rho_h_p90": (float(np.nanpercentile(rho_h[scored], 90)) if np.isfinite(rho_h[scored]).any()
                         else None)}
    f = fl_.get("fault")
    if f:
        onset = float(f["onset_tlog"])
        pre, post = scored & (run.t < onset), scored & (run.t >= onset)
        if np.isfinite(rho_h[post]).any():
            out["rho_h_post_median"] = float(np.nanmedian(rho_h[post]))
        out.update(c_pre=float(np.mean(run.C[pre])), c_post=float(np.mean(run.C[post])),
                   below_post=float(np.mean(run.C[post] < gamma)),
                   c_ok_pre=float(np.mean(run.C[pre] >= gamma)))
        low = np.flatnonzero(post & (run.C < gamma))
        out["detect_s"] = float(run.t[low[0]] - onset) if len(low) else None
        if run.alarm is not None:
            al = np.flatnonzero((run.t >= onset) & (run.alarm == 1))
            out["alarm_s"] = float(run.t[al[0]] - onset) if len(al) else None
            out["alarms_pre"] = int(np.sum(np.diff((run.alarm[run.t < onset] == 1).astype(int)) == 1))
        if evolve:
            ev = run_twin(model, cfg, fl_["full"])
            trig = ev.t[ev.triggered]
            out.update(triggers_post=int(np.sum(trig >= onset)), triggers_pre=int(np.sum(trig < onset)),
                       accepted_post=int(sum(1 for tt in ev.event_times("accepted") if tt >= onset)),
                       first_trigger_s=(float(trig[trig >= onset][0] - onset) if np.any(trig >= onset)
                                        else None))
            okk = np.array([e is None for e in ev.excluded], dtype=bool) & np.isfinite(ev.C)
            out["c_post_evolving"] = float(np.mean(ev.C[okk & (ev.t >= onset)]))
    return out


def score_fold(model, cfg, test: list, first: int, horizon: int, ref, cred: bool, evolve: bool) -> dict:
    from mdk_mav.training.pipeline import baselines_like

    out = {}
    bases = baselines_like(model, [X for fl_ in test for _, X in fl_["parts"]])
    prior = None
    if model.relative:  # the model's own prior: the network's residual gated off (twin/prior.py)
        prior = copy.deepcopy(model)
        prior.gate.zero_()
    for fl_ in test:
        r = {"model": errors(model, fl_["parts"], first, horizon, ref)}
        if prior is not None:
            r["prior"] = errors(prior, fl_["parts"], first, horizon, ref)
        for name, b in bases.items():
            r[name] = errors(b, fl_["parts"], first, horizon, ref)
        if cred:
            r["cred"] = credibility(model, cfg, fl_, evolve)
        out[fl_["name"]] = r
    return out


# ---------------------------------------------------------------------------------------------- report
def ms(v) -> str:
    a = np.asarray([x for x in v if x is not None and math.isfinite(x)], float)
    if not len(a):
        return "-"
    return f"{a.mean():.3f} ± {a.std():.3f}" if len(a) > 1 else f"{a.mean():.3f}"


def report(res: list[dict]) -> list[str]:
    """Per (kind, test flight): ratios one step / 0.5 s to the better baseline (mean ± std over seeds and
    folds), and the credibility columns."""
    rows = ["| model | test flight | runs | 1-step / best base | 0.5 s / best base | "
            "1-step / 0.5 s vs own prior | C ≥ γ | worse than prior 1-step / H-step | "
            "C < γ when worse 1-step / H-step | rho_H median / p90 | "
            "C pre / post onset | below γ post | detect s | triggers / accepted post |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    keys = sorted({(r["kind"], fl_) for r in res for fl_ in r["scores"]}, key=lambda k: (k[0], k[1]))
    for kind, name in keys:
        rs = [r["scores"][name] for r in res if r["kind"] == kind and name in r["scores"]]
        rs = [r for r in rs if r["model"].get("n")]
        if not rs:
            continue
        r1 = [r["model"]["z1"] / min(r["persistence"]["z1"], r["constvel"]["z1"]) for r in rs]
        rh = [r["model"]["zh"] / min(r["persistence"]["zh"], r["constvel"]["zh"]) for r in rs]
        cr = [r.get("cred") or {} for r in rs]
        vp = (f"{ms([r['model']['z1'] / r['prior']['z1'] for r in rs])} / "
              f"{ms([r['model']['zh'] / r['prior']['zh'] for r in rs])}"
              if all("prior" in r for r in rs) else "-")

        def col(k, cr=cr):
            return ms([c.get(k) for c in cr])

        pp = f"{col('c_pre')} / {col('c_post')}" if any("c_pre" in c for c in cr) else "-"
        tr = (f"{col('triggers_post')} / {col('accepted_post')}" if any("triggers_post" in c for c in cr)
              else "-")
        rows.append(f"| {kind} | {name} | {len(rs)} | {ms(r1)} | {ms(rh)} | {vp} | {col('c_ok')} | "
                    f"{col('worse')} / {col('worse_h')} | "
                    f"{col('c_low_when_worse')} / {col('c_low_when_worse_h')} | "
                    f"{col('rho_h_median')} / {col('rho_h_p90')} | {pp} | {col('below_post')} | "
                    f"{col('detect_s')} | {tr} |")
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data", choices=("sim", "erle", "cuav"))
    ap.add_argument("--train", default="lissajous_a")
    ap.add_argument("--val", default="lissajous_b")
    ap.add_argument("--test", default="")
    ap.add_argument("--splits", default="A,B,C")
    ap.add_argument("--recipe", choices=tuple(RECIPES), default="default")
    ap.add_argument("--set", dest="sets", action="append", default=[])
    ap.add_argument("--cred-set", dest="cred", action="append", default=[],
                    help="credibility/evolution overrides for the twin runs only (not part of training)")
    ap.add_argument("--kinds", default="mdk")
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--no-cred", action="store_true")
    ap.add_argument("--evolve", action="store_true", help="also run the evolving twin on fault flights")
    ap.add_argument("--json", type=Path)
    ap.add_argument("--tag", default="")
    args = ap.parse_args(argv)
    import torch

    from mdk_mav import process
    from mdk_mav.model.baselines import Persistence
    from mdk_mav.training import pipeline as tr

    process.configure("warning")
    torch.set_num_threads(1)
    fl.nice10()
    t0 = time.perf_counter()
    sets = RECIPES[args.recipe] + args.sets
    cfg = config(sets)
    ccfg = config(sets + args.cred)
    kinds = args.kinds.split(",")
    first = max([tr.build(cfg, k, 4).history for k in kinds] + [2, args.first])
    res = []
    for fold in folds(args, cfg):
        for kind in kinds:
            for seed in range(1 if kind == "dmdc" else args.seeds):
                if "rest" in fold:
                    train, val = split_rest(fold, seed, 2 if args.data == "erle" else 1)
                else:
                    train, val = fold["train"], fold["val"]
                rate = train[0]["rate"]
                model, info = trained(kind, cfg, sets, train, val, seed, rate)
                ref = Persistence(n_motors=4)
                ref.fit_normalization([X[:, :10] for f_ in train for _, X in f_["parts"]])
                horizon = tr.ft.horizon_samples(ROLLOUT_S, rate)
                sc = score_fold(model, ccfg, fold["test"], first, horizon, ref, not args.no_cred, args.evolve)
                res.append({"kind": kind, "fold": fold["name"], "seed": seed, "info": info, "scores": sc})
                brief = ", ".join(f"{n}: {v['model'].get('z1', float('nan')):.3f}/"
                                  f"{min(v['persistence'].get('z1', 9), v['constvel'].get('z1', 9)):.3f}"
                                  for n, v in sc.items())
                say(f"  {kind} {fold['name']} seed {seed} ({info['seconds']:.0f} s train, "
                    f"{info['epochs_run']} ep): {brief}")
    head = (f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, load {os.getloadavg()[0]:.1f}, "
            f"{(time.perf_counter() - t0) / 60:.1f} min: `bench/vehicle.py {' '.join(argv or sys.argv[1:])}`")
    lines = [head, "", *report(res)]
    print("\n".join(lines))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"head": head, "tag": args.tag, "sets": sets, "cred": args.cred,
                                         "results": res}, default=float, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
