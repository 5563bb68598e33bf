"""Per-step latency of the live twin (Twin.step), without and with a background fine-tune running.

    python3 bench/twin_step.py [--model PATH] [--steps 3000] [--threads N] [--rate HZ]

Uses the bundled default model when it exists (else an MDK fitted for one epoch on a synthetic flight).
Prints p50/p99/max of the whole step and of the model's single-sample prediction alone, then the same
while fine-tunes run back to back in the evolver's worker thread.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def synth(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    k = np.arange(n) * 0.02
    X = np.zeros((n, 10))
    X[:, :4] = 0.47 + 0.03 * np.sin(k[:, None] * rng.uniform(0.5, 2, 4)) + 0.005 * rng.standard_normal((n, 4))
    X[:, 4] = 5 * np.sin(0.2 * k)
    X[:, 5] = 5 * np.cos(0.15 * k)
    X[:, 6] = -10 + np.sin(0.3 * k)
    X[:, 7:9] = 0.05 * np.sin(k[:, None] * np.array([0.9, 1.3]))
    X[:, 9] = 0.1 * k
    X[:, 4:] += 1e-3 * rng.standard_normal((n, 6))
    return X


def pct(a, q):
    return float(np.percentile(np.asarray(a) * 1e3, q))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--threads", type=int, default=0, help="torch threads before the twin starts (0: keep)")
    ap.add_argument("--rate", type=float, default=0.0,
                    help="pace the loop at this many samples/s like a live link (0: as fast as possible)")
    args = ap.parse_args()
    import torch

    from mdk_mav import process
    from mdk_mav.config import Config, ModelConfig, TrainConfig
    from mdk_mav.model import checkpoint
    from mdk_mav.twin.runtime import Twin

    process.configure("warning", live=True)  # the daemon's process settings (GIL switch interval)
    if args.threads:
        torch.set_num_threads(args.threads)
    path = Path(args.model) if args.model else checkpoint.default_model_path()
    if path.exists():
        model = checkpoint.load(path)
        src = str(path)
    else:
        model = checkpoint.build(ModelConfig())
        from mdk_mav.training.fit import fit
        fit(model, [synth(3000)], None, TrainConfig(epochs=1), progress=False)
        src = "MDK fitted 1 epoch on a synthetic flight"
    X = synth(args.steps + 200, seed=1)
    t = np.arange(len(X)) * 0.02
    print(f"model: {model.kind} ({src}), history {model.history}, torch threads {torch.get_num_threads()}")

    def run(cfg, busy: bool):
        """Step through X; with ``busy`` keep a fine-tune running back to back and time only the steps
        taken while one runs (the sample order wraps around until enough are collected)."""
        twin = Twin(model, cfg)
        step_t, model_t, durations = [], [], []
        k, n_done = 0, 0
        tick = time.perf_counter()
        while len(step_t) < args.steps:
            if args.rate > 0:
                tick += 1.0 / args.rate
                time.sleep(max(0.0, tick - time.perf_counter()))
            j = k % len(X)
            if busy and twin.meter.full and not twin.evolver.busy:
                twin.evolver.trigger(t[j], 0.5, twin.model, twin._rows.last(twin.window + twin.history))
            running = busy and twin.evolver.busy
            a = time.perf_counter()
            twin.step(t[k % len(X)] + (k // len(X)) * t[-1], X[j], new_segment=(j == 0))
            b = time.perf_counter()
            if twin.evolver is not None and twin.evolver.last_result is not None and \
                    twin.counters["accepted"] + twin.counters["rolled_back"] > n_done:
                n_done += 1
                durations.append(twin.evolver.last_result.duration_s)
            if j > 150 and (running or not busy):
                step_t.append(b - a)
                w = twin._rows.last(twin.history)
                a = time.perf_counter()
                model.predict_one(w)
                model_t.append(time.perf_counter() - a)
            k += 1
        if busy:
            twin.close(30)
        return step_t, model_t, dict(twin.counters), durations

    base = Config().replace("evolution", enabled=False)
    s, m, _, _ = run(base, False)
    print(f"no fine-tune : step p50 {pct(s, 50):.3f} ms  p99 {pct(s, 99):.3f} ms  max {pct(s, 100):.2f} ms | "
          f"model p50 {pct(m, 50):.3f} ms  p99 {pct(m, 99):.3f} ms")
    bg = Config().replace("evolution", background=True, cooldown_s=0.0, trigger_after_s=0.0,
                          probation_s=0.0)  # fine-tunes back to back
    from mdk_mav.twin.evolution import finetune

    # The first fine-tune of a process pays torch's one-off optimizer/autograd start-up (~2-3 s): not a
    # steady-state figure, so it runs here untimed.
    w = X[: bg.credibility.window + model.history]
    finetune(model, w, lr=1e-3, steps=2, smoothing=0.7, holdout_fraction=0.25, objective=bg.evolution.loss)
    s, m, c, d = run(bg, True)
    print(f"fine-tune running ({len(d)} fine-tunes of {bg.evolution.steps} steps, median "
          f"{np.median(d) * 1e3 if d else float('nan'):.0f} ms each; threads {torch.get_num_threads()}): "
          f"step p50 {pct(s, 50):.3f} ms  p99 {pct(s, 99):.3f} ms  max {pct(s, 100):.2f} ms | "
          f"model p50 {pct(m, 50):.3f} ms  p99 {pct(m, 99):.3f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
