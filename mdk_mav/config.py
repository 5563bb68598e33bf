"""The one config object.

The dataclasses below are the one source of defaults. configs/reference.yaml lists and explains every key
(a test checks it equals ``Config()``); configs/default.yaml holds only the keys an operator touches on a
new vehicle. Any key left out of a file takes its default here, so a file never has to repeat them.

Built from YAML, validated once at start. Each section is a dataclass; a value is checked against the
field's type and, where given, its ``choices`` / ``min`` / ``max`` metadata. Errors name the offending key
as a dotted path (``credibility.alpha``).

``preset`` (a top-level key, or ``--preset`` on the command line) names a set of values from ``PRESETS``
that is applied over the defaults and under the file's own keys: ``preset: paper`` switches every
extension back to the paper's method (docs/CREDIBILITY.md, docs/MODEL.md), and a key the file sets still
wins over the preset's.

Sections own the keys of one module each (state assembly, model, training, credibility, evolution,
live link, GCS output, persistence, logging); add a key by adding a field here and a commented line
in configs/reference.yaml.
"""

from __future__ import annotations

import dataclasses
import reprlib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from mdk_mav import yaml_bounds
from mdk_mav.errors import ConfigError


def _f(default: Any, *, choices: tuple | None = None, min: float | None = None, max: float | None = None):
    meta = {}
    if choices is not None:
        meta["choices"] = choices
    if min is not None:
        meta["min"] = min
    if max is not None:
        meta["max"] = max
    if isinstance(default, (list, dict)):
        return field(default_factory=lambda d=default: type(d)(d), metadata=meta)
    return field(default=default, metadata=meta)


@dataclass
class StateConfig:
    # "auto" follows the data: the median rate of the slowest of the three streams, capped at max_rate_hz.
    rate_hz: float | str = _f("auto")
    max_rate_hz: float = _f(50.0, min=0.1, max=1000.0)
    max_staleness_s: float = _f(0.5, min=0.0)
    gap_s: float = _f(1.0, min=0.0)
    # "auto": N motors on servo channels 1..N, N from the vehicle's frame (tlog / live: HEARTBEAT MAV_TYPE;
    # DataFlash: FRAME_CLASS; ULog: CA_ROTOR_COUNT / MAV_TYPE; mdk_mav/sources/frame.py); or an explicit list
    motor_channels: list[int] | str = _f("auto")
    pwm_min: float = _f(1000.0, min=0.0, max=3000.0)
    pwm_max: float = _f(2000.0, min=0.0, max=3000.0)
    position_source: str = _f("auto", choices=("auto", "local", "global"))
    sysid: int = _f(0, min=0, max=255)  # 0 = first autopilot seen


@dataclass
class ModelConfig:
    kind: str = _f("mdk", choices=("mdk", "koopman", "lstm", "gru", "bilstm", "bigru", "dmdc", "persistence",
                                   "constvel", "generic"))
    # damped: a residual on the per-channel damped constant-velocity prior (docs/MODEL.md "Which is the
    # default": chosen 2026-12-24 on held-out manoeuvres and the real Erle / CUAV flights); paper: absolute
    formulation: str = _f("damped", choices=("relative", "absolute", "kinematic", "damped"))
    taus: list[int] = _f([1, 5, 20])
    lengths: list[int] = _f([4, 4, 4])
    latent: int = _f(64, min=1)
    hidden: int = _f(64, min=1)
    dropout: float = _f(0.0, min=0.0, max=0.95)  # the paper's 0.2 lost on held-out flights (preset paper)
    fusion: str = _f("softmax", choices=("softmax", "free", "concat"))
    rnn_window: int = _f(20, min=1)
    # MDK/Koopman multi-step predictions: "latent" = encode once, then K_x z + K_u u (the paper); "window" =
    # re-embed each predicted state like the other models (the window-feedback rollout)
    rollout: str = _f("window", choices=("latent", "window"))
    # the control loop's signals the model reads beside the state (layout.EXTRA_GROUPS: att_target, rates,
    # rates_target, velocity; [] = the paper's 10-D input). The state stays what is predicted and scored.
    # `train` keeps those every training log carries and records them in the checkpoint (model.extras).
    extras: list[str] = _f(["att_target", "rates", "velocity"])
    # where the setpoint groups (att_target, rates_target) enter the MDK: the encoder's delay embedding, the
    # Koopman control u next to the motors (K_u), or both; rates and velocity are state: the embedding
    extras_in: str = _f("both", choices=("both", "embedding", "control"))
    # the kinematic / damped prior's increment: last_step = the last step (x beta for damped) | measured =
    # for damped, per channel a least-squares mix of the last step and the step the measured rates give
    # (velocity x dt, body rates x dt; needs the rates / velocity extras), the last step alone where a row
    # has no measurement (a predicted one)
    prior: str = _f("last_step", choices=("last_step", "measured"))


@dataclass
class TrainConfig:
    epochs: int = _f(30, min=1)
    batch_size: int = _f(32, min=1)
    lr: float = _f(1e-3, min=0.0)
    val_fraction: float = _f(0.15, min=0.0, max=0.9)
    patience: int = _f(5, min=1)
    seed: int = _f(0)
    loss_weights: list[float] = _f([0.1, 0.1, 0.8])  # the paper: 1/3 each (preset paper)
    # 1 by default: these nets are too small to gain from a 2nd thread, and on a busy 2-core board two
    # OpenMP threads made training 28-50x slower (bench/paper.py runs); 0 = torch default
    threads: int = _f(1, min=0)
    rollout_steps: int = _f(5, min=1)  # MDK/Koopman: prediction loss over this many latent steps (1 = paper)
    # train only on nominal airborne samples (mdk_mav.state.segments), and not within exclude_margin_s
    # before a tip-over or a position jump; False = every assembled sample (the paper)
    airborne_only: bool = _f(True)
    exclude_margin_s: float = _f(2.0, min=0.0)
    # validation on whole held-out flights ("flights": val_fraction of the logs, at least one, when there
    # are two or more) or on the last val_fraction of each flight ("time": leaks the flight's conditions)
    val_split: str = _f("flights", choices=("flights", "time"))
    # fleet runs (`train --stream`, torchrun; training/data.py, loop.py): the assembled-segment cache
    # (state/cache.py; "" = $XDG_CACHE_HOME/mdk-mav/segments), the assembly processes (0 = one per core)
    # and the samples streamed per chunk (bounds the memory: ~0.5 kB per sample for the MDK's inputs)
    cache: bool = _f(True)
    cache_dir: str = _f("")
    jobs: int = _f(0, min=0)
    chunk_samples: int = _f(100000, min=100)
    # after training, shrink each pose channel's learned residual towards the formulation's prior
    # (persistence / constant velocity) by a factor chosen on the validation flights (training/gate.py);
    # "off" = the network's output as is (the paper)
    gate: str = _f("rollout", choices=("rollout", "off"))
    # weight of the motor channels' squared errors in the training loss (the pose channels weigh 1): the
    # next motor output is the autopilot's decision, not the vehicle's dynamics; 1 = every channel alike
    motor_loss_weight: float = _f(0.1, min=0.0)
    # > 0: Huber loss (squared below this many target stds, linear above) in training and validation,
    # so the few samples of a GPS glitch do not steer the fit; 0 = squared error (the paper)
    huber_delta: float = _f(1.0, min=0.0)
    # > 0: Gaussian noise of this std (in the network inputs' z-scores) added to every training batch's
    # inputs (augmentation against sensor noise; every training mode); 0 = off (the paper)
    input_noise: float = _f(0.0, min=0.0)
    # > 0: early stopping / best epoch on the validation pose MSE at the last step of rollouts of this
    # many steps (MDK/Koopman: the latent rollout) instead of the one-step loss; 0 = one-step (the paper)
    select_horizon: int = _f(0, min=0)
    # weight of the attitude channels (roll pitch yaw) in the training loss relative to the positions (the
    # motor channels keep motor_loss_weight; scaled to mean 1): on 10 Hz real logs the pose error in state
    # z-scores is nearly all roll/pitch; 1 = every pose channel alike
    attitude_loss_weight: float = _f(1.0, min=0.0)
    # > 0: decoupled weight decay (AdamW) on every parameter, a regularizer for a few flights; 0 = Adam
    weight_decay: float = _f(0.01, min=0.0)


@dataclass
class CredibilityConfig:
    window: int = _f(80, min=2)
    alpha: float = _f(0.5, min=0.0, max=1.0)
    channels: str = _f("pose", choices=("pose", "all"))
    error_scale: float | str = _f("model")  # "model" = the twin's validation error level stored with it
    min_motion: float = _f(1e-3, min=0.0)
    # calibrated on the simulated flights, docs/CREDIBILITY.md
    error_k: float = _f(12.0, min=1e-6)  # error_scale "model" = error_k * mean validation ||y - y_hat||
    seq_scale: float | str = _f("model")  # S = 1 - R / seq_scale; "model" = seq_k * validation R level
    seq_k: float = _f(15.0, min=1e-6)
    # dy_hat(t) = y_hat(t) - y(t-1) ("increment") or y_hat(t) - y_hat(t-1) ("trend")
    seq_mode: str = _f("increment", choices=("increment", "trend"))
    # Horizon term (docs/CREDIBILITY.md, beyond the paper): the H-step rollout prediction made at t-H.
    # combined = Error term max(one-step / error_scale, H-step / horizon_error_scale); replace = H-step only;
    # horizon 1 = the paper's one-step Error only.
    horizon: int = _f(15, min=1, max=1000)
    horizon_mode: str = _f("combined", choices=("combined", "replace"))
    horizon_window: int = _f(30, min=0)  # samples the H-step error is averaged over (combined); 0 = window
    horizon_error_scale: float | str = _f("model")  # "model" = horizon_error_k * meta's H-step val level
    horizon_error_k: float = _f(25.0, min=1e-6)  # calibrated for horizon 15, position (docs/CREDIBILITY.md)
    horizon_channels: str = _f("position", choices=("position", "same"))  # H-step Error over x y z | channels
    # Ground gate: no scoring (and so no evolution) on the ground, at touchdown or take-off, where ground
    # contact is outside the twin's dynamics. On ground = every motor output <= ground_idle (scaled 0..1:
    # disarmed or spinning down) or less than ground_height_m above where the motors last were idle.
    ground_gate: bool = _f(True)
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
    calibration: str = _f("model", choices=("model", "off"))
    false_alarms_per_hour: float = _f(1.0, min=1e-3)
    calibration_margin: float = _f(1.2, min=1.0, max=10.0)
    # What raises the operator's WARNING (docs/CREDIBILITY.md "Alerts"). cusum = a one-sided CUSUM on the
    # per-sample H-step error in units of its validation mean: S = max(0, S + z - cusum_k), WARNING at once
    # when S >= cusum_h ("model" = the h `train` / `calibrate` chose on held-out flights, else
    # DEFAULT_CUSUM_H of credibility/scales.py); window = C below evolution.gamma for
    # gcs.alert_after_s (the paper preset). C stays the telemetry the GCS plots and the evolution trigger.
    detector: str = _f("cusum", choices=("cusum", "window"))
    # The one-step Error term without the sensor noise beyond the training level (credibility/noise.py; the
    # checkpoint's meta["envelope"]["noise"]): 4x noisier sensors are not a twin that fits 3.5x worse.
    # Not part of the calibration's signature: on nominal flights at the training noise it changes nothing.
    noise_floor: bool = _f(True)
    # Credible means better than the twin's own kinematic prior (issue 21): "cap" bounds C by
    # 1 - (1 - prior_c) rho, rho = the window's one-step error / its prior's on the same samples (constant
    # velocity, the damped prior or persistence: the formulation's prior; twin/prior.py), so a twin worse
    # than its prior has C < prior_c; "off" = the paper's C (scaled by the validation level only)
    versus_prior: str = _f("cap", choices=("off", "cap", "cap_h"))
    prior_c: float = _f(0.9, min=0.0, max=1.0)  # C when the twin is exactly as good as its prior (= gamma)
    cusum_k: float = _f(2.0, min=0.0)
    cusum_h: float | str = _f("model")


@dataclass
class EvolutionConfig:
    enabled: bool = _f(True)
    gamma: float = _f(0.9, min=0.0, max=1.0)
    cooldown_s: float = _f(5.0, min=0.0)
    trigger_after_s: float = _f(1.0, min=0.0)  # C must stay below gamma this long before a trigger
    lr0: float = _f(1e-3, min=0.0)
    lr_cap: float = _f(1e-2, min=0.0)
    eps: float = _f(1e-6, min=0.0)
    smoothing: float = _f(0.7, min=0.0, max=1.0)
    steps: int = _f(20, min=1)
    holdout_fraction: float = _f(0.25, min=0.05, max=0.9)
    min_gain: float = _f(0.0, min=0.0, max=0.99)  # accept only if the held-out MSE drops by this fraction
    guard_horizon: bool = _f(True)  # ... and the credibility's H-step error on it does not grow
    # fine-tune objective: mse = the window's one-step MSE (paper) | train = the model's training loss on
    # the window (MDK: reconstruction + linearity + multi-step prediction, docs/CREDIBILITY.md)
    loss: str = _f("train", choices=("mse", "train"))
    # an accepted evolution runs against the old model for this long (sample time); the worse one goes
    probation_s: float = _f(5.0, min=0.0)
    background: bool = _f(True)


@dataclass
class LinkConfig:
    connect: str = _f("udpin:127.0.0.1:14550")
    sysid: int = _f(0, min=0, max=255)
    compid: int = _f(191, min=1, max=255)
    # with sysid: the vehicle's component (1 = the autopilot), a hard pin - no other component is ever
    # followed; 0 = the autopilot component of that system whose telemetry streams (sources/lock.py)
    vehicle_compid: int = _f(0, min=0, max=255)
    # udpin: the vehicle's (or its router's) address "IPv4:PORT"; only its frames are taken and our output
    # goes there only; "" = the address the vehicle's telemetry first came from (sources/sameid.py)
    peer: str = _f("")
    stream_hz: float = _f(50.0, min=0.1, max=500.0)
    heartbeat_timeout_s: float = _f(30.0, min=0.1)
    stale_s: float = _f(2.0, min=0.1)
    retry_backoff_s: list[float] = _f([1.0, 30.0])
    # the locked vehicle silent this long while another autopilot streams -> follow that one
    relock_s: float = _f(2.0, min=0.1)
    signing_key_file: str = _f("")  # MAVLink 2 signing key (64 hex digits or a passphrase); "" = off


@dataclass
class GcsConfig:
    send_hz: float = _f(5.0, min=0.1, max=100.0)
    extra_output: str = _f("")
    alert_after_s: float = _f(2.0, min=0.0)
    critical_after_failures: int = _f(3, min=1)
    statustext_min_interval_s: float = _f(2.0, min=0.0)


@dataclass
class PersistConfig:
    state_dir: str = _f("~/.local/state/mdk-mav")
    save_every: int = _f(5, min=1)
    keep: int = _f(3, min=1)
    # the poisoning guard (daemon/saver.py): an evolved model is saved only if its one-step error on the
    # stored reference set (reference_samples nominal samples) is at most (1 + max_drift) x the base's
    max_drift: float = _f(3.0, min=0.0)
    # ... and only if a frozen twin with it has at most this much more of the reference set below
    # evolution.gamma than the base model (a share, 0.05 = 5 points). bench/poison_bound.py (2026-12-23):
    # the one-step ratio above let evolutions through that put clean flights 43 % below gamma; this one
    # refused all 13 kept under a spoofer's bias and let 3 motor-fault adaptations through
    max_below_increase: float = _f(0.05, min=0.0, max=1.0)
    reference_samples: int = _f(600, min=10)
    max_saves_per_hour: int = _f(6, min=1)
    retry_s: float = _f(30.0, min=0.1)  # a failed save (full disk) waits this long, doubling to 16x


@dataclass
class LogConfig:
    level: str = _f("info", choices=("debug", "info", "warning", "error"))
    json: str = _f("auto", choices=("auto", "always", "never"))
    stats_every_s: float = _f(30.0, min=0.0)


# The paper's method (Cheng et al. 2025), where this project's defaults extend it: the one-step Error term
# only, no ground gate, the one-step MSE as the fine-tune objective, an immediate trigger, no probation
# (docs/CREDIBILITY.md), the paper's C (no versus_prior cap), and for training the 10-D state, the absolute
# formulation, the one-step L3, Table 1's dropout, equal loss weights, Adam and the squared error
# (docs/MODEL.md).
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "none": {},
    "paper": {
        "model": {"formulation": "absolute", "extras": [], "rollout": "latent", "dropout": 0.2},
        "train": {"rollout_steps": 1, "airborne_only": False, "val_split": "time", "gate": "off",
                  "loss_weights": [1 / 3, 1 / 3, 1 / 3], "motor_loss_weight": 1.0, "huber_delta": 0.0,
                  "weight_decay": 0.0},
        "credibility": {"horizon": 1, "ground_gate": False, "calibration": "off", "detector": "window",
                        "noise_floor": False, "versus_prior": "off"},
        "evolution": {"loss": "mse", "trigger_after_s": 0.0, "probation_s": 0.0, "guard_horizon": False},
    },
}


@dataclass
class Config:
    # which PRESETS entry the values were built over; kept so a summary or a re-load records it
    preset: str = _f("none", choices=tuple(PRESETS))
    state: StateConfig = field(default_factory=StateConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    credibility: CredibilityConfig = field(default_factory=CredibilityConfig)
    evolution: EvolutionConfig = field(default_factory=EvolutionConfig)
    link: LinkConfig = field(default_factory=LinkConfig)
    gcs: GcsConfig = field(default_factory=GcsConfig)
    persist: PersistConfig = field(default_factory=PersistConfig)
    log: LogConfig = field(default_factory=LogConfig)

    def replace(self, section: str, **changes: Any) -> Config:
        """A copy with some keys of one section changed (validated like YAML input)."""
        data = to_dict(self)
        data[section].update(changes)
        return from_dict(data)


def _show(value: Any, limit: int = 60) -> str:
    """A value in an error line: repr, cut (a huge or deeply nested value must not become the message)."""
    try:
        text = reprlib.repr(value)
    except Exception:  # a value whose repr fails is still an error to report
        text = f"<{type(value).__name__}>"
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _check_value(path: str, value: Any, tp: Any, meta: dict) -> Any:
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        errors = []
        for alt in typing.get_args(tp):
            try:
                return _check_value(path, value, alt, meta)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(errors[0] if errors else f"config: {path}: bad value {_show(value)}")
    if origin is list:
        (item_tp,) = typing.get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(f"config: {path}: expected a list, got {_show(value)}")
        return [_check_value(f"{path}[{i}]", v, item_tp, {}) for i, v in enumerate(value)]
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"config: {path}: expected true/false, got {_show(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"config: {path}: expected an integer, got {_show(value)}")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"config: {path}: expected a number, got {_show(value)}")
        try:
            value = float(value)
        except OverflowError:  # an integer of hundreds of digits
            raise ConfigError(f"config: {path}: {_show(value)} is too large") from None
        if value != value or value in (float("inf"), float("-inf")):
            raise ConfigError(f"config: {path}: expected a finite number, got {_show(value)}")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"config: {path}: expected a string, got {_show(value)}")
        if len(value) > MAX_STR:
            raise ConfigError(f"config: {path}: a string of {len(value)} characters (at most {MAX_STR})")
        if any(ord(c) < 32 or ord(c) == 127 for c in value):
            raise ConfigError(f"config: {path}: control character in {_show(value)}")
    if "choices" in meta and value not in meta["choices"]:
        known = ", ".join(map(str, meta["choices"]))
        raise ConfigError(f"config: {path}: {_show(value)} is not one of {known}")
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        if "min" in meta and value < meta["min"]:
            raise ConfigError(f"config: {path}: {_show(value)} is below the minimum {meta['min']}")
        if "max" in meta and value > meta["max"]:
            raise ConfigError(f"config: {path}: {_show(value)} is above the maximum {meta['max']}")
    return value


# keys that were merged into others: a config that still sets one is told where it went
REMOVED = {
    "gcs.alert_threshold": "the alert threshold is evolution.gamma now (one threshold: the evolution trigger "
                           "and the window rule's WARNING); set that instead",
}


def _build_section(name: str, cls: type, data: Any) -> Any:
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"config: {name}: expected a mapping of keys, got {_show(data)}")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in sorted(data):
        if f"{name}.{key}" in REMOVED:
            raise ConfigError(f"config: {name}.{key}: {REMOVED[f'{name}.{key}']}")
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise ConfigError(f"config: {name}.{unknown[0]}: unknown key (known: {', '.join(fields)})")
    kwargs = {k: _check_value(f"{name}.{k}", v, hints[k], dict(fields[k].metadata)) for k, v in data.items()}
    obj = cls(**kwargs)
    _cross_check(name, obj)
    return obj


def _cross_check(name: str, obj: Any) -> None:
    if isinstance(obj, StateConfig):
        if isinstance(obj.rate_hz, str) and obj.rate_hz != "auto":
            raise ConfigError(f"config: {name}.rate_hz: expected a number or 'auto', got {obj.rate_hz!r}")
        if isinstance(obj.rate_hz, float) and not (0.1 <= obj.rate_hz <= 1000):
            raise ConfigError(f"config: {name}.rate_hz: {obj.rate_hz} is outside 0.1..1000 Hz")
        ch = obj.motor_channels
        if isinstance(ch, str):
            if ch != "auto":
                raise ConfigError(f"config: {name}.motor_channels: expected 'auto' or a list of 4 to 8 servo "
                                  f"channel numbers, got {ch!r}")
            ch = [1, 2, 3, 4]  # auto: checked per log (sources/frame.py)
        # 4..8 motors: quad, hexa, octa and the coaxial frames (mdk_mav.layout); each a distinct servo
        if not 4 <= len(ch) <= 8 or any(not 1 <= c <= 16 for c in ch) or len(set(ch)) != len(ch):
            raise ConfigError(f"config: {name}.motor_channels: need 4 to 8 distinct servo channel numbers in "
                              f"1..16, got {list(ch)}")
        if obj.pwm_max <= obj.pwm_min:
            raise ConfigError(f"config: {name}.pwm_max: must be greater than pwm_min")
    if isinstance(obj, ModelConfig):
        if not obj.taus or len(obj.taus) != len(obj.lengths):
            raise ConfigError(f"config: {name}.lengths: need one length per tau ({len(obj.taus)} taus)")
        if any(t < 1 for t in obj.taus) or any(n < 1 for n in obj.lengths):
            raise ConfigError(f"config: {name}.taus: delays and lengths must be >= 1")
    if isinstance(obj, TrainConfig) and len(obj.loss_weights) != 3:
        raise ConfigError(f"config: {name}.loss_weights: need 3 weights "
                          "(reconstruction, linearity, prediction)")
    if isinstance(obj, CredibilityConfig):
        for key in ("error_scale", "seq_scale", "horizon_error_scale", "cusum_h"):
            value = getattr(obj, key)
            if isinstance(value, str) and value != "model":
                raise ConfigError(f"config: {name}.{key}: expected a number or 'model', got {_show(value)}")
        if not isinstance(obj.cusum_h, str) and obj.cusum_h <= 0:
            raise ConfigError(f"config: {name}.cusum_h: must be > 0 (or 'model'), got {obj.cusum_h!r}")
    if isinstance(obj, LinkConfig):
        if obj.vehicle_compid and not obj.sysid:
            raise ConfigError(f"config: {name}.vehicle_compid: pins a component of link.sysid; set "
                              "link.sysid")
        b = obj.retry_backoff_s
        if len(b) != 2 or not 0 < b[0] <= b[1]:
            raise ConfigError(f"config: {name}.retry_backoff_s: need [first, max] seconds, 0 < first <= max")
        _check_url(f"{name}.connect", obj.connect)
        if obj.peer:
            from mdk_mav.errors import LinkError
            from mdk_mav.sources.live import parse_peer

            try:
                parse_peer(obj.peer)
            except LinkError as e:
                raise ConfigError(f"config: {name}.peer: {str(e).removeprefix('link: ')}") from None
        if obj.signing_key_file:
            _check_path(f"{name}.signing_key_file", obj.signing_key_file)
    if isinstance(obj, GcsConfig) and obj.extra_output:
        _check_url(f"{name}.extra_output", obj.extra_output)
    if isinstance(obj, PersistConfig):
        _check_path(f"{name}.state_dir", obj.state_dir)
    if isinstance(obj, TrainConfig) and obj.cache_dir:
        _check_path(f"{name}.cache_dir", obj.cache_dir)


def _check_url(key: str, url: str) -> None:
    """A link URL that would fail only later (a typo in a host, a port of 5000 digits): refused at start."""
    from mdk_mav.errors import LinkError
    from mdk_mav.sources.live import parse_url

    try:
        parse_url(url)
    except LinkError as e:
        raise ConfigError(f"config: {key}: {str(e).removeprefix('link: ')}") from None


def _check_path(key: str, path: str) -> None:
    """A path that cannot even be spelled out (``~nosuchuser/...``) is a config error, not a crash later."""
    try:
        Path(path).expanduser()
    except RuntimeError as e:  # pathlib: "Could not determine home directory."
        raise ConfigError(f"config: {key}: cannot expand {_show(path)}: {e}") from None


SECTIONS = tuple(f.name for f in dataclasses.fields(Config) if f.name != "preset")


def from_dict(data: Any, *, preset: str | None = None) -> Config:
    """Validate a parsed YAML mapping. ``preset`` (the CLI's ``--preset``) overrides the file's own."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError("config: top level must be a mapping of sections")
    unknown = sorted(set(data) - set(SECTIONS) - {"preset"})
    if unknown:
        raise ConfigError(f"config: {unknown[0]}: unknown section (known: preset, {', '.join(SECTIONS)})")
    name = preset if preset is not None else data.get("preset", "none")
    meta = dict(next(f for f in dataclasses.fields(Config) if f.name == "preset").metadata)
    name = _check_value("preset", name, str, meta)
    hints = typing.get_type_hints(Config)
    sections = {}
    for k in SECTIONS:
        user = data.get(k)
        if user is not None and not isinstance(user, dict):
            raise ConfigError(f"config: {k}: expected a mapping of keys, got {_show(user)}")
        sections[k] = _build_section(k, hints[k], {**PRESETS[name].get(k, {}), **(user or {})})
    return Config(preset=name, **sections)


def to_dict(cfg: Config) -> dict:
    return dataclasses.asdict(cfg)


MAX_CONFIG_BYTES = 1 << 20
MAX_STR = 4096  # characters in one string value (a path, a URL)


def load(path: str | Path | None, *, preset: str | None = None) -> Config:
    """Load and validate a YAML config; ``None`` gives the defaults (with ``preset`` applied)."""
    if path is None:
        return from_dict({}, preset=preset)
    p = Path(path)
    try:
        # Only a regular file: open() on a FIFO blocks, /dev/zero never ends, a directory is no config.
        if not p.exists():
            raise ConfigError(f"config: cannot read {p}: no such file")
        if not p.is_file():
            raise ConfigError(f"config: cannot read {p}: not a regular file")
        if p.stat().st_size > MAX_CONFIG_BYTES:
            raise ConfigError(f"config: {p} is larger than {MAX_CONFIG_BYTES // 1024} KiB, not a config")
        with open(p, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)  # the file may grow between stat() and read()
        if len(raw) > MAX_CONFIG_BYTES:
            raise ConfigError(f"config: {p} is larger than {MAX_CONFIG_BYTES // 1024} KiB, not a config")
    except OSError as e:
        raise ConfigError(f"config: cannot read {p}: {e.strerror or e}") from None
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        line = raw[:e.start].count(b"\n") + 1
        bad = f"byte 0x{raw[e.start]:02x} on line {line}"
        raise ConfigError(f"config: {p} is not UTF-8 text ({bad})") from None
    try:
        data = yaml_bounds.parse(text, str(p))
    except yaml.YAMLError as e:
        if "nesting depth" in str(getattr(e, "problem", "")):  # libyaml's own limit (1000) came first
            raise ConfigError(f"config: {p}: nested more than {yaml_bounds.MAX_DEPTH} levels deep, not a "
                              "config") from None
        mark = getattr(e, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise ConfigError(f"config: {p} is not valid YAML{where}") from None
    except RecursionError:  # the pure-Python composer without libyaml, on nesting the scan let through
        raise ConfigError(f"config: {p}: nested too deep, not a config") from None
    return from_dict(data, preset=preset)
