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
from mdk_mav.config import Config, ModelConfig
from mdk_mav.errors import InputError
from mdk_mav.twin import checkpoint, envelope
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
    model.meta["envelope"] = envelope.fit(tr + va, rate_hz, model=model, probe=va)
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


def airborne_parts(series, cfg: Config) -> tuple[list, dict]:
    """The flight's nominal airborne stretches as Segments (train.airborne_only; mdk_mav.state.segments),
    and the sample counts by label. With airborne_only off every segment is kept whole."""
    from mdk_mav.state import segments as sg
    from mdk_mav.state.series import Segment

    spans, counts = airborne_spans(series, cfg)
    parts = [Segment(series.segments[i].t[a:b], series.segments[i].X[a:b]) for i, a, b in spans]
    counts["margin"] = counts[sg.AIRBORNE] - sum(len(p) for p in parts)  # airborne, cut by the look-back
    return parts, counts


def airborne_spans(series, cfg: Config) -> tuple[list[tuple[int, int, int]], dict]:
    """``airborne_parts`` as (segment index, start, end) spans (the fleet stream's pieces, twin/fleet.py)
    and the sample counts by label."""
    from mdk_mav.state import segments as sg

    ccfg = cfg.credibility
    gate = sg.AirborneGate(ccfg.ground_idle, ccfg.ground_height_m, ccfg.max_tilt_deg, ccfg.max_speed_m_s,
                           ccfg.jump_hold_s, enabled=cfg.train.airborne_only)
    labels = sg.label_series(series.segments, gate)
    spans = []
    for i, lab in enumerate(labels):
        keep = sg.training_mask(lab, series.rate_hz, cfg.train.exclude_margin_s if cfg.train.airborne_only
                                else 0.0)
        spans += [(i, a, b) for a, b in sg.runs(keep)]
    return spans, sg.count(labels)


def pick_val_flights(names: list[str], fraction: float, seed: int) -> list[int]:
    """Indices of the flights held out whole for validation: round(fraction * n), at least 1 and leaving
    at least 1 to train on; drawn with ``seed`` from the flights sorted by name, so the choice does not
    depend on the order they were given in. Fewer than two flights: none (a time split is the fallback)."""
    n = len(names)
    if n < 2 or fraction <= 0:
        return []
    k = min(max(1, int(round(fraction * n))), n - 1)
    order = sorted(range(n), key=lambda i: (names[i], i))
    rng = np.random.default_rng(seed)
    return sorted(order[i] for i in rng.permutation(n)[:k])


def train_files(paths: list[str], cfg: Config, kind: str | None = None, val_paths: list[str] | None = None,
                progress: bool = True) -> tuple[Forecaster, dict]:
    """Assemble the logs (all on the grid rate of the first), train, return (model, report).

    Every file after the first is assembled at the first file's rate so that one model sees one grid.
    Only nominal airborne stretches are trained on (train.airborne_only). Validation is ``val_paths``
    when given, else whole flights held out (train.val_split "flights", two or more logs), else the last
    val_fraction of each flight (a time split, which leaks the flight's conditions into validation).
    """
    from mdk_mav.sources.tlog import check_file

    for p in list(paths) + list(val_paths or []):
        check_file(p)  # missing, a directory, a FIFO, a device: one line before any long work
    first = _assemble(paths[:1], cfg, None, progress)[0]
    rate = first.rate_hz
    series = [first] + _assemble(paths[1:], cfg, rate, progress)
    vseries = _assemble(val_paths or [], cfg, rate, progress)
    names = [str(p) for p in paths]
    held = [] if val_paths or cfg.train.val_split != "flights" else pick_val_flights(
        names, cfg.train.val_fraction, cfg.train.seed)
    if held:
        vseries, val_paths = [series[i] for i in held], [paths[i] for i in held]
        series, paths = ([x for i, x in enumerate(series) if i not in held],
                         [p for i, p in enumerate(paths) if i not in held])
    train_parts = [airborne_parts(x, cfg) for x in series]
    val_parts = [airborne_parts(x, cfg) for x in vseries]
    train_segs = [s for segs, _ in train_parts for s in segs]
    val_segs = [s for segs, _ in val_parts for s in segs]
    if not train_segs:
        raise InputError("no nominal airborne samples to train on in "
                         f"{', '.join(Path(p).name for p in paths)} (all on the ground, tipped or after "
                         "position jumps; see `mdk-mav inspect`, or set train.airborne_only: false)")
    n_motors = data_motors(train_segs + val_segs)
    seed_everything(cfg.train.seed, cfg.train.threads)
    model = build(cfg, kind, n_motors or 4)
    report = train_segments(model, train_segs, val_segs, cfg, rate, progress)
    split = "given" if (val_paths and not held) else ("flights" if held else "time")
    report["validation"] = {"split": split, "flights": [Path(p).name for p in (val_paths or [])]}
    report["excluded"] = {"train": _sum_counts(c for _, c in train_parts),
                          "val": _sum_counts(c for _, c in val_parts), "rate_hz": rate}
    if split == "time" and len(paths) >= 1:
        report.setdefault("notes", []).append(
            "validation is the last part of each training flight (one flight, or train.val_split time): it "
            "shares the flight's conditions, so it flatters the model; give two or more flights")
    from mdk_mav.offline.calibration import after_training

    f = cfg.train.val_fraction
    tails = [] if vseries else [(s.t[c:], s.X[c:]) for s in train_segs
                                for c in [int(round(len(s) * (1.0 - f)))] if f > 0 and c < len(s)]
    checkpoint.store_reference(model, val_segs or [X for _, X in tails])  # the daemon's trusted reference
    cal = after_training(model, cfg, vseries, [Path(p).name for p in (val_paths or [])], tails)
    if cal is not None:
        report["calibration"] = cal
    model.meta["validation"] = report["validation"]
    model.meta["excluded"] = report["excluded"]
    model.meta["data"] = {
        "train": [{"file": Path(p).name, "sha256": checkpoint.sha256_file(p)} for p in paths],
        "val": [{"file": Path(p).name, "sha256": checkpoint.sha256_file(p)} for p in (val_paths or [])],
        "position_source": sorted({s.position_source for s in series + vseries}),
        "warnings": [w for s in series + vseries for w in s.warnings][:20],
    }
    model.meta["mdk_mav_version"] = __version__
    return model, report


def _sum_counts(counts) -> dict:
    out: dict = {}
    for c in counts:
        for k, v in c.items():
            out[k] = out.get(k, 0) + int(v)
    return out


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
    val = report.get("validation")
    if val:
        what = {"flights": f"held-out flights {', '.join(val['flights'])}",
                "given": f"--val {', '.join(val['flights'])}",
                "time": "the last part of each flight (time split)"}[val["split"]]
        lines.append(f"validation: {what}")
    ex = report.get("excluded")
    if ex:
        from mdk_mav.state.segments import describe

        for part in ("train", "val"):
            c = {k: v for k, v in ex[part].items() if k != "margin"}
            if sum(c.values()):
                m = ex[part].get("margin", 0)
                more = f", {m / ex['rate_hz']:.1f} s before tip-overs/jumps" if m else ""
                lines.append(f"{part}: {describe(c, ex['rate_hz'])}{more}")
    if report.get("calibration"):
        from mdk_mav.offline.calibration import describe as describe_calibration

        lines += describe_calibration(report["calibration"])
    lines += [f"note: {n}" for n in report.get("notes", [])]
    return "\n".join(lines)


SLOW_LOG_HZ = 12.0  # logs on a grid this slow or slower: the defaults' delays (set for 30 Hz) span seconds


def verdict_lines(report: dict) -> list[str]:
    """The comparison's verdict in words: a WARNING line for one step and for the rollout if the model
    loses to a baseline there, what could not be compared, or that it beats both where compared."""
    v = report.get("vs_baselines")
    if not v:
        return []
    out = [f"WARNING: {line}" for line in v["worse"]]
    out += [f"not compared: {line}" for line in v["not_checked"]]
    slow = float(report.get("rate_hz") or 0) <= SLOW_LOG_HZ
    if v["worse"] and slow and report.get("kind") == "mdk" and report.get("taus") == list(ModelConfig().taus):
        out.append(f"hint: on logs at {report['rate_hz']:g} Hz, `-c configs/real_10hz.yaml` (recipe W: "
                   "delays for 10 Hz, docs/MODEL.md) trained an MDK that beats both baselines on held-out "
                   "real ArduCopter flights where these defaults lose")
    if v["ok"] and v["checks"]:
        baselines = " and ".join(dict.fromkeys(BASELINE_LABELS[c["baseline"]] for c in v["checks"]))
        at = " and at ".join(dict.fromkeys(c["at"] for c in v["checks"]))
        out.append(f"{report['kind']} beats {baselines} (pose RMSE) at {at}")
    return out
