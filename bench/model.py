"""Model benchmark: size, daemon-path latency, batched throughput, training speed, formulation comparison.

    python3 bench/model.py [--model PATH] [--train TLOG] [--val TLOG]      # speed (default model)
    python3 bench/model.py --compare --train TLOG --val TLOG [--epochs E]  # accuracy table for docs/MODEL.md

Speed numbers are single-thread (torch.set_num_threads(1)), eager, torch.inference_mode.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mdk_mav import process  # noqa: E402
from mdk_mav.config import Config  # noqa: E402
from mdk_mav.model import checkpoint  # noqa: E402
from mdk_mav.model import features as ft  # noqa: E402
from mdk_mav.model.metrics import compare  # noqa: E402
from mdk_mav.training.fit import fit, seed_everything  # noqa: E402
from mdk_mav.training.pipeline import baselines_like, train_segments  # noqa: E402


def _segments(path, cfg, rate=None):
    import dataclasses

    from mdk_mav.state.logs import assemble_log

    s = assemble_log(path, cfg.state if rate is None else dataclasses.replace(cfg.state, rate_hz=float(rate)))
    return s, [x.X for x in s.segments]


def _synthetic(n=3000):
    t = np.arange(n) / 30.0
    X = np.zeros((n, 10))
    X[:, :4] = 0.5 + 0.05 * np.sin(t)[:, None]
    X[:, 4], X[:, 5], X[:, 6], X[:, 9] = 10 * np.cos(0.3 * t), 10 * np.sin(0.3 * t), -5 + np.sin(t), 0.4 * t
    return [X]


def speed(args) -> None:
    torch.set_num_threads(1)
    cfg = Config()
    f = checkpoint.load(args.model)
    print(f"machine: {platform.machine()} {platform.processor() or ''}, torch {torch.__version__}, 1 thread")
    print(f"model: {args.model} kind={f.kind} formulation={f.mcfg.formulation} history={f.history}")
    n_params = sum(p.numel() for p in f.parameters())
    print(f"parameters: {n_params}  checkpoint size: {Path(args.model).stat().st_size / 1024:.0f} KB")
    if args.train:
        series, segs = _segments(args.train, cfg, f.meta.get("rate_hz"))
    else:
        segs = _synthetic()
    X = max(segs, key=len)
    history = f.history
    # daemon path: one new sample -> one prediction from the last `history` samples
    lat = []
    ring = np.array(X[:history])
    for k in range(history, min(len(X), history + args.n_latency + 200)):
        ring = np.concatenate([ring[1:], X[k : k + 1]])  # the daemon's own buffer update, not timed
        t0 = time.perf_counter_ns()
        f.predict_one(ring)
        lat.append(time.perf_counter_ns() - t0)
    lat = np.array(lat[200:]) / 1e3  # drop warm-up
    print(f"predict_one latency (us): p50 {np.percentile(lat, 50):.0f}  p99 {np.percentile(lat, 99):.0f}  "
          f"max {lat.max():.0f}  (n={len(lat)}, target p99 <= 500)")
    # the live 15-step term: one push per sample, one rebuild per swapped-in model
    from mdk_mav.model.rollout import StreamingRollout

    roll = StreamingRollout(f, cfg.credibility.horizon)
    push, rebuild = [], []
    for k in range(history, min(len(X), history + args.n_latency + 200)):
        t0 = time.perf_counter_ns()
        roll.push(X[k - history + 1 : k + 1])
        push.append(time.perf_counter_ns() - t0)
        if k % 20 == 0 and k >= roll.need:
            t0 = time.perf_counter_ns()
            StreamingRollout(f, roll.horizon).rebuild(X[k + 1 - roll.need : k + 1])
            rebuild.append(time.perf_counter_ns() - t0)
    push = np.array(push[200:]) / 1e3
    rebuild = np.array(rebuild) / 1e3
    print(f"StreamingRollout (horizon={roll.horizon}) push (us): p50 {np.percentile(push, 50):.0f}  "
          f"p99 {np.percentile(push, 99):.0f}; rebuild (us): p50 {np.percentile(rebuild, 50):.0f}  "
          f"max {rebuild.max():.0f} (n={len(rebuild)})")
    t0 = time.perf_counter()
    reps = 0
    while time.perf_counter() - t0 < 2.0:
        f.predict(X)
        reps += 1
    dt = (time.perf_counter() - t0) / reps
    print(f"batched predict: {(len(X) - history) / dt:,.0f} samples/s "
          f"({len(X)} samples in {dt * 1e3:.0f} ms)")
    hz = f.meta.get("rate_hz") or 30.0
    horizon = ft.horizon_samples(0.5, hz)
    starts = np.arange(history - 1, len(X) - horizon, 10)
    t0 = time.perf_counter()
    f.rollout(X, starts, horizon)
    dt = time.perf_counter() - t0
    print(f"rollout {horizon} steps: {len(starts) / dt:,.0f} rollouts/s")
    if args.train:
        seed_everything(0)
        g = checkpoint.build(dataclasses.replace(f.mcfg))
        tc = dataclasses.replace(cfg.train, epochs=args.epochs, patience=args.epochs)
        m = fit(g, segs, None, tc, progress=False)
        per = [h["seconds"] for h in m.get("loss_history", [])]
        if per:
            n = sum(len(s) for s in segs)
            print(f"training: {np.mean(per):.2f} s/epoch on {args.train} ({n} samples, "
                  f"{int(n * (1 - cfg.train.val_fraction))} train, batch {cfg.train.batch_size})")


VARIANTS = {
    "mdk relative softmax": dict(kind="mdk"),
    "mdk relative concat": dict(kind="mdk", fusion="concat"),
    "mdk relative free": dict(kind="mdk", fusion="free"),
    "mdk relative dropout0": dict(kind="mdk", dropout=0.0),
    "mdk absolute (paper)": dict(kind="mdk", formulation="absolute"),
    "koopman relative": dict(kind="koopman"),
    "koopman absolute": dict(kind="koopman", formulation="absolute"),
    "dmdc relative": dict(kind="dmdc"),
    "lstm relative": dict(kind="lstm"),
    "gru relative": dict(kind="gru"),
    "bilstm relative": dict(kind="bilstm"),
    "bigru relative": dict(kind="bigru"),
}


def compare_cmd(args) -> None:
    torch.set_num_threads(args.threads)
    cfg = Config()
    s, tr = _segments(args.train, cfg)
    _, va = _segments(args.val, cfg, s.rate_hz)
    rate = s.rate_hz
    horizon = ft.horizon_samples(0.5, rate)
    print(f"train {args.train} ({sum(map(len, tr))} samples), val {args.val} ({sum(map(len, va))}), "
          f"{rate:g} Hz, 0.5 s = {horizon} steps, epochs {args.epochs}")
    rows = {}
    ref = None
    names = [n for n in VARIANTS if not args.only or any(o in n for o in args.only)]
    for name in names:
        mc = dataclasses.replace(cfg.model, **VARIANTS[name])
        c2 = dataclasses.replace(cfg, model=mc, train=dataclasses.replace(cfg.train, epochs=args.epochs))
        seed_everything(0)
        f = checkpoint.build(mc)
        t0 = time.perf_counter()
        rep = train_segments(f, tr, va, c2, rate, progress=False)
        if ref is None:
            ref = f
            base = baselines_like(f, tr)
        table = compare({name: f, **base}, va, horizon, ref=ref)  # one set of units and rows for all rows
        rows[name] = table[name] | {"epochs": rep["epochs_run"], "s": time.perf_counter() - t0}
        for b in base:
            rows.setdefault(b, table[b])
        print(f"  {name:24s} " + _fmt(rows[name]) + f"  ({rep['epochs_run']} ep, {rows[name]['s']:.0f} s)",
              flush=True)
    for b in ("persistence", "constvel"):
        print(f"  {b:24s} " + _fmt(rows[b]))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))


def _fmt(r):
    return (f"pose1 {r['rmse_pose']:.4f} all1 {r['rmse_all']:.4f}  "
            f"pose0.5s {r['roll_rmse_pose']:.4f} all0.5s {r['roll_rmse_all']:.4f}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default=str(checkpoint.default_model_path()))
    sample = Path(__file__).resolve().parents[1] / "tlogs" / "train_nominal.tlog"
    p.add_argument("--train", default=str(sample),
                   help="tlog for the epoch timing / comparison training (default: nominal sample flight)")
    p.add_argument("--val", help="validation tlog for --compare")
    p.add_argument("--epochs", type=int, default=2)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--n-latency", type=int, default=3000)
    p.add_argument("--compare", action="store_true")
    p.add_argument("--only", nargs="*", help="substrings of variant names to run (--compare)")
    p.add_argument("--json", help="write the comparison rows here")
    args = p.parse_args()
    process.configure("warning")
    if args.compare:
        if not (args.train and args.val):
            p.error("--compare needs --train and --val")
        compare_cmd(args)
    else:
        speed(args)


if __name__ == "__main__":
    main()
