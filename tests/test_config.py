"""The one config object: defaults, the documented YAML, and one-line errors that name the bad key."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest
import yaml

from mdk_mav import cli, config
from mdk_mav.errors import ConfigError

DEFAULT_YAML = Path(__file__).resolve().parents[1] / "configs" / "default.yaml"


def _close(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return abs(a - b) <= 1e-6 * max(1.0, abs(b))
    return a == b


def test_default_yaml_is_the_built_in_defaults():
    assert _close(config.to_dict(config.load(DEFAULT_YAML)), config.to_dict(config.Config()))
    assert not _close(config.to_dict(config.Config().replace("evolution", gamma=0.8)),
                      config.to_dict(config.Config()))


def test_every_key_is_in_default_yaml_with_a_comment():
    data = yaml.safe_load(DEFAULT_YAML.read_text())
    lines = DEFAULT_YAML.read_text().splitlines()
    for section in dataclasses.fields(config.Config):
        assert section.name in data, section.name
        for f in dataclasses.fields(section.type if isinstance(section.type, type) else
                                    type(getattr(config.Config(), section.name))):
            assert f.name in data[section.name], f"{section.name}.{f.name} missing from default.yaml"
            line = next(ln for ln in lines if ln.strip().startswith(f"{f.name}:"))
            assert "#" in line, f"{section.name}.{f.name} has no comment"


@pytest.mark.parametrize("data, fragment", [
    ({"credibility": {"alfa": 0.5}}, "credibility.alfa: unknown key"),
    ({"evolutoin": {}}, "evolutoin: unknown section"),
    ({"credibility": {"alpha": 1.5}}, "credibility.alpha: 1.5 is above the maximum 1.0"),
    ({"credibility": {"window": "80"}}, "credibility.window: expected an integer"),
    ({"evolution": {"enabled": "yes"}}, "evolution.enabled: expected true/false"),
    ({"state": {"rate_hz": "fast"}}, "state.rate_hz: expected a number or 'auto'"),
    ({"state": {"motor_channels": [1, 2, 3]}}, "state.motor_channels"),
    ({"state": {"pwm_min": 2000, "pwm_max": 1000}}, "state.pwm_max"),
    ({"model": {"taus": [1, 5], "lengths": [4]}}, "model.lengths"),
    ({"model": {"kind": "transformer"}}, "model.kind: 'transformer' is not one of"),
    ({"train": {"lr": float("nan")}}, "train.lr: expected a finite number"),
    ({"credibility": {"seq_scale": "auto"}}, "credibility.seq_scale: expected a number or 'model'"),
    ([1, 2], "top level must be a mapping"),
])
def test_bad_values_name_the_key(data, fragment):
    with pytest.raises(ConfigError) as e:
        config.from_dict(data)
    assert fragment in str(e.value)
    assert "\n" not in str(e.value)


def test_replace_validates_like_yaml():
    c = config.Config().replace("evolution", gamma=0.8)
    assert c.evolution.gamma == 0.8 and c.credibility.window == 80
    with pytest.raises(ConfigError, match="evolution.gamma"):
        config.Config().replace("evolution", gamma=2.0)


@pytest.mark.parametrize("text, fragment", [
    ("credibility: {alpha: 7}\n", "credibility.alpha"),
    ("state: [unclosed\n", "is not valid YAML"),
])
def test_cli_bad_config_is_one_line_exit_2(tmp_path, capsys, text, fragment):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    rc = cli.main(["inspect", "--config", str(p), str(tmp_path / "x.tlog")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and fragment in err[0]


def test_cli_missing_config_file(tmp_path, capsys):
    rc = cli.main(["--config", str(tmp_path / "nope.yaml"), "inspect", str(tmp_path / "x.tlog")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "cannot read" in err[0]
