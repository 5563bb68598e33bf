"""The one config object: the composition of the sections, the presets, loading and validation.

Each section is a dataclass in its own file of mdk_mav/settings/, named for the package that reads it
(MAVProxy's way, a module's settings declared in one place of their own), with the ``_f`` field helper of
mdk_mav/settings/base.py:

    state               mdk_mav/settings/state.py        StateConfig        (state/)
    model               mdk_mav/settings/model.py        ModelConfig        (model/)
    train               mdk_mav/settings/train.py        TrainConfig        (training/, the model's loss)
    credibility         mdk_mav/settings/credibility.py  CredibilityConfig  (credibility/)
    evolution           mdk_mav/settings/evolution.py    EvolutionConfig    (twin/)
    link, gcs, persist  mdk_mav/settings/daemon.py       LinkConfig, GcsConfig, PersistConfig (daemon/)
    log                 mdk_mav/settings/log.py          LogConfig          (log.py)

They sit in one folder on the Base floor rather than inside their packages because the model reads
train.* (its loss) and this module composes them all: inside training/ or daemon/ those imports would run
back up the floors (farm-studio look, 2026-12-23: 8 such arrows). They import only settings/base.py, so
anyone may import them; this module re-exports every class (``from mdk_mav.config import ModelConfig``
works). Their fields are the one source of defaults. configs/reference.yaml lists and explains every key
(a test checks it equals ``Config()``); configs/default.yaml holds only the keys an operator touches on a
new vehicle. Any key left out of a file takes its default, so a file never has to repeat them.

Operator keys and research keys: a field declared ``research=True`` selects a method variant (the paper's
method or an ablation of docs/MODEL.md / docs/CREDIBILITY.md), not a value set for a vehicle. They are
tagged ``[research]`` in configs/reference.yaml, never in configs/default.yaml (``research_keys()``,
tests/test_config_research.py); the CLI names those a run changes in one info line (``research_changes``).

Built from YAML, validated once at start. A value is checked against the field's type and, where given,
its ``choices`` / ``min`` / ``max`` metadata; cross-key rules are ``_cross_check`` below. Errors name the
offending key as a dotted path (``credibility.alpha``).

``preset`` (a top-level key, or ``--preset`` on the command line) names a set of values from ``PRESETS``
that is applied over the defaults and under the file's own keys: ``preset: paper`` switches every
extension back to the paper's method (docs/CREDIBILITY.md, docs/MODEL.md), and a key the file sets still
wins over the preset's.

Add a key by adding a field to its section's settings.py and a commented line in configs/reference.yaml
(with ``[research]`` if it is declared so); add a section by a settings module and a field of ``Config``.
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
from mdk_mav.settings.base import _f, is_research
from mdk_mav.settings.credibility import CredibilityConfig
from mdk_mav.settings.daemon import GcsConfig, LinkConfig, PersistConfig
from mdk_mav.settings.evolution import EvolutionConfig
from mdk_mav.settings.log import LogConfig
from mdk_mav.settings.model import ModelConfig
from mdk_mav.settings.state import StateConfig
from mdk_mav.settings.train import TrainConfig

# the sections, each declared beside the code that reads it; re-exported: `from mdk_mav.config import
# ModelConfig` keeps working
__all__ = ["Config", "ConfigError", "CredibilityConfig", "EvolutionConfig", "GcsConfig", "LinkConfig",
           "LogConfig", "ModelConfig", "PRESETS", "PersistConfig", "SECTIONS", "StateConfig", "TrainConfig",
           "from_dict", "is_research", "load", "research_changes", "research_keys", "to_dict"]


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


def research_keys() -> list[str]:
    """The dotted keys declared ``research=True``, in section and field order."""
    hints = typing.get_type_hints(Config)
    return [f"{s}.{f.name}" for s in SECTIONS for f in dataclasses.fields(hints[s]) if is_research(f)]


def research_changes(cfg: Config) -> dict[str, Any]:
    """The research keys whose value in ``cfg`` is not the default (set by the file, ``--preset`` or
    ``replace``): what the CLI names in one info line, so a run on a method variant says so."""
    default = Config()
    out = {}
    for key in research_keys():
        s, k = key.split(".")
        value = getattr(getattr(cfg, s), k)
        if value != getattr(getattr(default, s), k):
            out[key] = value
    return out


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
