"""The one config object: defaults, the documented YAML, and one-line errors that name the bad key."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import yaml

from mdk_mav import cli, config
from mdk_mav.errors import ConfigError

CONFIGS = Path(__file__).resolve().parents[1] / "configs"
DEFAULT_YAML = CONFIGS / "default.yaml"
REFERENCE_YAML = CONFIGS / "reference.yaml"


def _close(a, b) -> bool:
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(_close(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return abs(a - b) <= 1e-6 * max(1.0, abs(b))
    return a == b


def _leaves(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_leaves(v, f"{prefix}{k}."))
        else:
            out[prefix + k] = v
    return out


def test_reference_yaml_is_the_built_in_defaults():
    assert _close(config.to_dict(config.load(REFERENCE_YAML)), config.to_dict(config.Config()))
    assert _close(yaml.safe_load(REFERENCE_YAML.read_text()), config.to_dict(config.Config()))
    assert not _close(config.to_dict(config.Config().replace("evolution", gamma=0.8)),
                      config.to_dict(config.Config()))


def test_reference_yaml_documents_every_key_in_its_section():
    documented: dict[str, str] = {}
    section = None
    for ln in REFERENCE_YAML.read_text().splitlines():
        if not ln.strip() or ln.lstrip().startswith("#"):
            continue
        key = ln.split(":", 1)[0].strip()
        if not ln.startswith(" "):
            section = key
            if key != "preset":
                continue
            path = key
        else:
            path = f"{section}.{key}"
        assert "#" in ln.split(":", 1)[1], f"{path} has no comment in reference.yaml"
        documented[path] = ln
    assert set(documented) == set(_leaves(config.to_dict(config.Config())))


def test_default_yaml_is_a_subset_with_the_default_values():
    data = yaml.safe_load(DEFAULT_YAML.read_text())
    ops, every = _leaves(data), _leaves(config.to_dict(config.Config()))
    assert set(ops) <= set(every), sorted(set(ops) - set(every))
    assert all(_close(v, every[k]) for k, v in ops.items()), {k: v for k, v in ops.items() if v != every[k]}
    assert _close(config.to_dict(config.load(DEFAULT_YAML)), config.to_dict(config.Config()))
    # the operator's file is short: the link, what the GCS sees, the motors, evolution on/off and gamma
    assert {"link.connect", "state.motor_channels", "evolution.enabled", "evolution.gamma"} <= set(ops)
    assert len(ops) < len(every) / 3 and "model" not in data and "train" not in data


def test_omitted_keys_take_exactly_the_defaults(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("link:\n  connect: udpin:127.0.0.1:14560\nevolution:\n  gamma: 0.8\nmodel: {}\ntrain:\n")
    got, every = _leaves(config.to_dict(config.load(p))), _leaves(config.to_dict(config.Config()))
    assert got["link.connect"] == "udpin:127.0.0.1:14560" and got["evolution.gamma"] == 0.8
    assert {k: v for k, v in got.items() if k not in ("link.connect", "evolution.gamma")} == \
        {k: v for k, v in every.items() if k not in ("link.connect", "evolution.gamma")}
    empty = tmp_path / "empty.yaml"
    empty.write_text("# nothing set\n")
    assert config.load(empty) == config.Config() == config.load(None)


def test_paper_preset_sets_the_papers_values_and_the_users_keys_win(tmp_path):
    paper = config.from_dict({"preset": "paper"})
    assert paper.preset == "paper"
    assert paper.credibility.horizon == 1 and paper.credibility.ground_gate is False
    assert paper.evolution.loss == "mse" and paper.evolution.trigger_after_s == 0.0
    assert paper.evolution.probation_s == 0.0 and paper.evolution.guard_horizon is False
    assert paper.model.formulation == "absolute" and paper.train.rollout_steps == 1
    # everything the preset does not name stays at the default
    changed = {k for k, v in _leaves(config.to_dict(paper)).items()
               if v != _leaves(config.to_dict(config.Config()))[k]}
    assert changed == {"preset"} | {f"{s}.{k}" for s, keys in config.PRESETS["paper"].items() for k in keys}
    # a key the user sets wins over the preset's
    mine = config.from_dict({"preset": "paper", "credibility": {"horizon": 8}, "evolution": {"gamma": 0.7}})
    assert mine.credibility.horizon == 8 and mine.evolution.gamma == 0.7
    assert mine.credibility.ground_gate is False and mine.evolution.loss == "mse"
    # --preset overrides the file's preset, and the file's keys still win
    p = tmp_path / "c.yaml"
    p.write_text("preset: none\nevolution:\n  loss: train\n")
    cli_paper = config.load(p, preset="paper")
    assert cli_paper.preset == "paper" and cli_paper.credibility.horizon == 1
    assert cli_paper.evolution.loss == "train"
    # a re-load of a dumped config (replay's summary.json) and replace() keep the values
    assert config.from_dict(config.to_dict(mine)) == mine
    assert mine.replace("evolution", gamma=0.6).credibility.horizon == 8


def test_every_preset_is_valid_and_documented():
    ref = REFERENCE_YAML.read_text()
    for name, values in config.PRESETS.items():
        cfg = config.from_dict({"preset": name})
        for section, keys in values.items():
            for k, v in keys.items():
                assert getattr(getattr(cfg, section), k) == v
                assert f"{section}.{k}" in ref or f"paper: {str(v).lower()}" in ref
        line = next(ln for ln in ref.splitlines() if ln.startswith("preset:"))
        assert name in line.split("#", 1)[1], f"preset {name} not listed in reference.yaml"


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
    ({"preset": "papr"}, "preset: 'papr' is not one of none, paper"),
    ({"evolution": [1]}, "evolution: expected a mapping of keys"),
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


def test_cli_preset_flag(tmp_path, capsys):
    rc = cli.main(["inspect", "--preset", "nope", str(tmp_path / "x.tlog")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "preset: 'nope'" in err[0]
    args = cli.build_parser().parse_args(["--preset", "paper", "inspect", "x.tlog"])
    assert args.preset == "paper"
    args = cli.build_parser().parse_args(["inspect", "--preset", "paper", "x.tlog"])
    assert args.preset == "paper"


def test_cli_missing_config_file(tmp_path, capsys):
    rc = cli.main(["--config", str(tmp_path / "nope.yaml"), "inspect", str(tmp_path / "x.tlog")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "cannot read" in err[0]


def test_every_command_is_in_help_and_a_broken_one_is_not_hidden(monkeypatch, capsys):
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    out = capsys.readouterr().out
    assert all(name in out for name in cli.COMMANDS)
    monkeypatch.setitem(sys.modules, "mdk_mav.commands.train", None)  # `import` of it raises ImportError
    with pytest.raises(ImportError):
        cli.build_parser()
