"""Offline training: telemetry logs -> assembled segments -> a fitted forecaster + a comparison report.

``train_files`` is what ``mdk-mav train`` runs; ``train_segments`` is the same on arrays (tests, bench).
The report compares the model with persistence and constant velocity on the *same* validation rows
(every model starts predicting at the longest history among them) in the *same* units (the trained
model's state z-scores), one step ahead and over a 0.5 s rollout, and says so plainly when the model
loses to either (``report["vs_baselines"]``, also in the checkpoint's ``meta["vs_baselines"]`` and
``meta["metrics"]["beats_baselines"]``): such a twin cannot tell a fault from a manoeuvre.
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path

import numpy as np

from mdk_mav import __version__, layout, log
from mdk_mav.config import Config
from mdk_mav.errors import InputError
from mdk_mav.twin import checkpoint
from mdk_mav.twin import features as ft
from mdk_mav.twin.fit import as_arrays, seed_everything, split_by_time
from mdk_mav.twin.forecaster import Forecaster
from mdk_mav.twin.metrics import BASELINE_LABELS, compare, versus_baselines

logger = log.get(__name__)

ROLLOUT_S = 0.5


def build(cfg: Config, kind: str | None = None, n_motors: int = 4) -> Forecaster:
    """A fresh model of ``kind`` (default model.kind) for a frame of ``n_motors`` motors."""
    mcfg = dataclasses.replace(cfg.model, kind=kind or cfg.model.kind)
    return checkpoint.build(mcfg, n_motors)


def data_motors(segments) -> int | None:
    """Motors of the frame the segments come from (mdk_mav.layout: N motors + 6 pose channels), None for
    no data; an InputError when they mix frames (one model is built for one frame)."""
    dims = {int(X.shape[1]) for X in as_arrays_any(segments)}
    if len(dims) > 1:
        have = ", ".join(str(d - layout.N_POSE) for d in sorted(dims))
        raise InputError(f"training data mixes frames ({have} motors): train one model per frame")
    return dims.pop() - layout.N_POSE if dims else None


def as_arrays_any(segments) -> list:
    """Segment arrays of any width (as_arrays checks one frame)."""
    if segments is None:
        return []
    if hasattr(segments, "segments"):
        segments = segments.segments
    if isinstance(segments, np.ndarray):
        segments = [segments]
    return [np.asarray(getattr(s, "X", s)) for s in segments]


def baselines_like(model: Forecaster, train_segments) -> dict[str, Forecaster]:
    """Persistence and constant velocity fitted (normalization only) on the same training data."""
    from mdk_mav.twin.baselines import ConstVel, Persistence

    out = {}
    for cls in (Persistence, ConstVel):
        b = cls(dataclasses.replace(model.mcfg, kind=cls.kind), n_motors=model.n_motors)
        b.fit_normalization(as_arrays(train_segments, model.dim))
        b.eval()
        out[cls.kind] = b
    return out


def train_segments(model: Forecaster, train, val, cfg: Config, rate_hz: float, progress: bool = True) -> dict:
    """Fit ``model`` on segments; returns the report (metrics + baseline comparison), also put in meta.
    A model built for another frame than the data's refuses it (one line naming the fix)."""
    for part in (train, val):
        n = data_motors(part)
        if n is not None:
            checkpoint.check_frame(model, n, data="the training data")
    tr = as_arrays(train, model.dim)
    va = as_arrays(val, model.dim)
    if not va:
        tr, va = split_by_time(tr, cfg.train.val_fraction)
    long_enough = [X for X in tr if len(X) > model.history + 1]
    if not long_enough:
        n = max((len(X) for X in tr), default=0)
        raise InputError(
            f"training data too short: the longest segment has {n} samples, "
            f"the {model.kind} model needs more than {model.history + 1}"
        )
    from mdk_mav.twin.credibility import DEFAULT_LEVEL_HORIZONS

    metrics = model.fit(tr, va, cfg.train, progress=progress, rate_hz=rate_hz,
                        level_horizons=(*DEFAULT_LEVEL_HORIZONS, cfg.credibility.horizon))
    horizon = ft.horizon_samples(ROLLOUT_S, rate_hz)
    eval_on = va if any(len(X) > model.history + 1 for X in va) else tr
    table = compare({model.kind: model, **baselines_like(model, tr)}, eval_on, horizon, ref=model)
    report = {
        "kind": model.kind,
        "n_motors": model.n_motors,
        "formulation": model.mcfg.formulation,
        "rate_hz": rate_hz,
        "rollout_s": ROLLOUT_S,
        "evaluated_on": "val" if eval_on is va else "train",
        "comparison": table,
        "train": metrics["train"],
        "val": metrics["val"],
        "epochs_run": metrics.get("epochs_run"),
        "fit_seconds": metrics.get("fit_seconds"),
    }
    verdict = versus_baselines(table, model.kind, ROLLOUT_S)
    report["vs_baselines"] = verdict
    model.meta["comparison"] = table
    model.meta["vs_baselines"] = verdict
    model.meta["metrics"]["beats_baselines"] = verdict["ok"]
    model.meta["rate_hz"] = float(rate_hz)
    model.meta["n_motors"] = int(model.n_motors)  # also the checkpoint's "n_motors" key (what load reads)
    return report


def _assemble(paths, cfg: Config, rate_hz: float | None, progress: bool):
    from mdk_mav.state.logs import assemble_log

    scfg = cfg.state if rate_hz is None else dataclasses.replace(cfg.state, rate_hz=float(rate_hz))
    progress = progress and sys.stderr.isatty()  # no progress bars into logs or pipes
    out = []
    for p in paths:
        s = assemble_log(p, scfg, progress=progress)  # any format, by content
        if not s.segments:
            raise InputError(f"{p}: no usable state samples (see `mdk-mav inspect {p}`)")
        out.append(s)
    return out


def train_files(paths: list[str], cfg: Config, kind: str | None = None, val_paths: list[str] | None = None,
                progress: bool = True) -> tuple[Forecaster, dict]:
    """Assemble the logs (all on the grid rate of the first), train, return (model, report).

    Every file after the first is assembled at the first file's rate so that one model sees one grid.
    """
    from mdk_mav.sources.tlog import check_file

    for p in list(paths) + list(val_paths or []):
        check_file(p)  # missing, a directory, a FIFO, a device: one line before any long work
    first = _assemble(paths[:1], cfg, None, progress)[0]
    rate = first.rate_hz
    series = [first] + _assemble(paths[1:], cfg, rate, progress)
    vseries = _assemble(val_paths or [], cfg, rate, progress)
    train_segs = [s for x in series for s in x.segments]
    n_motors = data_motors(train_segs + [s for x in vseries for s in x.segments])
    seed_everything(cfg.train.seed, cfg.train.threads)
    model = build(cfg, kind, n_motors or 4)
    report = train_segments(model, train_segs, [s for x in vseries for s in x.segments], cfg, rate, progress)
    model.meta["data"] = {
        "train": [{"file": Path(p).name, "sha256": checkpoint.sha256_file(p)} for p in paths],
        "val": [{"file": Path(p).name, "sha256": checkpoint.sha256_file(p)} for p in (val_paths or [])],
        "position_source": sorted({s.position_source for s in series}),
        "warnings": [w for s in series + vseries for w in s.warnings][:20],
    }
    model.meta["mdk_mav_version"] = __version__
    return model, report


def format_report(report: dict) -> str:
    """Human-readable summary: model vs persistence vs constant velocity, one step and 0.5 s."""
    lines = []
    nan = float("nan")
    t, v = report.get("train") or {}, report.get("val") or {}
    lines.append(
        f"{report['kind']} ({report['formulation']}, {report.get('n_motors', 4)} motors) at "
        f"{report['rate_hz']:g} Hz, "
        f"{report.get('epochs_run')} epochs, {report.get('fit_seconds', 0):.1f} s"
    )
    lines.append(
        f"train RMSE (normalized): pose {t.get('rmse_pose', nan):.4f}  all {t.get('rmse_all', nan):.4f}"
    )
    if v:
        lines.append(
            f"val   RMSE (normalized): pose {v.get('rmse_pose', nan):.4f}  all {v.get('rmse_all', nan):.4f}"
        )
    horizon = next(iter(report["comparison"].values())).get("horizon")
    lines.append(f"on {report['evaluated_on']} data, same rows, model z-scores "
                 f"(1 step | {report['rollout_s']:g} s = {horizon} steps rollout):")
    hdr = ("model", "pose 1-step", "all 1-step", "pose 0.5s", "all 0.5s")
    lines.append(f"  {hdr[0]:12s} {hdr[1]:>12s} {hdr[2]:>11s} {hdr[3]:>10s} {hdr[4]:>9s}")
    for name, r in report["comparison"].items():
        lines.append(
            f"  {name:12s} {r.get('rmse_pose', nan):12.4f} {r.get('rmse_all', nan):11.4f} "
            f"{r.get('roll_rmse_pose', nan):10.4f} {r.get('roll_rmse_all', nan):9.4f}"
        )
    lines.extend(verdict_lines(report))
    return "\n".join(lines)


def verdict_lines(report: dict) -> list[str]:
    """The comparison's verdict in words: a WARNING line for one step and for the rollout if the model
    loses to a baseline there, what could not be compared, or that it beats both where compared."""
    v = report.get("vs_baselines")
    if not v:
        return []
    out = [f"WARNING: {line}" for line in v["worse"]]
    out += [f"not compared: {line}" for line in v["not_checked"]]
    if v["ok"] and v["checks"]:
        baselines = " and ".join(dict.fromkeys(BASELINE_LABELS[c["baseline"]] for c in v["checks"]))
        at = " and at ".join(dict.fromkeys(c["at"] for c in v["checks"]))
        out.append(f"{report['kind']} beats {baselines} (pose RMSE) at {at}")
    return out
