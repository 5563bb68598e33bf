"""The fit stage of training: fresh weights, z-scores, parameters, gate, metrics and error levels.

    metrics = fit(model, train, val, tcfg, rate_hz=...)       # arrays (n, N + 6) per segment
    metrics = fit(model, sample_train, sample_val, tcfg, windows=streamed)   # a fleet: see pipeline.py

Steps: seed, hold out validation data (the last ``val_fraction`` of each segment when none is given),
fresh weights, the model's z-scores (``Forecaster.fit_normalization``), its parameters - in closed form
for a model that solves itself (``solve``: DMDc's least squares, the fixed rules' nothing), else the one
gradient loop (loop.py) on ``windows`` (default: these arrays in memory) - then the residual gate
(gate.py), the metrics and the validation error levels the checkpoint carries in ``meta``. The arrays
given are what normalization, the gate and the metrics see; ``windows`` what the loop steps on (the same
data, or for a fleet every window while the arrays are a bounded sample of it).
"""

from __future__ import annotations

import time
from dataclasses import asdict
from typing import TYPE_CHECKING

import numpy as np
import torch

from mdk_mav import __version__, log
from mdk_mav.model.batches import as_arrays
from mdk_mav.settings.train import TrainConfig
from mdk_mav.training import loop
from mdk_mav.training.gate import fit_gate

if TYPE_CHECKING:
    from mdk_mav.model.forecaster import Forecaster

logger = log.get(__name__)


def split_by_time(segments: list[np.ndarray], fraction: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    """The last ``fraction`` of each segment (by time) held out; no window can straddle the cut."""
    train, val = [], []
    for X in segments:
        cut = int(round(len(X) * (1.0 - fraction)))
        if fraction > 0 and cut < len(X):
            val.append(X[cut:])
        train.append(X[:cut])
    return train, val


def seed_everything(seed: int, threads: int = 0) -> None:
    """Seed torch and numpy. The CPU kernels used here (Linear, LSTM/GRU, Adam) are deterministic for a
    fixed thread count, so no torch.use_deterministic_algorithms (importing it costs ~5 s of inductor)."""
    torch.manual_seed(seed)
    np.random.seed(seed % (2**32))
    if threads:
        torch.set_num_threads(threads)


def fit(model: Forecaster, train_segments, val_segments=None, tcfg: TrainConfig | None = None,
        progress: bool = True, rate_hz: float | None = None, level_horizons=None,
        windows: loop.Windows | None = None, resume=None, fingerprint: str = "") -> dict:
    """Fit ``model`` from scratch (module docstring); returns the metrics, also stored in ``model.meta``.
    The validation error levels credibility scales by are stored there too: one-step, and multi-step for
    each horizon in ``level_horizons`` (default credibility's DEFAULT_LEVEL_HORIZONS)."""
    from mdk_mav.credibility import scales as credibility  # credibility's scales: it imports no model code

    tcfg = tcfg or TrainConfig()
    seed_everything(tcfg.seed, tcfg.threads)
    train = [model.check_states(X) for X in as_arrays(train_segments, model.dim)]
    val = [model.check_states(X) for X in as_arrays(val_segments, model.dim)]
    if not val:
        train, val = split_by_time(train, tcfg.val_fraction)
    train = [X for X in train if len(X) > model.history + 1]
    val = [X for X in val if len(X) > model.history + 1]
    if not train:
        raise ValueError(f"no training segment is longer than the model history ({model.history} samples)")
    t0 = time.perf_counter()
    model.reset_parameters()
    model.gate.fill_(1.0)
    if rate_hz:
        model.sample_dt.fill_(1.0 / float(rate_hz))
    model.fit_normalization(train)
    solve = getattr(model, "solve", None)
    if solve is not None:  # closed form (DMDc) or nothing to fit (persistence, constant velocity)
        info = solve(train, val, tcfg)
    else:
        if windows is None:
            windows = loop.Windows.of_segments(train, val)
        info = loop.train(model, windows, tcfg, progress, resume, fingerprint)
    model.eval()
    if tcfg.gate != "off" and val:
        info["gate"] = fit_gate(model, val, rate_hz)
    metrics = {"train": model.evaluate(train), "val": model.evaluate(val) if val else None}
    metrics.update(info)
    metrics["fit_seconds"] = time.perf_counter() - t0
    model.meta.update({
        "kind": model.kind,
        "mdk_mav_version": __version__,
        "model_config": asdict(model.mcfg),
        "train_config": asdict(tcfg),
        "metrics": metrics,
        "val_error_level": model.error_level(val if val else train),
        "n_train_samples": int(sum(len(X) for X in train)),
        "n_val_samples": int(sum(len(X) for X in val)),
    })
    if rate_hz is not None:
        model.meta["rate_hz"] = float(rate_hz)
    horizons = credibility.DEFAULT_LEVEL_HORIZONS if level_horizons is None else level_horizons
    for horizon in sorted({int(n) for n in horizons if int(n) > 1}):
        try:
            credibility.store_horizon_level(model, val if val else train, horizon)
        except ValueError:  # every segment shorter than history + horizon: the twin then runs one-step only
            logger.warning("no_horizon_level", horizon=horizon,
                           reason="segments shorter than history + horizon")
    return metrics
