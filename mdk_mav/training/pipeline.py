"""Training, one pipeline: files -> (cached) series -> airborne pieces -> windows -> one gradient loop -> gate
-> comparison with the baselines -> calibration on the held-out flights -> the checkpoint's meta.

    model, report = train_files(paths, cfg)                      # `mdk-mav train`
    model, report = train_files(paths, cfg, stream=True)         # `--stream`, and every torchrun rank
    report = train_segments(model, train, val, cfg, rate_hz)     # the same on arrays (tests, benches)

Streaming is a branch, not another trainer: the logs go through the segment cache and a process pool
(bad logs skipped), the loop steps on every window of the fleet one chunk at a time (at most
``train.chunk_samples`` samples), each torchrun rank on its share, with a resume file; the z-scores, the
gate, the metrics, the error levels and the comparison come from a bounded sample of the fleet (all of it
when it fits in one chunk - then the model is the in-memory one, bit for bit). Every train.* key means
the same either way.

The report compares the model with persistence and constant velocity on the *same* validation rows
(every model starts predicting at the longest history among them) in the *same* units (the trained
model's state z-scores), one step ahead and over a 0.5 s rollout, and says plainly when the model loses
to either (``report["vs_baselines"]``, also ``meta["vs_baselines"]``): such a twin cannot tell a fault
from a manoeuvre.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np

from mdk_mav import __version__, layout, log
from mdk_mav.config import Config
from mdk_mav.credibility import envelope
from mdk_mav.credibility.thrust import frame_geometry, frame_record
from mdk_mav.errors import InputError
from mdk_mav.model import checkpoint
from mdk_mav.model import features as ft
from mdk_mav.model.batches import as_arrays
from mdk_mav.model.forecaster import Forecaster
from mdk_mav.model.metrics import compare, versus_baselines
from mdk_mav.state.identity import identity_of
from mdk_mav.training import data, dataset, distributed, loop, response
from mdk_mav.training.fit import fit, seed_everything, split_by_time

logger = log.get(__name__)

ROLLOUT_S = 0.5
_RANK_KEYS = ("resumed_from_epoch", "rank_samples_trained", "rank_train_seconds")
NOTE_TIME_SPLIT = ("validation is the last part of each training flight (one flight, or train.val_split "
                   "time): it shares the flight's conditions, so it flatters the model; give two or more "
                   "flights")


def build(cfg: Config, kind: str | None = None, n_motors: int = 4) -> Forecaster:
    """A fresh model of ``kind`` (default model.kind) for a frame of ``n_motors`` motors."""
    mcfg = dataclasses.replace(cfg.model, kind=kind or cfg.model.kind)
    return checkpoint.build(mcfg, n_motors)


def data_motors(segments) -> int | None:
    """Motors of the frame the segments come from (N motors + 6 pose channels), None for no data; an
    InputError when they mix frames (one model is built for one frame)."""
    if hasattr(segments, "segments"):
        segments = segments.segments
    if isinstance(segments, np.ndarray):
        segments = [segments]
    dims = {int(np.asarray(getattr(s, "X", s)).shape[1]) for s in (segments or [])}
    dims = {d - layout.N_EXTRA if d - layout.N_EXTRA >= layout.MIN_MOTORS + layout.N_POSE else d
            for d in dims}  # rows may carry the 12 extras
    if len(dims) > 1:
        have = ", ".join(str(d - layout.N_POSE) for d in sorted(dims))
        raise InputError(f"training data mixes frames ({have} motors): train one model per frame")
    return dims.pop() - layout.N_POSE if dims else None


def baselines_like(model: Forecaster, train_segments) -> dict[str, Forecaster]:
    """Persistence and constant velocity fitted (normalization only) on the same training data."""
    from mdk_mav.model.baselines import ConstVel, Persistence

    out = {}
    for cls in (Persistence, ConstVel):
        b = cls(dataclasses.replace(model.mcfg, kind=cls.kind), n_motors=model.n_motors)
        b.fit_normalization(as_arrays(train_segments, model.dim))
        b.eval()
        out[cls.kind] = b
    return out


def train_segments(model: Forecaster, train, val, cfg: Config, rate_hz: float, progress: bool = True,
                   windows: loop.Windows | None = None, resume: Path | None = None,
                   fingerprint: str = "") -> dict:
    """Fit ``model`` on segments; returns the report (metrics + baseline comparison), also put in meta.
    ``windows``: what the gradient loop steps on when it is not these arrays (a streamed fleet). A model
    built for another frame than the data's refuses it (one line naming the fix)."""
    for part in (train, val):
        n = data_motors(part)
        if n is not None:
            checkpoint.check_frame(model, n, data="the training data")
    tr = as_arrays(train, model.dim)
    va = as_arrays(val, model.dim)
    if not va:
        tr, va = split_by_time(tr, cfg.train.val_fraction)
    if not any(len(X) > model.history + 1 for X in tr):
        n = max((len(X) for X in tr), default=0)
        raise InputError(
            f"training data too short: the longest segment has {n} samples, "
            f"the {model.kind} model needs more than {model.history + 1}"
        )
    from mdk_mav.credibility.scales import DEFAULT_LEVEL_HORIZONS

    metrics = fit(model, tr, va, cfg.train, progress=progress, rate_hz=rate_hz,
                  level_horizons=(*DEFAULT_LEVEL_HORIZONS, cfg.credibility.horizon), windows=windows,
                  resume=resume, fingerprint=fingerprint)
    horizon = ft.horizon_samples(ROLLOUT_S, rate_hz)
    eval_on = va if any(len(X) > model.history + 1 for X in va) else tr
    table = compare({model.kind: model, **baselines_like(model, tr)}, eval_on, horizon, ref=model)
    report = {
        "kind": model.kind,
        "n_motors": model.n_motors,
        "formulation": model.mcfg.formulation,
        "taus": list(model.mcfg.taus),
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
    # what the twin has seen (speeds, attitudes, motors, rate), so it can say when it is beyond it: the
    # training and the validation samples, on which C's scales are calibrated (docs/CREDIBILITY.md)
    states = [X[:, : model.dim] for X in tr + va]  # the envelope is the state's (rows may carry extras)
    model.meta["envelope"] = envelope.fit(states, rate_hz, model=model, probe=va)
    model.meta["n_motors"] = int(model.n_motors)  # also the checkpoint's "n_motors" key (what load reads)
    return report


def with_data_extras(cfg: Config, flights: data.Flights, say: bool = True) -> Config:
    """The config with model.extras cut to the groups every training log carries (the model records what
    it was trained with); one line naming what was left out and what the twin loses."""
    from mdk_mav.model.extras import train_groups

    keep, line = train_groups(cfg.model.extras, flights.train_entries,
                              [Path(p).name for p in flights.paths[: flights.n_train]])
    if line and say:
        logger.warning("train_extras_missing", text=line)
    return cfg if keep == list(cfg.model.extras) else cfg.replace("model", extras=keep)


def fingerprint(flights: data.Flights, cfg: Config, kind: str, n_motors: int) -> str:
    """What a resume file must match: the data (cache keys), the model and the training config."""
    keys = [e.key for e in flights.entries]
    ident = {"train": keys[: flights.n_train], "val": keys[flights.n_train :], "kind": kind,
             "n_motors": n_motors, "model": dataclasses.asdict(cfg.model), "mdk_mav": __version__,
             "train_cfg": {k: v for k, v in dataclasses.asdict(cfg.train).items()
                           if k not in ("threads", "jobs", "cache", "cache_dir")}}
    blob = json.dumps(ident, sort_keys=True, default=str).encode()
    return hashlib.blake2b(blob, digest_size=16).hexdigest()


def train_files(paths, cfg: Config, kind: str | None = None, val_paths=None, progress: bool = True,
                stream: bool = False, output: str | Path | None = None, fresh: bool = False,
                ctx: distributed.Context | None = None) -> tuple[Forecaster, dict]:
    """Train on logs (module docstring); returns (model, report). ``output``: the checkpoint to be written,
    whose ``.resume.pt`` a streamed run keeps (``fresh`` deletes it first)."""
    ctx = ctx or distributed.from_env()
    stream = stream or ctx.torchrun
    distributed.init(ctx)
    tcfg = cfg.train
    show = progress and ctx.is_main
    flights = data.load(paths, val_paths, cfg, stream, ctx, progress=show)
    n_motors = flights.n_motors()
    seed_everything(tcfg.seed, tcfg.threads)
    cfg = with_data_extras(cfg, flights, show or ctx.is_main)
    model = build(cfg, kind, n_motors)
    chunk = tcfg.chunk_samples if stream else 0
    parts = data.pieces(flights, cfg, model.history + tcfg.rollout_steps + 1, chunk)
    limit = chunk or max(1, sum(p.n for p in parts.train + parts.val))
    rows = bool(getattr(model, "n_extra", 0))  # a model that reads the extras trains on them
    tr_s = dataset.sample(flights.entries, parts.train, limit, tcfg.seed, rows)
    va_s = dataset.sample(flights.entries, parts.val, limit, tcfg.seed, rows)
    longer = [p for p in parts.train if p.n > model.history + 1]
    if stream and not longer:  # in memory, train_segments says it with the segment's length
        n = max((e.n_samples for e in flights.train_entries), default=0)
        raise InputError(f"training data too short: the longest log has {n} samples, "
                         f"the {model.kind} model needs more than {model.history + 1}")
    windows = loop.Windows(flights.entries, longer, [p for p in parts.val if p.n > model.history + 1],
                           chunk or None, ctx, val_segments=[X for X in va_s if len(X) > model.history + 1],
                           rows=rows)
    res, fp = None, ""
    if stream and output is not None:
        res, fp = distributed.resume_path(output), fingerprint(flights, cfg, model.kind, n_motors)
        if fresh and ctx.is_main:
            distributed.drop_resume(res)
        distributed.barrier()
    report = train_segments(model, tr_s, va_s, cfg, flights.rate_hz, show, windows, res, fp)
    ran = {k: model.meta["metrics"].pop(k, None) for k in _RANK_KEYS}  # the fleet line's, not the model's
    # held-out samples the daemon's poisoning guard scores an evolution on: trusted, unlike a link's
    checkpoint.store_reference(model, va_s)
    report["validation"] = {"split": flights.split, "flights": flights.val_names}
    report["excluded"] = parts.excluded
    if flights.split == "time":
        report.setdefault("notes", []).append(NOTE_TIME_SPLIT)
    model.meta["frame"] = frame_record(n_motors, [getattr(e, "series", e) for e in flights.entries])
    first = flights.entries[0]  # its vehicle (state/identity.py) is the model's: replay, the daemon compare
    model.meta["vehicle"] = identity_of(getattr(first, "series", None) or first.meta.get("vehicle") or {})
    probe = max((X for X in va_s if len(X) > model.history + 1), key=len, default=None)
    if probe is not None:  # does it respond to its motors as the vehicle does (training/response.py)
        resp = response.motor_response(model, probe, frame_geometry(model.meta["frame"], n_motors))
        report["motor_response"] = model.meta["motor_response"] = resp
    _calibrate(model, cfg, flights, parts, limit, report)
    model.meta["validation"] = report["validation"]
    model.meta["excluded"] = report["excluded"]
    model.meta["data"] = data.provenance(flights)
    model.meta["mdk_mav_version"] = __version__
    if stream:
        report["fleet"] = {**flights.fleet, "world_size": ctx.world,
                           "train_samples": int(sum(p.n for p in longer)),
                           "chunks": len(dataset.chunks(longer, tcfg.chunk_samples, tcfg.seed, 0)), **ran}
        report["fleet"].pop("skipped_val", None)
        model.meta["world_size"] = ctx.world
        model.meta["fleet"] = {**report["fleet"], "skipped": report["fleet"]["skipped"][:20]}
    return model, report


def _calibrate(model, cfg: Config, flights: data.Flights, parts: data.Parts, limit: int,
               report: dict) -> None:
    """The credibility scales and the CUSUM's h, on the whole held-out flights (loaded one at a time as
    the replay reaches them), else on the time split's tails (at most one chunk of them)."""
    from mdk_mav.training.calibrate import after_training

    series = (e.load_series() for e in flights.val_entries) if flights.val_entries else []
    tails = []
    if flights.split == "time":
        tails = data.tails(flights, (dataset.chunks(parts.val, limit, cfg.train.seed, epoch=-1) or [[]])[0])
    cal = after_training(model, cfg, series, flights.val_names, tails)
    if cal is not None:
        report["calibration"] = cal
