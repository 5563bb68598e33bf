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
    generic: str | None = None  # why the generic twin runs (no model of this vehicle), None: the model


def prepare(tlog: str | Path, cfg, model_path: str | Path | None = None, progress: bool = False,
            model=None, force_rate: bool = False, fallback: bool | None = None) -> Prepared:
    """Check the log, load the model (unless given), choose the grid (``state.checks.grid_rate``: the one
    rule replay and the daemon share - the model's own grid, or refused; ``force_rate`` runs it anyway
    with a loud warning) and assemble the log on it. Without a model (neither ``model_path`` nor
    ``model``; ``fallback`` True says so for a bundled model handed in, as the fleet's workers do), a log
    the bundled model refuses (its grid rate or frame) runs the generic twin instead, at the log's own rate
    and frame (offline/warmup.py; ``Prepared.generic`` says why); a model that was named keeps its refusal,
    and so does ``force_rate`` (it runs the bundled model anyway)."""
    from mdk_mav.credibility.scales import settle
    from mdk_mav.offline.warmup import fallback_reason
    from mdk_mav.sources.inputs import check_file
    from mdk_mav.state.checks import grid_rate, model_rate
    from mdk_mav.state.logs import plan_log

    path = check_file(tlog)
    bundled = (model is None and not model_path if fallback is None else bool(fallback)) and not force_rate
    if model is None:
        model, model_path = load_model(model_path)
    given = cfg
    cfg = settle(model, cfg)  # the model's credibility facts win; a config that contradicts them: one line
    t0 = time.perf_counter()
    plan = plan_log(path, cfg.state)  # any format, by content (plan["format"])
    warnings: list[str] = []
    streams = [r for r in (plan.get("stream_rates") or {}).values() if r]
    slowest = min(streams) if streams else plan.get("rate_hz")
    why = fallback_reason(model, (plan.get("frame") or {}).get("motors"), slowest, cfg) if bundled else None
    if why is not None:
        return _generic(path, given, plan, slowest, why, progress, t0)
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
    series = _assemble(path, cfg, plan, progress)
    t_parse = time.perf_counter() - t0
    try:
        check_frame(model, path, model_path, series, cfg)
    except MdkError:
        if not bundled:
            raise
        n, _ = series_motors(series, cfg)  # the plan did not know the frame, the assembly does
        why = fallback_reason(model, n, None, cfg) or f"the bundled model does not fit this log's {n} motors"
        return _generic(path, given, plan, slowest, why, progress, t0, series)
    line = vehicle_frame_error(model, series)
    if line is not None:  # another frame class / type than the model's (state/identity.py)
        if bundled:
            return _generic(path, given, plan, slowest, f"the bundled model's {line}", progress, t0, series)
        from mdk_mav.errors import CheckpointError

        raise CheckpointError(f"{path}: {line} (model {model_path}): train a model on this vehicle's flights "
                              "(mdk-mav train LOG -o model.pt)")
    if all(len(s) <= model.history for s in series.segments):
        raise InputError(f"{path}: no segment longer than the model's history ({model.history} samples)")
    return Prepared(path, cfg, model, Path(model_path) if model_path else None, series, plan,
                    list(series.warnings) + warnings, {"parse_assemble": t_parse}, rates)


def _assemble(path: Path, cfg, plan: dict, progress: bool):
    from mdk_mav.state.logs import assemble_log

    try:
        return assemble_log(path, cfg.state, progress=progress)
    except MdkError:
        raise
    except Exception as e:  # a decoder surprise on a damaged file is still the file's problem
        raise InputError(f"{path}: cannot read as a {plan.get('format', 'MAVLink')} log "
                         f"({type(e).__name__}: {e})") from None


def _generic(path: Path, cfg, plan: dict, slowest, why: str, progress: bool, t0: float,
             series=None) -> Prepared:
    """The generic twin on this log (offline/warmup.py): the log's own grid (``state.rate_hz`` auto: its
    slowest stream, capped at state.max_rate_hz) and frame, evolution off."""
    from mdk_mav import log
    from mdk_mav.offline.warmup import generic_for
    from mdk_mav.state.checks import grid_rate

    cfg = cfg.replace("evolution", enabled=False)
    if series is None:
        rate, _ = grid_rate(cfg.state.rate_hz, None, slowest, fallback=plan.get("rate_hz"))
        if rate is not None and rate != plan.get("rate_hz"):
            cfg = cfg.replace("state", rate_hz=float(rate))
        series = _assemble(path, cfg, plan, progress)
    t_parse = time.perf_counter() - t0
    model = generic_for(series, cfg)
    if all(len(s) <= model.history for s in series.segments):
        raise InputError(f"{path}: no segment longer than the generic twin's history ({model.history} "
                         "samples)")
    model.meta["generic"]["why"] = why
    log.get(__name__).info("generic_twin", why=why, rate_hz=series.rate_hz, levels=model.meta["generic"]
                           ["levels_from"])
    rates = {"grid_hz": float(series.rate_hz), "model_hz": None,
             "slowest_stream_hz": round(slowest, 3) if slowest else None, "resampled": False, "forced": False}
    return Prepared(path, cfg, model, None, series, plan, list(series.warnings), {"parse_assemble": t_parse},
                    rates, generic=why)


def vehicle_frame_error(model, series) -> str | None:
    """The frame difference between the vehicle the model was trained on (``meta["vehicle"]``) and the log's
    (state/identity.py compare: motors, frame class or type), as one line; None when none or unknown."""
    from mdk_mav.state.identity import compare

    known = (getattr(model, "meta", None) or {}).get("vehicle")
    if not known:
        return None
    err = [d for d in compare(known, getattr(series, "vehicle", None) or {}) if d.level == "error"]
    return err[0].text if err else None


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
