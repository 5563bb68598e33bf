"""The ``credibility`` section: C(t), its scales, the ground gate, the calibration and the
detectors (mdk_mav/credibility/, docs/CREDIBILITY.md).

Declared here, beside the code that reads it; mdk_mav/config.py composes it into ``Config``.
"""

from __future__ import annotations

from dataclasses import dataclass

from mdk_mav.settings.base import _f


@dataclass
class CredibilityConfig:
    window: int = _f(80, min=2)
    alpha: float = _f(0.5, min=0.0, max=1.0)
    channels: str = _f("pose", choices=("pose", "all"), research=True)
    error_scale: float | str = _f("model")  # "model" = the twin's validation error level stored with it
    min_motion: float = _f(1e-3, min=0.0)
    # calibrated on the simulated flights, docs/CREDIBILITY.md
    error_k: float = _f(12.0, min=1e-6)  # error_scale "model" = error_k * mean validation ||y - y_hat||
    seq_scale: float | str = _f("model")  # S = 1 - R / seq_scale; "model" = seq_k * validation R level
    seq_k: float = _f(15.0, min=1e-6)
    # dy_hat(t) = y_hat(t) - y(t-1) ("increment") or y_hat(t) - y_hat(t-1) ("trend")
    seq_mode: str = _f("increment", choices=("increment", "trend"), research=True)
    # Horizon term (docs/CREDIBILITY.md, beyond the paper): the H-step rollout prediction made at t-H.
    # combined = Error term max(one-step / error_scale, H-step / horizon_error_scale); replace = H-step only;
    # horizon 1 = the paper's one-step Error only.
    horizon: int = _f(15, min=1, max=1000)
    horizon_mode: str = _f("combined", choices=("combined", "replace"), research=True)
    horizon_window: int = _f(30, min=0)  # samples the H-step error is averaged over (combined); 0 = window
    horizon_error_scale: float | str = _f("model")  # "model" = horizon_error_k * meta's H-step val level
    horizon_error_k: float = _f(25.0, min=1e-6)  # calibrated for horizon 15, position (docs/CREDIBILITY.md)
    # the H-step Error over x y z ("position") or the same channels as the one-step one ("same")
    horizon_channels: str = _f("position", choices=("position", "same"), research=True)
    # Ground gate: no scoring (and so no evolution) on the ground, at touchdown or take-off, where ground
    # contact is outside the twin's dynamics. On ground = every motor output <= ground_idle (scaled 0..1:
    # disarmed or spinning down) or less than ground_height_m above where the motors last were idle.
    ground_gate: bool = _f(True, research=True)
    # 0.12: above the armed spin of ArduCopter (MOT_SPIN_ARM 0.10 today; 0.06 on the 3.3-era Erle logs) and
    # the simulator (0.08), so a vehicle armed on the pad counts as idle; hover is 0.3-0.6
    ground_idle: float = _f(0.12, min=-1.0, max=1.0)
    ground_height_m: float = _f(0.5, min=0.0)
    # ... and (mdk_mav.state.segments) tipped past max_tilt_deg with the motors running, until they idle;
    # or within jump_hold_s of the position moving faster than max_speed_m_s (an EKF reset, a GPS glitch)
    max_tilt_deg: float = _f(60.0, min=1.0, max=180.0)
    max_speed_m_s: float = _f(30.0, min=0.1)
    jump_hold_s: float = _f(1.0, min=0.0)
    # Calibration (docs/CREDIBILITY.md): `mdk-mav train` replays the twin over its held-out flights and
    # `mdk-mav calibrate` over more nominal flights, and stores in the checkpoint the scales (error_k,
    # seq_k, horizon_error_k x one factor) at which the alert policy's false WARNINGs stay within
    # false_alarms_per_hour of airborne time, times calibration_margin. "model" = use them where a scale
    # is "model"; "off" = k x the validation level (the paper preset).
    calibration: str = _f("model", choices=("model", "off"), research=True)
    false_alarms_per_hour: float = _f(1.0, min=1e-3)
    calibration_margin: float = _f(1.2, min=1.0, max=10.0)
    # What raises the operator's WARNING (docs/CREDIBILITY.md "Alerts"). cusum = a one-sided CUSUM on the
    # per-sample H-step error in units of its validation mean: S = max(0, S + z - cusum_k), WARNING at once
    # when S >= cusum_h ("model" = the h `train` / `calibrate` chose on held-out flights, else
    # DEFAULT_CUSUM_H of credibility/scales.py); window = C below evolution.gamma for
    # gcs.alert_after_s (the paper preset). C stays the telemetry the GCS plots and the evolution trigger.
    detector: str = _f("cusum", choices=("cusum", "window"), research=True)
    # The one-step Error term without the sensor noise beyond the training level (credibility/noise.py; the
    # checkpoint's meta["envelope"]["noise"]): 4x noisier sensors are not a twin that fits 3.5x worse.
    # Not part of the calibration's signature: on nominal flights at the training noise it changes nothing.
    noise_floor: bool = _f(True, research=True)
    # Credible means better than the twin's own kinematic prior (issue 21): "cap" bounds C by
    # 1 - (1 - prior_c) rho, rho = the window's one-step error / its prior's on the same samples (constant
    # velocity, the damped prior or persistence: the formulation's prior; twin/prior.py), so a twin worse
    # than its prior has C < prior_c; "off" = the paper's C (scaled by the validation level only)
    versus_prior: str = _f("cap", choices=("off", "cap", "cap_h"), research=True)
    prior_c: float = _f(0.9, min=0.0, max=1.0)  # C when the twin is exactly as good as its prior (= gamma)
    cusum_k: float = _f(2.0, min=0.0)
    cusum_h: float | str = _f("model")
