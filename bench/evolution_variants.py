"""Evolution variants on the simulated flights: frozen vs the paper's Algorithm 1 vs the defaults.

    python3 bench/evolution_variants.py [--model PATH] [--tlogs DIR] [--extra TLOG ...] [--only NAME ...]

Per flight (DIR/val_nominal and DIR/fault_*.tlog, plus --extra flights): a replay with inline evolution
(``Twin.run_segment``, default config with each variant's evolution overrides), the one-step pose RMSE in
state z-scores (fault flights after the onset of their sidecar, nominal flights whole), triggers,
accepted, rolled back, reverted by the probation, and the sample time with C < gamma.
docs/CREDIBILITY.md ("Evolution measured") has the numbers.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

VARIANTS = {
    "frozen": {"enabled": False},
    "paper (loss mse, at once, no probation)": {"loss": "mse", "trigger_after_s": 0.0, "probation_s": 0.0},
    "paper + probation 5 s": {"loss": "mse", "trigger_after_s": 0.0, "probation_s": 5.0},
    "loss train, at once, no probation": {"loss": "train", "trigger_after_s": 0.0, "probation_s": 0.0},
    "loss train + probation 5 s": {"loss": "train", "trigger_after_s": 0.0, "probation_s": 5.0},
    "default": {},
}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model")
    ap.add_argument("--tlogs", default=str(ROOT / "tlogs"))
    ap.add_argument("--extra", nargs="*", default=[])
    ap.add_argument("--only", nargs="*", help="variant names (default all)")
    args = ap.parse_args()
    import torch

    from mdk_mav import config, process
    from mdk_mav.model import checkpoint
    from mdk_mav.sources.sidecar import flight_onset
    from mdk_mav.state.logs import assemble_log
    from mdk_mav.twin import batch

    process.configure("warning")
    torch.set_num_threads(1)
    model = checkpoint.load(args.model or checkpoint.default_model_path())
    inv = 1.0 / model.state_std.numpy()
    tl = Path(args.tlogs)
    paths = [tl / "val_nominal.tlog", *sorted(tl.glob("fault_*.tlog")), *map(Path, args.extra)]
    flights = []
    for p in paths:
        flights.append((p.stem, flight_onset(p)[1], assemble_log(p, config.Config().state)))
    for name, over in VARIANTS.items():
        if args.only and name not in args.only:
            continue
        cfg = config.Config().replace("evolution", background=False, **over)
        t0 = time.perf_counter()
        print(f"{name}:")
        for stem, onset, series in flights:
            run = batch.run_twin(model, cfg, series, copy_model=False)
            _, X, _ = series.concat()
            ok = np.isfinite(run.y_hat[:, 0])
            E, T = ((X - run.y_hat) * inv)[ok][:, 4:10], run.t[ok]
            EH = run.error_h if run.error_h is not None else np.full(len(run.t), np.nan)
            sel = T >= onset if onset is not None else np.ones(len(T), bool)
            c = run.counters
            print(f"  {stem}: pose RMSE {np.sqrt(np.mean(E[sel] ** 2)):.4f}  triggers {c.get('triggers', 0)} "
                  f"accepted {c.get('accepted', 0)} rolled_back {c.get('rolled_back', 0)} "
                  f"reverted {c.get('reverted', 0)}  below gamma {c['time_below_s']:.0f} s  "
                  f"min C {np.nanmin(run.C):.3f}  max window 15-step error "
                  f"{np.nanmax(EH):.3f}", flush=True)
        print(f"  ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
