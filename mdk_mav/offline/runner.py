"""Run a recorded flight through the twin: the one loop replay and the benches share.

    prep = prepare(tlog, cfg, model_path)        # checked log + model, assembled on the model's grid
    evo, frozen = run_twins(prep)                # evolving and frozen Twin over every segment

``run_twin`` and its ``TwinRun`` are the twin's (mdk_mav/twin/batch.py); evolution is inline
(``evolution.background`` off): deterministic, and equal to stepping.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from mdk_mav.errors import InputError, MdkError
from mdk_mav.twin.batch import TwinRun, run_twin


def replay_config(cfg, gamma: float | None = None, window: int | None = None, no_evolve: bool = False):
    """The config with the command-line overrides (validated like YAML: a bad value is a one-line
    ConfigError naming the key). Offline runs evolve inline, never in a worker thread."""
    evo: dict = {"background": False}
    if gamma is not None:
        evo["gamma"] = gamma
    if no_evolve:
        evo["enabled"] = False
    cfg = cfg.replace("evolution", **evo)
    if window is not None:
        cfg = cfg.replace("credibility", window=window)
    return cfg


def load_model(model_path: str | Path | None = None):
    """(model, its path): ``model_path``, else the bundled model (a one-line error if it is missing)."""
    from mdk_mav.model import checkpoint

    path = Path(model_path) if model_path else checkpoint.default_model_path()
    if not model_path and not path.is_file():
        raise MdkError(f"no bundled model at {path}; pass --model CKPT (train one with `mdk-mav train`)")
    return checkpoint.load(path), path


@dataclass
class Prepared:
    path: Path
    cfg: Any  # the config actually used (grid rate and overrides applied)
    model: Any
    model_path: Path | None  # None: a model handed in by the caller
    series: Any  # StateSeries
    plan: dict  # the tlog pre-scan (sysid, stream rates)
    warnings: list[str] = field(default_factory=list)
    timing: dict = field(default_factory=dict)
    rates: dict = field(default_factory=dict)  # grid / model / slowest stream Hz, resampled, forced


def prepare(tlog: str | Path, cfg, model_path: str | Path | None = None, progress: bool = False,
            model=None, force_rate: bool = False) -> Prepared:
    """Check the log, load the model (unless given), choose the grid (``state.checks.grid_rate``: the one
    rule replay and the daemon share - the model's own grid, or refused; ``force_rate`` runs it anyway
    with a loud warning) and assemble the log on it."""
    from mdk_mav.credibility.scales import settle
    from mdk_mav.sources.inputs import check_file
    from mdk_mav.state.checks import grid_rate, model_rate
    from mdk_mav.state.logs import assemble_log, plan_log

    path = check_file(tlog)
    if model is None:
        model, model_path = load_model(model_path)
    cfg = settle(model, cfg)  # the model's credibility facts win; a config that contradicts them: one line
    t0 = time.perf_counter()
    plan = plan_log(path, cfg.state)  # any format, by content (plan["format"])
    warnings: list[str] = []
    streams = [r for r in (plan.get("stream_rates") or {}).values() if r]
    slowest = min(streams) if streams else plan.get("rate_hz")
    m_rate = model_rate(model)
    rate, warn = grid_rate(cfg.state.rate_hz, m_rate, slowest, force=force_rate, where=str(path))
    if warn:
        warnings.append(warn)
        from mdk_mav import log

        log.get(__name__).warning("rate_forced", message=warn)
    rates = {"grid_hz": rate, "model_hz": m_rate, "slowest_stream_hz": round(slowest, 3) if slowest else None,
             "resampled": bool(rate and slowest and slowest > rate * 1.01), "forced": warn is not None}
    if rate is not None and rate != plan.get("rate_hz"):
        cfg = cfg.replace("state", rate_hz=float(rate))
    try:
        series = assemble_log(path, cfg.state, progress=progress)
    except MdkError:
        raise
    except Exception as e:  # a decoder surprise on a damaged file is still the file's problem
        raise InputError(f"{path}: cannot read as a {plan.get('format', 'MAVLink')} log "
                         f"({type(e).__name__}: {e})") from None
    t_parse = time.perf_counter() - t0
    check_frame(model, path, model_path, series, cfg)
    if all(len(s) <= model.history for s in series.segments):
        raise InputError(f"{path}: no segment longer than the model's history ({model.history} samples)")
    return Prepared(path, cfg, model, Path(model_path) if model_path else None, series, plan,
                    list(series.warnings) + warnings, {"parse_assemble": t_parse}, rates)


def series_motors(series, cfg) -> tuple[int | None, list | None]:
    """(motors in the assembled states, the servo channels they came from when known); (None, None) for a
    series without samples."""
    seg = next((s for s in series.segments if len(s)), None)
    if seg is None:
        return None, None
    n = int(np.shape(seg.X)[1]) - 6  # mdk_mav.layout: N motors + the six pose channels
    ch = getattr(series, "motor_channels", None) or cfg.state.motor_channels
    return n, (list(ch) if not isinstance(ch, str) and len(ch) == n else None)


def check_frame(model, path: Path, model_path, series, cfg) -> None:
    """A model built for another frame than the log's refuses it: one line naming the fix (exit 2)."""
    from mdk_mav.model import checkpoint

    n, channels = series_motors(series, cfg)
    if n is not None:
        name = str(model_path) if model_path else ""
        src = getattr(series, "motors_from", "")
        if src and src != "state.motor_channels":  # auto: say what declared N, not the channel list
            checkpoint.check_frame(model, n, name, f"the log's vehicle ({src})", None, str(path))
        checkpoint.check_frame(model, n, name, "the log", channels, str(path))




def run_twins(prep: Prepared, progress: bool = False) -> tuple[TwinRun, TwinRun]:
    """(evolving, frozen) on the same samples. With evolution disabled both are the same frozen run."""
    frozen_cfg = prep.cfg.replace("evolution", enabled=False)
    frozen = run_twin(prep.model, frozen_cfg, prep.series, progress, "twin (frozen)")
    prep.timing["twin_frozen"] = frozen.seconds
    if not prep.cfg.evolution.enabled:
        prep.timing["twin_evolving"] = 0.0
        return frozen, frozen
    evolving = run_twin(prep.model, prep.cfg, prep.series, progress, "twin (evolving)")
    prep.timing["twin_evolving"] = evolving.seconds
    return evolving, frozen
