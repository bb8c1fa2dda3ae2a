"""Layered config: defaults, YAML, key=value overrides, refusal of unknown keys, saved runs."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pytest
import yaml

from vo.config import load_config, save_run_config
from vo.errors import ConfigError


@dataclass(frozen=True)
class Inner:
    levels: int = 5
    huber: float | None = 4.0


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    enabled: bool = True
    sizes: tuple[int, ...] = (416, 128)
    inner: Inner = field(default_factory=Inner)


def test_defaults_yaml_overrides(tmp_path: Path) -> None:
    (tmp_path / "c.yaml").write_text("name: y\ninner:\n  levels: 3\n")
    cfg = load_config(Outer, tmp_path / "c.yaml", ["inner.huber=none", "enabled=false", "sizes=[64,32]"])
    assert cfg == Outer(name="y", enabled=False, sizes=(64, 32), inner=Inner(levels=3, huber=None))


def test_unknown_key_is_refused(tmp_path: Path) -> None:
    (tmp_path / "c.yaml").write_text("inner:\n  level: 3\n")
    with pytest.raises(ConfigError, match=r"c.yaml: unknown config key inner.level; known keys: inner.levels"):
        load_config(Outer, tmp_path / "c.yaml")


def test_wrong_type_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"inner.levels: expected int"):
        load_config(Outer, None, ["inner.levels=abc"])
    with pytest.raises(ConfigError, match=r"enabled: expected true or false"):
        load_config(Outer, None, ["enabled=maybe"])


def test_bad_override_syntax() -> None:
    with pytest.raises(ConfigError, match=r"must look like key=value"):
        load_config(Outer, None, ["levels"])


def test_saved_run_config(tmp_path: Path) -> None:
    path = save_run_config(tmp_path, Outer())
    doc = yaml.safe_load(path.read_text())
    assert doc["config"]["inner"]["levels"] == 5
    assert doc["git_revision"]
    assert "numpy" in doc["environment"]["packages"]
