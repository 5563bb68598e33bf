"""Operator keys and research keys apart: the fields declared ``research=True`` beside their code, their
``[research]`` tag in configs/reference.yaml, the operator's configs/default.yaml without any, and the
CLI's one info line naming the research keys a run changes."""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

import yaml

from mdk_mav import cli, config
from mdk_mav.settings.credibility import CredibilityConfig
from mdk_mav.settings.model import ModelConfig

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_YAML = ROOT / "configs" / "default.yaml"
REFERENCE_YAML = ROOT / "configs" / "reference.yaml"
SHORT = ROOT / "tlogs" / "sample_short.tlog"


def _reference_tags() -> dict[str, bool]:
    """Every section.key of reference.yaml -> whether its comment starts with [research]."""
    tags, section = {}, None
    for ln in REFERENCE_YAML.read_text().splitlines():
        if not ln.strip() or ln.lstrip().startswith("#"):
            continue
        key, rest = ln.split(":", 1)
        if not ln.startswith(" "):
            section = key.strip()
            continue
        comment = rest.split("#", 1)[1] if "#" in rest else ""
        tags[f"{section}.{key.strip()}"] = comment.strip().startswith("[research]")
    return tags


def test_research_keys_are_the_method_variants():
    keys = config.research_keys()
    # the variants the brief names, and a few operator keys that must never be research
    assert {"model.fusion", "model.formulation", "model.rollout", "credibility.horizon_mode",
            "credibility.seq_mode", "credibility.detector"} <= set(keys)
    assert not {"link.connect", "evolution.gamma", "evolution.enabled", "state.motor_channels",
                "credibility.window", "model.kind"} & set(keys)
    assert len(keys) == len(set(keys)) == 22
    every = {f"{s}.{k}" for s, sec in config.to_dict(config.Config()).items() if isinstance(sec, dict)
             for k in sec}
    assert set(keys) <= every


def test_reference_yaml_tags_exactly_the_research_keys():
    tags = _reference_tags()
    tagged = {k for k, is_r in tags.items() if is_r}
    assert tagged == set(config.research_keys()), (tagged ^ set(config.research_keys()))
    assert len(tags) > len(tagged) > 0  # the parse saw the operator keys too


def test_default_yaml_holds_no_research_key():
    data = yaml.safe_load(DEFAULT_YAML.read_text())
    ops = {f"{s}.{k}" for s, sec in data.items() for k in sec}
    assert ops and not ops & set(config.research_keys()), sorted(ops & set(config.research_keys()))
    assert "[research]" not in DEFAULT_YAML.read_text()


def test_presets_touch_only_keys_that_exist():
    hints = typing.get_type_hints(config.Config)
    for name, sections in config.PRESETS.items():
        assert set(sections) <= set(config.SECTIONS), name
        for s, keys in sections.items():
            names = {f.name for f in dataclasses.fields(hints[s])}
            assert set(keys) <= names, (name, s, set(keys) - names)


def test_research_changes_names_only_research_keys_off_their_defaults():
    assert config.research_changes(config.Config()) == {}
    paper = config.research_changes(config.load(None, preset="paper"))
    assert paper["credibility.detector"] == "window" and paper["model.formulation"] == "absolute"
    assert paper["model.extras"] == []
    assert "model.dropout" not in paper and "credibility.horizon" not in paper  # tuned values, not variants
    mine = config.Config().replace("model", fusion="concat").replace("evolution", gamma=0.8)
    assert config.research_changes(mine) == {"model.fusion": "concat"}


def test_sections_are_declared_beside_their_code_and_re_exported():
    assert config.ModelConfig is ModelConfig and ModelConfig.__module__ == "mdk_mav.settings.model"
    assert config.CredibilityConfig is CredibilityConfig
    owners = {s: typing.get_type_hints(config.Config)[s].__module__ for s in config.SECTIONS}
    assert owners == {"state": "mdk_mav.settings.state", "model": "mdk_mav.settings.model",
                      "train": "mdk_mav.settings.train", "credibility": "mdk_mav.settings.credibility",
                      "evolution": "mdk_mav.settings.evolution", "link": "mdk_mav.settings.daemon",
                      "gcs": "mdk_mav.settings.daemon", "persist": "mdk_mav.settings.daemon",
                      "log": "mdk_mav.settings.log"}
    fusion = next(f for f in dataclasses.fields(ModelConfig) if f.name == "fusion")
    assert fusion.metadata["research"] is True and fusion.metadata["choices"] == ("softmax", "free", "concat")


def test_cli_names_the_research_keys_a_config_sets(tmp_path, capsys):
    p = tmp_path / "c.yaml"
    p.write_text("model:\n  fusion: free\ncredibility:\n  seq_mode: trend\nevolution:\n  gamma: 0.8\n"
                 "log:\n  json: always\n")
    assert cli.main(["--config", str(p), "inspect", str(SHORT)]) == 0
    lines = [ln for ln in capsys.readouterr().err.splitlines() if "config_research_keys" in ln]
    assert len(lines) == 1, lines
    assert "model.fusion=free" in lines[0] and "credibility.seq_mode=trend" in lines[0]
    assert "gamma" not in lines[0]
    # the defaults: no such line
    q = tmp_path / "d.yaml"
    q.write_text("log:\n  json: always\n")
    assert cli.main(["--config", str(q), "inspect", str(SHORT)]) == 0
    assert "config_research_keys" not in capsys.readouterr().err
