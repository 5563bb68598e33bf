"""Table 3 on a real vehicle: every model kind on held-out Erle flights (leave-some-flights-out).

    nice -n 10 python3 bench/realflight.py [--logs DIR] [--recipe W|W7|D|R|default] [--seeds N]
                                           [--other-seeds N] [--kinds mdk,gru,..] [--splits A,B,C]
                                           [--set section.key=value ...] [--jobs J] [--quick] [--cached-only]
                                           [--motor-mix x|plus] [--out FILE]

Data: the twelve ArduCopter DataFlash logs of /work/shared/logs/ardupilot_erle (SOURCES.md there), each
assembled by the product (``state.logs.assemble_log``, every log on the first log's grid: 10 Hz) and cut
to its nominal airborne stretches (``training.data.airborne_parts``: what ``mdk-mav train`` trains on and
what replay scores).

Protocol, by flight, never by time:
  * three splits (SPLITS), each holding out 3-4 whole flights for the test; together they hold out every
    flight that has airborne samples once. The two flights without any (no GPS: the EKF altitude never
    leaves the take-off height band) are always on the training side, where they add nothing.
  * per split and seed: validation (early stopping, and anything else fitted after training) = 2 of the
    split's training flights, drawn with the seed (``training.data.pick_val_flights``); the rest train.
    Test flights are never seen by training or model selection.
  * training: ``training.pipeline.build`` + ``.train_segments`` (the product's code path and config;
    ``--recipe`` picks a set of overrides (RECIPES), ``--set`` adds keys, e.g. ``--set train.epochs=30``).
  * scoring: on the SAME test samples for every model and baseline: in each airborne test segment the
    rows from the longest history among all kinds on (MDK: 61 samples = 6 s at 10 Hz), one-step
    predictions and 0.5 s rollouts (5 steps, the recorded motors as input; MDK/Koopman: latent rollout, or
    window feedback with ``model.rollout=window``, recipe W)
    scored at their last step. Units: pose RMSE in the z-scores of the split's training data (one
    reference for every kind), position RMSE in m (x y z) and attitude RMSE in deg (roll pitch yaw, yaw
    wrapped).
  * each (split, seed) gives one number per model; the table gives mean +- std over all of them, and the
    ratio of the mean to the better of persistence / constant velocity (targets: one step <= 0.85,
    0.5 s <= 0.7).

Trained models and scores are cached in --cache (default /tmp/mdk-realflight), keyed by kind, split,
seed, config and the model sources, so a rerun only trains what changed. ``--out FILE`` writes the table
between two marker lines of FILE (docs/RESULTS.md keeps the rest of its text), or appends it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import pickle
import platform
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

KINDS = ("mdk", "koopman", "lstm", "gru", "bilstm", "bigru", "dmdc")
BASES = ("persistence", "constvel")
FIXED = ("dmdc",)  # closed form: one seed is enough
LABEL = {"mdk": "MDK", "koopman": "Koopman (1 layer)", "lstm": "LSTM", "gru": "GRU", "bilstm": "Bi-LSTM",
         "bigru": "Bi-GRU", "dmdc": "DMDc", "persistence": "persistence", "constvel": "const. velocity"}
SPLITS = {
    "A": ("15-12-2014_16.BIN", "6-11-2014_Loiter_RTL.bin", "10-11-2014_105.BIN"),
    "B": ("5-12-2014_218.BIN", "6-11-2014_GPS_issues2.BIN", "22-12-2014_37.BIN"),
    "C": ("10-11-2014_104.BIN", "6-3-2014_7.BIN", "6-11-2014_GPS_issues1.BIN", "6-3-2014_6.BIN"),
}
# The config recipes docs/RESULTS.md reports (each --set is a config key; --set after --recipe wins).
# Epochs capped at 8 so the table fits the 2-core box; docs/MODEL.md explains each key.
LOSS = ["train.motor_loss_weight=0.1", "train.rollout_steps=5", "model.dropout=0.0", "train.huber_delta=1.0",
        "train.epochs=8"]
RECIPES = {
    "D": ["model.formulation=damped", *LOSS],  # the best MDK of 2026-12-16
    # D + the window-feedback rollout (re-embed each predicted state), L3-heavy loss weights, AdamW weight
    # decay and delays for 10 Hz (history 16 = 1.5 s): the best MDK of 2026-12-19 (docs/RESULTS.md; taus
    # [1,2,5] won over [1,2,7] on 13 / 12 of 18 paired (split, seed) runs, one step / 0.5 s)
    "W": ["model.formulation=damped", *LOSS, "model.rollout=window", "train.loss_weights=[0.1,0.1,0.8]",
          "train.weight_decay=0.01", "model.taus=[1,2,5]"],
    # W as first measured (taus [1,2,7], history 22): the 2026-12-19 tables that name it "recipe W"
    "W7": ["model.formulation=damped", *LOSS, "model.rollout=window", "train.loss_weights=[0.1,0.1,0.8]",
           "train.weight_decay=0.01", "model.taus=[1,2,7]"],
    "R": ["model.formulation=relative", *LOSS],  # the same with the residual on persistence
    "default": [],  # the product's defaults (30 epochs, patience 5)
    # the defaults of 2026-12-24 (W's keys, the extras att_target / rates / velocity, versus_prior cap) with
    # configs/real_10hz.yaml (the 10 Hz delays) and the table's epoch cap; V0 the same on the state alone
    "V": ["model.taus=[1,2,5]", "train.epochs=8"],
    "V0": ["model.taus=[1,2,5]", "train.epochs=8", "model.extras=[]"],
}
# --motor-mix (a bench experiment, not a config key): the four motor outputs replaced, before training and
# scoring, by an orthonormal mix: collective and the roll / pitch / yaw differentials of ArduCopter's quad
# X (motor 1 front right CCW, 2 back left CCW, 3 front left CW, 4 back right CW) or quad + (1 right,
# 2 left, 3 front, 4 back). Pose scores are untouched by it (the baselines never read the motors).
MIXES = {
    "x": np.array([[1, 1, 1, 1], [-1, 1, 1, -1], [1, -1, 1, -1], [1, 1, -1, -1]], dtype=float) / 2,
    "plus": np.array([[1, 1, 1, 1], [-1, 1, 0, 0], [0, 0, 1, -1], [1, 1, -1, -1]], dtype=float)
    / np.array([[2], [2**0.5], [2**0.5], [2]]),
}
ROLLOUT_S = 0.5
TARGET_1, TARGET_H = 0.85, 0.7
SOURCES = ("model/forecaster.py", "model/mdk.py", "model/baselines.py", "model/features.py",
           "training/fit.py", "training/pipeline.py", "model/kernel.py", "config.py", "state/segments.py",
           "settings/model.py", "settings/train.py", "settings/state.py")  # defaults: settings.py


def default_logs() -> Path:
    for p in (ROOT.parent / "shared", ROOT.parents[1] / "shared", Path("/work/shared")):
        if (p / "logs" / "ardupilot_erle").is_dir():
            return p / "logs" / "ardupilot_erle"
    return Path("/work/shared/logs/ardupilot_erle")


def config(sets: list[str]):
    """The default Config with ``section.key=value`` overrides (values parsed as YAML)."""
    import yaml

    from mdk_mav.config import Config

    by_section: dict[str, dict] = {}  # one replace per section: keys checked together (taus with lengths)
    for item in sets:
        key, _, value = item.partition("=")
        section, _, name = key.partition(".")
        by_section.setdefault(section, {})[name] = yaml.safe_load(value)
    cfg = Config()
    for section, values in by_section.items():
        cfg = cfg.replace(section, **values)
    return cfg


def load_flights(logs: Path, cfg, cache: Path) -> tuple[float, dict[str, list[np.ndarray]]]:
    """{flight name: [airborne segment arrays]} for every log in ``logs``, on the first log's grid: each
    the state and the 12 contract extras side by side (NaN where the log has none; a model reads its own)."""
    from mdk_mav.training import data as trdata

    paths = sorted(p for p in logs.iterdir() if p.suffix.lower() == ".bin")
    if not paths:
        raise SystemExit(f"no .BIN logs in {logs}")
    h = hashlib.sha256()
    for p in paths:
        h.update(p.name.encode())
        h.update(str(p.stat().st_size).encode())
    h.update(repr((cfg.state, cfg.credibility, cfg.train.airborne_only, cfg.train.exclude_margin_s)).encode())
    h.update((ROOT / "mdk_mav/state/segments.py").read_bytes())
    h.update(b"rows: state + extras")
    f = cache / f"flights-{h.hexdigest()[:16]}.pkl"
    if f.exists():
        return pickle.loads(f.read_bytes())
    import dataclasses

    from mdk_mav.state.logs import assemble_log

    first = assemble_log(paths[0], cfg.state)
    rest = dataclasses.replace(cfg.state, rate_hz=first.rate_hz)
    series = [first] + [assemble_log(p, rest) for p in paths[1:]]
    from mdk_mav.state.cache import rows_of

    out = (first.rate_hz, {p.name: [rows_of(s.X, s.E) for s in trdata.airborne_parts(x, cfg)[0]]
                           for p, x in zip(paths, series, strict=True)})
    tmp = f.with_suffix(".tmp")
    tmp.write_bytes(pickle.dumps(out))
    os.replace(tmp, f)
    return out


def source_hash() -> str:
    h = hashlib.sha256()
    for s in SOURCES:
        h.update((ROOT / "mdk_mav" / s).read_bytes())
    return h.hexdigest()[:12]


def job_key(kind: str, split: str, seed: int, sets: list[str], first: int, mix: str = "none") -> str:
    key = (kind, split, seed, sorted(sets), source_hash()) + ((first,) if first != 61 else ()) \
        + ((mix,) if mix != "none" else ())
    return hashlib.sha256(repr(key).encode()).hexdigest()[:20]


def errors(model, segs: list[np.ndarray], first: int, horizon: int, ref) -> dict:
    """Residuals on the common rows (see the module docstring): z-scores and physical, one step and H."""
    from mdk_mav.model import features as ft

    e1, eh, p1, ph = [], [], [], []
    for X in segs:
        if len(X) <= first + horizon:
            continue
        Y = model.predict(X)[first:]
        starts = np.arange(first - 1, len(X) - horizon)
        R = model.rollout(X, starts, horizon)[:, -1]
        for Xt, Yp, z, p in ((X[first:], Y, e1, p1), (X[starts + horizon], R, eh, ph)):
            d = Xt[:, : Yp.shape[1]] - Yp  # the state (the rows carry the extras after it)
            d[:, -1] = ft.wrap_angle(d[:, -1])
            z.append(d[:, -6:] / ref.state_std.numpy()[-6:])
            p.append(d[:, -6:])
    cat = np.concatenate
    out = {"n": int(sum(len(e) for e in e1)), "n_roll": int(sum(len(e) for e in eh))}
    for tag, z, p in (("1", e1, p1), ("h", eh, ph)):
        Z, P = cat(z), cat(p)
        out[f"z{tag}"] = float(np.sqrt(np.mean(Z**2)))
        out[f"m{tag}"] = float(np.sqrt(np.mean(P[:, :3] ** 2)))
        out[f"deg{tag}"] = float(np.degrees(np.sqrt(np.mean(P[:, 3:] ** 2))))
    return out


def run_job(job: dict) -> dict:
    """Train one (kind, split, seed) through the product's code and score it with the baselines."""
    import torch

    from mdk_mav import process
    from mdk_mav.model.baselines import Persistence
    from mdk_mav.training import data as trdata
    from mdk_mav.training import pipeline as tr

    process.configure("warning")
    torch.set_num_threads(1)
    cfg = config(job["sets"])
    cfg = cfg.replace("train", seed=job["seed"], threads=1)
    rate, flights = job["rate"], job["flights"]
    mix = MIXES.get(job.get("mix", "none"))
    if mix is not None:
        flights = {n: [np.concatenate([X[:, :4] @ mix.T, X[:, 4:]], axis=1) for X in segs]
                   for n, segs in flights.items()}
    test = [n for n in SPLITS[job["split"]]]
    usable = sorted(n for n in flights if n not in test and flights[n])
    held = trdata.pick_val_flights(usable, 2 / len(usable), job["seed"])
    val = [usable[i] for i in held]
    train = [n for n in flights if n not in test and n not in val]
    tr_segs = [X for n in train for X in flights[n]]
    va_segs = [X for n in val for X in flights[n]]
    te_segs = [X for n in test for X in flights[n]]
    tr.seed_everything(job["seed"], 1)
    t0 = time.perf_counter()
    model = tr.build(cfg, job["kind"], 4)
    report = tr.train_segments(model, tr_segs, va_segs, cfg, rate, progress=False)
    seconds = time.perf_counter() - t0
    ref = Persistence(n_motors=4)
    ref.fit_normalization(tr_segs)
    horizon = tr.ft.horizon_samples(ROLLOUT_S, rate)
    out = {"kind": job["kind"], "split": job["split"], "seed": job["seed"], "val": val, "seconds": seconds,
           "epochs_run": report.get("epochs_run"), "scores": {},
           "loss_history": [(h["train_loss"], h["val_loss"])
                            for h in model.meta["metrics"].get("loss_history", [])],
           "gate": (model.meta["metrics"].get("gate") or {}).get("gate")}
    models = {job["kind"]: model, **tr.baselines_like(model, tr_segs)}
    for name, m in models.items():
        out["scores"][name] = errors(m, te_segs, job["first"], horizon, ref)
    return out


def stats(vals: list[float]) -> tuple[float, float]:
    a = np.asarray(vals, dtype=float)
    return float(a.mean()), float(a.std()) if len(a) > 1 else 0.0


def table(results: list[dict], kinds: list[str]) -> list[str]:
    """Markdown: per kind mean +- std over (split, seed) of every score, ratios to the better baseline."""
    rows = []
    hdr = ("model", "1-step pose (z)", "0.5 s pose (z)", "1-step m", "0.5 s m", "1-step deg", "0.5 s deg",
           "1-step / best base", "0.5 s / best base", "targets met")
    rows.append("| " + " | ".join(hdr) + " |")
    rows.append("|" + "---|" * len(hdr))
    for kind in list(kinds) + list(BASES):
        rs = [r for r in results if r["kind"] == kind] if kind in kinds else \
             [r for r in results if r["kind"] == kinds[0]]
        if not rs:
            continue
        sc = [r["scores"][kind] for r in rs]
        cells = [LABEL[kind] + ("" if kind not in FIXED else " (closed form, 1 seed)")]
        for key in ("z1", "zh", "m1", "mh", "deg1", "degh"):
            m, s = stats([x[key] for x in sc])
            cells.append(f"{m:.4f} +- {s:.4f}" if key[0] == "z" else f"{m:.3f} +- {s:.3f}")
        # the ratio per (split, seed) to the better baseline on the same rows, then its mean +- std
        r1 = [r["scores"][kind]["z1"] / min(r["scores"][b]["z1"] for b in BASES) for r in rs]
        rh = [r["scores"][kind]["zh"] / min(r["scores"][b]["zh"] for b in BASES) for r in rs]
        (a, sa), (b, sb) = stats(r1), stats(rh)
        cells += [f"{a:.3f} +- {sa:.3f}", f"{b:.3f} +- {sb:.3f}"]
        met = (f"{'yes' if a <= TARGET_1 else 'no'} / {'yes' if b <= TARGET_H else 'no'}"
               if kind not in BASES else "-")
        cells.append(met)
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def per_split(results: list[dict], kinds: list[str]) -> list[str]:
    rows = ["| model | " + " | ".join(f"split {s}: 1-step / 0.5 s (z)" for s in SPLITS) + " |",
            "|---|" + "---|" * len(SPLITS)]
    for kind in list(kinds) + list(BASES):
        cells = [LABEL[kind]]
        for s in SPLITS:
            owner = kind if kind in kinds else kinds[0]
            rs = [r for r in results if r["split"] == s and r["kind"] == owner]
            if not rs:
                cells.append("-")
                continue
            a, _ = stats([r["scores"][kind]["z1"] for r in rs])
            b, _ = stats([r["scores"][kind]["zh"] for r in rs])
            cells.append(f"{a:.4f} / {b:.4f}")
        rows.append("| " + " | ".join(cells) + " |")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--logs", type=Path, default=None)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--other-seeds", type=int, default=1,
                    help="seeds for the kinds other than MDK (default 1: the full table then fits ~45 min on "
                         "a busy 2-core box); DMDc always 1")
    ap.add_argument("--kinds", default=",".join(KINDS))
    ap.add_argument("--splits", default=",".join(SPLITS))
    ap.add_argument("--recipe", choices=tuple(RECIPES), default="W",
                    help="config overrides docs/RESULTS.md reports (default W); --set adds to them")
    ap.add_argument("--set", dest="sets", action="append", default=[], metavar="SECTION.KEY=VALUE")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--first", type=int, default=0,
                    help="score from this sample of each segment (default: the longest history of all "
                         "kinds), e.g. 61 to compare shorter-history recipes with the default's rows")
    ap.add_argument("--motor-mix", choices=("none", *MIXES), default="none",
                    help="replace the 4 motors by collective + roll/pitch/yaw differentials (quad x or +)")
    ap.add_argument("--quick", action="store_true", help="1 seed, MDK and DMDc only")
    ap.add_argument("--cache", type=Path, default=Path("/tmp/mdk-realflight"))
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--cached-only", action="store_true",
                    help="train nothing: the table from the jobs already in --cache (missing ones left out)")
    args = ap.parse_args(argv)
    args.sets = RECIPES[args.recipe] + args.sets
    from mdk_mav import process
    from mdk_mav.training import pipeline as tr

    process.configure("warning")
    kinds = ["mdk", "dmdc"] if args.quick else [k.strip() for k in args.kinds.split(",") if k.strip()]
    seeds = 1 if args.quick else args.seeds
    splits = [s.strip() for s in args.splits.split(",")]
    others = seeds if args.other_seeds is None or args.quick else args.other_seeds

    def n_seeds(kind: str) -> int:
        return 1 if kind in FIXED else seeds if kind == "mdk" else others

    cfg = config(args.sets)
    args.cache.mkdir(parents=True, exist_ok=True)
    logs = args.logs or default_logs()
    t_start = time.perf_counter()
    rate, flights = load_flights(logs, cfg, args.cache)
    first = max(tr.build(cfg, k, 4).history for k in KINDS + BASES)
    if args.first:
        if args.first < first:
            raise SystemExit(f"--first {args.first}: a model here needs {first} samples of history")
        first = args.first
    jobs = [{"kind": k, "split": s, "seed": seed, "sets": args.sets, "rate": rate, "flights": flights,
             "first": first, "mix": args.motor_mix}
            for s in splits for k in kinds for seed in range(n_seeds(k))]
    results, todo = [], []
    for j in jobs:
        key = job_key(j["kind"], j["split"], j["seed"], j["sets"], j["first"], j["mix"])
        f = args.cache / f"job-{key}.json"
        if f.exists():
            results.append(json.loads(f.read_text()))
        else:
            todo.append((j, f))

    def keep(res: dict, f: Path) -> None:
        tmp = f.with_suffix(".tmp")
        tmp.write_text(json.dumps(res))
        os.replace(tmp, f)
        results.append(res)
        sc = res["scores"]
        print(f"  {res['kind']:8s} split {res['split']} seed {res['seed']}: "
              f"{sc[res['kind']]['z1']:.4f} / {sc[res['kind']]['zh']:.4f}  (persistence "
              f"{sc['persistence']['z1']:.4f} / {sc['persistence']['zh']:.4f}, constvel "
              f"{sc['constvel']['z1']:.4f} / {sc['constvel']['zh']:.4f})  {res['seconds']:.0f} s, "
              f"{res['epochs_run']} epochs", file=sys.stderr, flush=True)

    if args.cached_only:
        missing = [f"{j['kind']} {j['split']} seed {j['seed']}" for j, _ in todo]
        if missing:
            print(f"not in the cache (left out): {', '.join(missing)}", file=sys.stderr)
        todo = []
    if args.jobs > 1 and len(todo) > 1:
        with ProcessPoolExecutor(args.jobs) as ex:
            for (_, f), res in zip(todo, ex.map(run_job, [j for j, _ in todo]), strict=True):
                keep(res, f)
    else:
        for j, f in todo:
            keep(run_job(j), f)
    wall = time.perf_counter() - t_start
    n_test = {s: sum(len(X) for n in SPLITS[s] for X in flights[n]) for s in splits}
    any_r = next(r for r in results if r["kind"] == kinds[0])
    lines = [
        f"Measured {time.strftime('%Y-%m-%d')} on a 2-core sandbox ({platform.machine()}, {os.cpu_count()} "
        f"CPUs, torch threads 1), {wall / 60:.1f} min wall (training cached: {len(jobs) - len(todo)} of "
        f"{len(jobs)} jobs, {len(results)} in the table): `nice -n 10 python3 bench/realflight.py "
        + " ".join(shlex.quote(a) for a in (argv if argv is not None else sys.argv[1:])) + "`",
        "",
        f"Grid {rate:g} Hz; 0.5 s = {tr.ft.horizon_samples(ROLLOUT_S, rate)} steps; scored from sample "
        f"{first} of each airborne segment; config overrides: {', '.join(args.sets) or 'none (defaults)'}; "
        + (f"motors mixed ({args.motor_mix}: collective + roll/pitch/yaw differentials); "
           if args.motor_mix != "none" else "") +
        f"{seeds} seed(s) x {len(splits)} split(s) (DMDc: 1 seed"
        + (f"; the other kinds: {others}" if others != seeds else "") + "), mean +- std over them.",
        "",
        "Splits (test flights; airborne samples in the test flights; scored rows one-step / 0.5 s):",
        "",
    ]
    for s in splits:
        r = next(x for x in results if x["split"] == s and x["kind"] == kinds[0])
        sc = r["scores"][kinds[0]]
        lines.append(f"* {s}: {', '.join(SPLITS[s])} ({n_test[s]} samples; {sc['n']} / {sc['n_roll']} rows)")
    del any_r
    lines += ["", *table(results, kinds), "", "Per split (mean over seeds, z-scores):", "",
              *per_split(results, kinds), ""]
    secs = {k: stats([r["seconds"] for r in results if r["kind"] == k]) for k in kinds}
    lines.append("Training time per model (s, mean +- std): " +
                 ", ".join(f"{LABEL[k]} {m:.0f} +- {s:.0f}" for k, (m, s) in secs.items()))
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        write_section(args.out, text)
    return 0


BEGIN, END = "<!-- bench/realflight.py: begin -->", "<!-- bench/realflight.py: end -->"


def write_section(path: Path, text: str) -> None:
    """Replace the text between the BEGIN/END markers of ``path`` (or append a marked block; a new file
    holds only the block), atomically: tmp + os.replace."""
    block = f"{BEGIN}\n{text}{END}\n"
    old = path.read_text() if path.exists() else ""
    if BEGIN in old and END in old:
        head, rest = old.split(BEGIN, 1)
        tail = rest.split(END, 1)[1].lstrip("\n")
        new = head + block + ("\n" + tail if tail else "")
    else:
        new = (old.rstrip("\n") + "\n\n" if old else "") + block
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(new)
    os.replace(tmp, path)


if __name__ == "__main__":
    raise SystemExit(main())
