"""DMDc's ridge: nominal accuracy against off-envelope robustness (docs/MODEL.md).

    python3 bench/dmdc_ridge.py [--tlogs DIR] [--ridges 1e-6 1e-4 ...]

Fits DMDc (default model config) on DIR/train_nominal.tlog, validation DIR/val_nominal.tlog, for each
ridge (relative to the mean diagonal of the normal equations, ``DMDc.ridge``), and prints the one-step
pose RMSE (state z-scores, ``Forecaster.evaluate``) on val_nominal and on every DIR/fault_*.tlog.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--tlogs", default=str(ROOT / "tlogs"))
    ap.add_argument("--ridges", type=float, nargs="+", default=[1e-6, 1e-4, 1e-3, 1e-2, 3e-2, 1e-1, 3e-1])
    args = ap.parse_args()
    from mdk_mav import process

    process.configure("warning")
    import torch

    from mdk_mav.config import Config
    from mdk_mav.model.baselines import DMDc
    from mdk_mav.state.logs import assemble_log

    torch.set_num_threads(1)
    cfg = Config()
    tl = Path(args.tlogs)
    tr = assemble_log(tl / "train_nominal.tlog", cfg.state).segments
    va = assemble_log(tl / "val_nominal.tlog", cfg.state).segments
    faults = {p.stem: assemble_log(p, cfg.state).segments for p in sorted(tl.glob("fault_*.tlog"))}
    default = DMDc.ridge
    try:
        for ridge in args.ridges:
            DMDc.ridge = ridge
            f = DMDc(cfg.model)
            from mdk_mav.training.fit import fit
            fit(f, tr, va, cfg.train, progress=False, level_horizons=())
            row = [f"val_nominal {f.evaluate(va)['rmse_pose']:.4f}"]
            row += [f"{n} {f.evaluate(s)['rmse_pose']:.4f}" for n, s in faults.items()]
            print(f"ridge {ridge:g}{' (default)' if ridge == default else ''}: " + "  ".join(row), flush=True)
    finally:
        DMDc.ridge = default
    return 0


if __name__ == "__main__":
    sys.exit(main())
