"""Generalisation to unseen manoeuvres and rates (issue 11): train on some simulated flight families, test
on held-out ones, against persistence and constant velocity on the same airborne samples.

    nice -n 10 python3 bench/generalise.py [--seeds 3] [--quick] [--config FILE] [--set KEY=VALUE ...]
        [--model CKPT] [--rate-hz 30.303] [--cache DIR] [--jobs 2] [--out FILE]

Flights (bench/flights.py; simulated once and cached under --cache): training = tlogs/train_nominal.tlog
(the four original shapes, streams at 50/30/50 Hz) + 60 s flights at 0.6x and 1.4x speed and in a 2 m/s
breeze with 2x sensor noise, every stream at 50/30/50 Hz; validation (early stopping) =
tlogs/val_nominal.tlog; held out = a figure-eight (a shape never trained on), 2x speed, gusty wind at
5 m/s and at 2.5 m/s, streams at 40/20/25 Hz and at 10 Hz, 4x sensor noise. This is the bundled model's
recipe (scripts/train_default_model.py, grid 30.303 Hz: the quick-start demo's); trained checkpoints are
cached (bench/gen_jobs.py), so either reuses the other's seed-0 model.

Everything through the product's code: ``training.pipeline.train_files`` (nominal airborne stretches,
the given validation flight) for each seed, ``offline.runner.prepare`` (the replay's grid rule,
``grid_rate``, with ``force_rate``: streams slower than the model's grid run at their own rate, as
``replay --force-rate``, "forced" in the table) and ``training.data.airborne_parts`` for the held-out
samples, ``model.metrics.compare`` for one-step and 0.5 s pose RMSE (model z-scores; the same rows for the
model and both baselines), ``twin.batch.run_twin`` with evolution off for the frozen twin's C. Targets
(issue 11): one-step pose RMSE <= 0.85x the better baseline, 0.5 s <= 0.7x, C >= gamma on >= 95 % of the
nominal airborne samples (the twin's own gate: ``excluded`` None).

The model is a parameter: --config FILE and --set section.key=value (YAML values, validated like the
config file) change what is trained (e.g. --set model.formulation=relative); --model CKPT evaluates a
checkpoint instead of training (e.g. the bundled mdk_mav/data/default_model.pt).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

import flights as fl  # noqa: E402  (bench/flights.py, next to this file)
import gen_jobs as jobs  # noqa: E402  (bench/gen_jobs.py)

TARGET_ONE, TARGET_ROLL, TARGET_C = 0.85, 0.7, 0.95


def apply_sets(cfg, sets: list[str]):
    """``section.key=value`` overrides (value parsed as YAML), validated like the config file."""
    import yaml

    from mdk_mav.errors import ConfigError

    for item in sets:
        key, eq, raw = item.partition("=")
        section, dot, name = key.partition(".")
        if not (eq and dot and name):
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        cfg = cfg.replace(section, **{name: yaml.safe_load(raw)})
    return cfg


def _ms(xs) -> tuple[float, float]:
    a = np.asarray([x for x in xs if x is not None and math.isfinite(x)], float)
    return (float(a.mean()), float(a.std())) if len(a) else (float("nan"), float("nan"))


def summarise(results: dict[str, list[dict]]) -> list[dict]:
    """Per family: mean +- std over seeds of the model's RMSE, its ratio to the better baseline, C."""
    rows = []
    for fam, runs in results.items():
        row = {"family": fam, "n": runs[0]["n"], "rate_hz": runs[0]["rate_hz"], "seeds": len(runs),
               "forced": any(r.get("forced") for r in runs)}
        for part, target in (("one", TARGET_ONE), ("roll", TARGET_ROLL)):
            model = [r[part]["model"] for r in runs]
            best = [min(r[part]["persistence"], r[part]["constvel"]) for r in runs]
            ratio = [m / b for m, b in zip(model, best, strict=True)]
            row[part] = {"model": _ms(model), "persistence": _ms([r[part]["persistence"] for r in runs]),
                         "constvel": _ms([r[part]["constvel"] for r in runs]), "ratio": _ms(ratio),
                         "met": sum(x <= target for x in ratio)}
        row["c_ok"] = _ms([r["c_ok"] for r in runs])
        row["c_met"] = sum(r["c_ok"] >= TARGET_C for r in runs)
        rows.append(row)
    return rows


def _pm(ms, d=4) -> str:
    m, s = ms
    return f"{m:.{d}f} ± {s:.{d}f}" if s > 0 else f"{m:.{d}f}"


def markdown(rows: list[dict], head: str) -> str:
    out = [head, "",
           "| held-out family | airborne samples (grid) | 1-step model | persistence | const. vel. | ratio "
           "(≤ 0.85) | 0.5 s model | persistence | const. vel. | ratio (≤ 0.7) | C ≥ γ (≥ 95 %) |",
           "|---|---|---|---|---|---|---|---|---|---|---|"]
    def verdict(met, k):
        return "met" if met == k else ("missed" if met == 0 else f"met {met}/{k} seeds")

    for r in rows:
        k = r["seeds"]
        o, h = r["one"], r["roll"]
        c_m, c_s = r["c_ok"]
        c = f"{100 * c_m:.1f} %" + (f" ± {100 * c_s:.1f}" if c_s > 0 else "")
        out.append(
            f"| {r['family']} | {r['n']} ({r['rate_hz']:g} Hz{', forced' if r.get('forced') else ''}) | "
            f"{_pm(o['model'])} | "
            f"{_pm(o['persistence'])} | {_pm(o['constvel'])} | {_pm(o['ratio'], 2)} {verdict(o['met'], k)} | "
            f"{_pm(h['model'])} | "
            f"{_pm(h['persistence'])} | {_pm(h['constvel'])} | {_pm(h['ratio'], 2)} {verdict(h['met'], k)} | "
            f"{c} {verdict(r['c_met'], k)} |")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seeds", type=int, default=3, help="training seeds 0..N-1 (default 3)")
    p.add_argument("--quick", action="store_true",
                   help="1 seed, 5 epochs, only the simulated training flights (no tlogs/train_nominal)")
    p.add_argument("--config", help="YAML config the models are trained and run with")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="config override, e.g. model.formulation=relative (repeatable)")
    p.add_argument("--model", help="evaluate this checkpoint instead of training")
    p.add_argument("--rate-hz", type=float, default=fl.TRAIN_RATE_HZ,
                   help=f"training grid rate (default {fl.TRAIN_RATE_HZ:g}, the bundled model's recipe: "
                        "slower held-out streams run forced at their own rate; 0 = auto, the first training "
                        "flight's)")
    p.add_argument("--epochs", type=int, default=20, help="training epochs (default 20; --quick 5)")
    p.add_argument("--train-set", choices=("default", "20hz", "one"), default="default",
                   help="simulated training flights: bench/flights.py TRAIN (default: all streams at "
                        "50/30/50 Hz), TRAIN_20HZ (the 2026-12-19 20 Hz set; with --rate-hz 20) or one: ONE "
                        "manoeuvre (bench/flights.py VEHICLE --one-train, validated on --one-val, 40/20/25 "
                        "Hz streams, --rate-hz 20), held out = the other VEHICLE flights (issue 21)")
    p.add_argument("--one-train", default="lissajous_a", help="--train-set one: the training flight")
    p.add_argument("--one-val", default="lissajous_b", help="--train-set one: the validation flight")
    p.add_argument("--cache", default=str(ROOT / "tmp" / "generalise"), help="simulated flights go here")
    p.add_argument("--jobs", type=int, default=2, help="processes at a time: flights, seeds, evaluations "
                   "(default 2)")
    p.add_argument("--eval-rollout", choices=("latent", "window"), default=None,
                   help="evaluate the trained checkpoints with model.rollout switched to this (a copy of "
                        "each beside it; training is the same for both: the multi-step loss is latent)")
    p.add_argument("--out", help="write the markdown table here (and its numbers to OUT .json)")
    p.add_argument("--section", metavar="MD",
                   help="also put the table into MD between the generalise markers (docs/RESULTS.md)")
    args = p.parse_args(argv)

    import torch

    from mdk_mav import config, process
    from mdk_mav.errors import MdkError

    process.configure("warning")
    torch.set_num_threads(1)
    fl.nice10()

    def say(msg):
        print(msg, file=sys.stderr, flush=True)

    t_start = time.perf_counter()
    train_info: list[dict] = []
    try:
        cfg = apply_sets(config.load(args.config), args.set).replace("train", threads=1)
        cache = Path(args.cache)
        if args.train_set == "one":  # issue 21: one manoeuvre in, the others (and other rates) out
            fit = {args.one_train, args.one_val}
            held = fl.ensure({n: v for n, v in fl.VEHICLE.items() if n not in fit}, fl.VEHICLE_S, cache,
                             args.jobs, say)
        else:
            held = fl.ensure(fl.HELD_OUT, fl.HELD_OUT_S, cache, args.jobs, say)
        if args.model:
            ckpts = [Path(args.model)]
            what = f"checkpoint {args.model}"
        else:
            if args.train_set == "one":
                flights = {args.one_train: fl.VEHICLE[args.one_train]}
                one = fl.ensure({n: fl.VEHICLE[n] for n in fit}, fl.VEHICLE_S, cache, args.jobs, say)
                tlogs, tr, va = [], [one[args.one_train]], [one[args.one_val]]
            else:
                flights = fl.TRAIN_20HZ if args.train_set == "20hz" else fl.TRAIN
                sim = fl.ensure(flights, fl.TRAIN_S, cache, args.jobs, say)
                tlogs = [] if args.quick else [ROOT / "tlogs" / n for n in fl.TLOGS_TRAIN]
                tr = tlogs + [sim[n] for n in flights]
                va = [ROOT / "tlogs" / n for n in fl.TLOGS_VAL]
            epochs = 5 if args.quick else args.epochs
            tcfg = cfg.replace("train", epochs=epochs)
            if args.rate_hz > 0:
                tcfg = tcfg.replace("state", rate_hz=args.rate_hz)
            seeds = list(range(1 if args.quick else args.seeds))
            trained = jobs.train_all(tr, va, tcfg, seeds, cache, args.jobs, say)
            ckpts = [c for c, _ in trained]
            train_info = [{"seed": s, "checkpoint": str(c), "train_wall_s": r.get("train_wall_s"),
                           "epochs_run": r.get("epochs_run"), "val_vs_baselines": r.get("vs_baselines"),
                           "val_comparison": r.get("comparison")}
                          for s, (c, r) in zip(seeds, trained, strict=True)]
            m = tcfg.model
            dur = fl.VEHICLE_S if args.train_set == "one" else fl.TRAIN_S
            what = (f"{m.kind} ({m.formulation}) trained on {', '.join(p.name for p in tlogs)}"
                    f"{' + ' if tlogs else ''}{len(flights)} simulated {dur:g} s flights "
                    f"({', '.join(flights)}), validation {', '.join(p.name for p in va)}, "
                    f"{epochs} epochs max, "
                    f"grid {args.rate_hz:g} Hz, seeds {seeds[0]}..{seeds[-1]}")
        if args.eval_rollout:
            ckpts = [with_rollout(c, args.eval_rollout) for c in ckpts]
            what += f"; evaluated with model.rollout {args.eval_rollout}"
        results = jobs.eval_all(ckpts, cfg, held, args.jobs, say)
    except MdkError as e:
        print(f"generalise: {e}", file=sys.stderr)
        return 2
    rows = summarise(results)
    total = time.perf_counter() - t_start
    stamp = datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    cmd = shlex.join(["python3", "bench/generalise.py", *(argv if argv is not None else sys.argv[1:])])
    head = (f"{stamp}, {platform.machine()} {os.cpu_count()}-core sandbox (shared), `{cmd}`, "
            f"{total / 60:.1f} min. Model: {what}. Held-out flights "
            f"{fl.VEHICLE_S if args.train_set == 'one' else fl.HELD_OUT_S:g} s each. "
            f"RMSE: pose, model z-scores, "
            f"mean ± std over models; ratio = model / the better baseline per model; C from the frozen twin "
            f"(gamma {cfg.evolution.gamma:g}) over its scored samples.")
    text = markdown(rows, head)
    print(text)
    if args.out:
        out = Path(args.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = out.with_name(out.name + ".part")
        tmp.write_text(text + "\n")
        tmp.replace(out)
        dump = {"command": cmd, "when": stamp, "seconds": total, "model": what, "train": train_info,
                "rows": rows, "results": results}
        tmp = out.with_suffix(".json.part")
        tmp.write_text(json.dumps(dump, indent=1, default=float) + "\n")
        tmp.replace(out.with_suffix(".json"))
    if args.section:
        put_section(Path(args.section), text)
    return 0


def with_rollout(ckpt: Path, mode: str) -> Path:
    """A copy of ``ckpt`` whose multi-step predictions use ``model.rollout`` ``mode`` (weights unchanged)."""
    from mdk_mav.model import checkpoint

    out = ckpt.with_name(f"{ckpt.stem}-{mode}.pt")
    if not out.exists():
        model = checkpoint.load(ckpt)
        model.mcfg.rollout = mode
        checkpoint.save(model, out)
    return out


BEGIN, END = "<!-- generalise:begin (bench/generalise.py --section) -->", "<!-- generalise:end -->"


def put_section(md: Path, text: str) -> None:
    """Replace the text between the markers in ``md`` (appended with them when absent), atomically."""
    old = md.read_text() if md.exists() else ""
    block = f"{BEGIN}\n{text}\n{END}"
    if BEGIN in old and END in old:
        new = old[: old.index(BEGIN)] + block + old[old.index(END) + len(END):]
    else:
        new = old.rstrip("\n") + "\n\n" + block + "\n"
    tmp = md.with_name(md.name + ".part")
    tmp.write_text(new)
    tmp.replace(md)


if __name__ == "__main__":
    sys.exit(main())
