"""What the credibility's scales are made of, read from the model: its z-score (``inverse_std``), its
one-step validation error level (meta["val_error_level"], ``error_levels``) and its H-step one
(``horizon_predictions``, ``horizon_error_level``, stored by ``store_horizon_level``); then
``scales_from_model``: everything a CredibilityMeter needs from a model and the credibility config.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np

from mdk_mav import layout
from mdk_mav.credibility import noise
from mdk_mav.credibility.formulas import (
    channel_indices,
    horizon_error_channels,
)
from mdk_mav.credibility.terms import horizon_predictions, inverse_std
from mdk_mav.errors import CheckpointError, ConfigError
from mdk_mav.settings.credibility import CredibilityConfig


def _mean(stats: Any) -> float | None:
    try:
        v = float(stats["mean"])
    except (KeyError, TypeError, ValueError):
        return None
    return v if math.isfinite(v) and v > 0 else None


def error_levels(meta: dict, channels: str) -> tuple[float, float]:
    """(mean val ||y - y_hat||, mean val ||dy||) in normalized units from a model's meta.

    Reads meta["val_error_level"] as Forecaster.fit writes it ({"pose": {...}, "dy_pose": {...}, ...});
    meta["val_error"] is accepted as an alias.
    """
    lv = meta.get("val_error_level") or meta.get("val_error") or {}
    err = _mean(lv.get(channels)) if isinstance(lv, dict) else None
    dy = _mean(lv.get("dy_" + channels)) if isinstance(lv, dict) else None
    if err is None or dy is None:
        raise CheckpointError(
            f"model: meta has no validation error level for channels {channels!r} "
            "(meta['val_error_level']); retrain it or set credibility.error_scale and seq_scale to numbers"
        )
    return err, dy


# ------------------------------------------------------------------------------- horizon (multi-step) error

HORIZON_META_KEY = "val_horizon_error_level"
DEFAULT_LEVEL_HORIZONS = (15,)  # H-step levels Forecaster.fit stores (the default credibility.horizon)


def horizon_error_level(model: Any, segments: Any, horizon: int) -> dict:
    """The model's H-step error level on (validation) segments: mean/p95/p99 over samples of
    ||normalize(y) - normalize(y_hat_H)|| (Euclidean, state z-scores) on the pose and on all channels,
    y_hat_H from ``horizon_predictions`` - the counterpart of meta["val_error_level"] for credibility.horizon.

    ``segments``: arrays (n, D) or objects with ``.X`` (state Segments).
    """
    n_motors = getattr(model, "n_motors", 4)
    pose, pos = layout.pose(n_motors), layout.position(n_motors)
    e_pose, e_all, e_pos = [], [], []
    for seg in segments:
        X = np.asarray(getattr(seg, "X", seg), dtype=float)
        Y = horizon_predictions(model, X, horizon)
        ok = np.all(np.isfinite(Y), axis=1)
        if not ok.any():
            continue
        E = np.asarray(model.normalize(X[ok]), dtype=float) - np.asarray(model.normalize(Y[ok]), dtype=float)
        e_pose.append(np.linalg.norm(E[:, list(range(pose.start, pose.stop))], axis=1))
        e_all.append(np.linalg.norm(E, axis=1))
        e_pos.append(np.linalg.norm(E[:, list(range(pos.start, pos.stop))], axis=1))
    if not e_all:
        raise ValueError(f"no segment is longer than history + horizon ({model.history} + {horizon} samples)")

    def stats(parts: list[np.ndarray]) -> dict:
        v = np.concatenate(parts)
        p95, p99 = np.percentile(v, [95, 99])
        return {"mean": float(v.mean()), "p95": float(p95), "p99": float(p99)}

    return {"pose": stats(e_pose), "all": stats(e_all), "position": stats(e_pos),
            "n": int(sum(len(v) for v in e_all)),
            "horizon": int(horizon), "units": "state z-score (Forecaster.normalize), Euclidean norm"}


def store_horizon_level(model: Any, segments: Any, horizon: int) -> dict:
    """Compute ``horizon_error_level`` and keep it in ``model.meta[HORIZON_META_KEY][str(H)]`` so that a
    checkpoint saved afterwards carries it (``credibility.horizon_error_scale: model`` reads it)."""
    lv = horizon_error_level(model, segments, horizon)
    meta = getattr(model, "meta", None)
    if meta is None:
        meta = model.meta = {}
    meta.setdefault(HORIZON_META_KEY, {})[str(int(horizon))] = lv
    return lv


def horizon_level(meta: dict, channels: str, horizon: int) -> float:
    """Mean validation H-step ||y - y_hat_H|| (normalized units) stored by ``store_horizon_level``;
    ``channels``: pose | all | position."""
    lv = (meta.get(HORIZON_META_KEY) or {}) if isinstance(meta, dict) else {}
    entry = lv.get(str(int(horizon))) if isinstance(lv, dict) else None
    v = _mean(entry.get(channels)) if isinstance(entry, dict) else None
    if v is None:
        raise CheckpointError(
            f"model: meta has no {horizon}-step validation error level for channels {channels!r} "
            f"(meta['{HORIZON_META_KEY}']['{horizon}']); set credibility.horizon_error_scale to a number "
            f"(bench/credibility_calibration.py --horizon {horizon} prints one) or store it with "
            "mdk_mav.credibility.scales.store_horizon_level"
        )
    return v


def _horizon_error_scale(model: Any, ccfg: CredibilityConfig) -> float:
    if ccfg.horizon_error_scale == "model":
        key = "position" if ccfg.horizon_channels == "position" else ccfg.channels
        return ccfg.horizon_error_k * horizon_level(getattr(model, "meta", {}) or {}, key, ccfg.horizon)
    return float(ccfg.horizon_error_scale)


# ---------------------------------------------------------------------------------- calibrated scales

CALIBRATION_META_KEY = "calibration"
# the credibility keys the raw window terms depend on: scales calibrated under other values do not apply
SIGNATURE_KEYS = ("window", "alpha", "channels", "min_motion", "seq_mode", "horizon", "horizon_mode",
                  "horizon_window", "horizon_channels", "ground_gate")


def signature(ccfg: CredibilityConfig) -> dict:
    return {k: getattr(ccfg, k) for k in SIGNATURE_KEYS}


def settle(model: Any, cfg: Any) -> Any:
    """``cfg`` with the credibility keys the model was calibrated under (its signature): model facts, which
    travel with the model and win over the config, so that its calibrated scales and CUSUM threshold
    apply. A key the config sets to a value other than both its default and the model's is refused (a
    ConfigError naming it and the fix); ``credibility.calibration: off`` (the paper preset) and an
    uncalibrated model leave the config as it is. `mdk-mav calibrate` recalibrates under the config's
    keys (it runs with calibration off and stores the new signature)."""
    cal = (getattr(model, "meta", None) or {}).get(CALIBRATION_META_KEY)
    ccfg = cfg.credibility
    if ccfg.calibration != "model" or not isinstance(cal, dict) or not isinstance(cal.get("signature"), dict):
        return cfg
    default = type(ccfg)()
    changes = {}
    for k in SIGNATURE_KEYS:
        if k not in cal["signature"]:
            continue
        mine, theirs = getattr(ccfg, k), cal["signature"][k]
        if mine == theirs:
            continue
        if mine != getattr(default, k):
            raise ConfigError(f"config: credibility.{k} {mine!r}: the model was calibrated with {theirs!r}, "
                              "a fact of the model (its scales and CUSUM threshold hold there only); drop "
                              "the key, or recalibrate the model under it (mdk-mav calibrate MODEL LOG... "
                              "with this config)")
        changes[k] = theirs
    return cfg.replace("credibility", **changes) if changes else cfg


def calibrated_scales(meta: dict, ccfg: CredibilityConfig, quiet: bool = False) -> dict | None:
    """The scales ``mdk-mav train`` / ``calibrate`` stored in meta["calibration"] when
    ``credibility.calibration`` is "model" and they were calibrated under this credibility config; None
    otherwise (then the k x validation-level scales apply; a mismatch is logged)."""
    cal = meta.get(CALIBRATION_META_KEY) if isinstance(meta, dict) else None
    if ccfg.calibration != "model" or not isinstance(cal, dict) or not isinstance(cal.get("scales"), dict):
        return None
    if cal.get("signature") != signature(ccfg):
        if quiet:
            return None
        from mdk_mav import log

        log.get(__name__).warning(
            "calibration_not_applied", reason="the checkpoint was calibrated under other credibility "
            "settings; run `mdk-mav calibrate` with this config", calibrated=cal.get("signature"))
        return None
    return cal["scales"]


# credibility.cusum_h "model" on a checkpoint without a calibrated h: 1.05 x the largest CUSUM (k 2) on the
# bundled model's nominal simulated time (bench/operator.py, 2026-12-16: h 6.86 in C's 25 x level units)
DEFAULT_CUSUM_H = 171.5


def calibrated_cusum(meta: dict, ccfg: CredibilityConfig) -> float | None:
    """The CUSUM threshold h `train` / `calibrate` stored (meta["calibration"]["detector"]["cusum"]) when it
    applies: calibration "model", the same credibility signature and the same reference k."""
    cal = meta.get(CALIBRATION_META_KEY) if isinstance(meta, dict) else None
    if ccfg.calibration != "model" or not isinstance(cal, dict) or cal.get("signature") != signature(ccfg):
        return None
    cu = (cal.get("detector") or {}).get("cusum")
    try:
        k, h = float(cu["k"]), float(cu["h"])
    except (KeyError, TypeError, ValueError):
        return None
    return h if math.isclose(k, float(ccfg.cusum_k)) and math.isfinite(h) and h > 0 else None


def cusum_params(model: Any, ccfg: CredibilityConfig) -> dict | None:
    """What the twin's CUSUM needs (``credibility.detector: cusum``): k, h, ``unit`` (the model's mean
    validation H-step error: the per-sample residual is divided by it) and ``source`` of h (config,
    calibration, default). None when the WARNING is the window detector's: detector window, no H-step
    term (horizon 1, replace mode) or a checkpoint without an H-step level."""
    if ccfg.detector != "cusum" or int(ccfg.horizon) <= 1 or ccfg.horizon_mode != "combined":
        return None
    try:
        unit = _horizon_error_scale(model, ccfg) / ccfg.horizon_error_k  # never calibrated: the val mean
    except CheckpointError:
        return None
    if ccfg.cusum_h != "model":
        h, source = float(ccfg.cusum_h), "config"
    else:
        h = calibrated_cusum(getattr(model, "meta", {}) or {}, ccfg)
        source = "calibration"
        if h is None:
            h, source = DEFAULT_CUSUM_H, "default"
    return {"k": float(ccfg.cusum_k), "h": float(h), "unit": float(unit), "source": source}


def noise_items(model: Any, ccfg: CredibilityConfig, n_motors: int) -> dict:
    """The meter's sensor-noise arguments (credibility/noise.py) from meta["envelope"]["noise"], the training
    noise level; {} when credibility.noise_floor is off or the checkpoint has no noise level (then the
    one-step Error term is the raw one, as before it was recorded; a checkpoint whose envelope was fitted
    without the model has no kappa / e2 either)."""
    env = (getattr(model, "meta", None) or {}).get("envelope")
    nz = env.get("noise") if isinstance(env, dict) else None
    if not ccfg.noise_floor or not isinstance(nz, dict) or ccfg.channels != "pose":  # e2 is the pose's
        return {}
    try:
        ref = np.asarray(nz["var"], dtype=float)
        rate = float(env["rate_hz"])
        kappa, e2 = float(nz["kappa"]), float(nz["e2"])
    except (KeyError, TypeError, ValueError):
        return {}
    pose = layout.pose(n_motors)
    if ref.shape != (layout.N_POSE,) or not np.all(np.isfinite(ref)) or not (kappa > 0 and e2 > 0):
        return {}
    window = noise.window_samples(rate, nz.get("window_s", noise.WINDOW_S))
    return {"noise": noise.NoiseMeter(ref, inverse_std(model)[pose] ** 2, window, kappa, e2,
                                      tuple(range(pose.start, pose.stop)))}


def scales_from_model(model: Any, ccfg: CredibilityConfig) -> dict:
    """Everything a CredibilityMeter needs from a model and the credibility config section.

    ``ccfg.horizon`` > 1 adds the H-step term (scale ``horizon_error_scale`` / ``horizon_error_k``):
    ``horizon_mode: combined`` keeps the one-step term too (``horizon_scale``, ``horizon_window`` for the
    meter), ``replace`` uses the H-step term alone (its scale is then the meter's ``error_scale``, and
    ``error_scale`` / ``error_k`` do not apply). S keeps the one-step scale either way.
    """
    n_motors = getattr(model, "n_motors", 4)
    channels = channel_indices(ccfg.channels, n_motors)
    inv = inverse_std(model)[list(channels)]
    horizon = int(ccfg.horizon)
    combined = horizon > 1 and ccfg.horizon_mode == "combined"
    need_one_step = horizon == 1 or combined
    need_model = (ccfg.error_scale == "model" and need_one_step) or ccfg.seq_scale == "model"
    err_lvl = dy_lvl = None
    if need_model:
        err_lvl, dy_lvl = error_levels(getattr(model, "meta", {}) or {}, ccfg.channels)
    if not need_one_step:
        error_scale = _horizon_error_scale(model, ccfg)
    elif ccfg.error_scale == "model":
        error_scale = ccfg.error_k * err_lvl
    else:
        error_scale = float(ccfg.error_scale)
    if ccfg.seq_scale == "model":
        ratio_lvl = err_lvl / max(dy_lvl, ccfg.min_motion, 1e-12)
        seq_scale = ccfg.seq_k * ratio_lvl
    else:
        seq_scale = float(ccfg.seq_scale)
    cal = calibrated_scales(getattr(model, "meta", {}) or {}, ccfg)
    if cal is not None:  # a number in the config still wins over the calibration
        if (ccfg.error_scale if need_one_step else ccfg.horizon_error_scale) == "model":
            error_scale = float(cal["error_scale"])
        if ccfg.seq_scale == "model":
            seq_scale = float(cal["seq_scale"])
    if not (error_scale > 0 and seq_scale > 0):
        raise ConfigError("config: credibility.error_scale / seq_scale: must be positive")
    extra: dict = {}
    if horizon > 1 and ccfg.horizon_channels != "same":
        extra["error_channels"] = horizon_error_channels(ccfg.channels, ccfg.horizon_channels, n_motors)
    if combined:
        try:
            extra["horizon_scale"] = _horizon_error_scale(model, ccfg)
        except CheckpointError:
            # An older checkpoint, or one trained on flights too short for H steps: the one-step term
            # still works, so run on it (Twin logs horizon_term_off) rather than refuse to start.
            return {**scales_from_model(model, dataclasses.replace(ccfg, horizon=1)), "horizon_missing": True}
        if cal is not None and cal.get("horizon_scale") and ccfg.horizon_error_scale == "model":
            extra["horizon_scale"] = float(cal["horizon_scale"])
        extra["horizon_window"] = int(ccfg.horizon_window) or int(ccfg.window)
        if not extra["horizon_scale"] > 0:
            raise ConfigError("config: credibility.horizon_error_scale: must be positive")
    extra.update(noise_items(model, ccfg, n_motors))
    if getattr(ccfg, "versus_prior", "off") != "off":
        extra.update(versus_prior=ccfg.versus_prior, prior_c=float(ccfg.prior_c))
    return {**extra,
        "window": ccfg.window,
        "alpha": ccfg.alpha,
        "error_scale": error_scale,
        "seq_scale": seq_scale,
        "channels": channels,
        "inv_std": inv,
        "min_motion": ccfg.min_motion,
        "mode": ccfg.seq_mode,
    }
