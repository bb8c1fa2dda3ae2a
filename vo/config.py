"""Layered configs: dataclass defaults, then a YAML file, then ``key=value`` overrides.

Configs are frozen dataclasses (nested dataclasses for sections). Unknown keys are refused with
the list of known ones, values are converted to the field's type, and every run saves the merged
config beside its outputs together with the git revision and the software environment.
"""

from __future__ import annotations

import dataclasses
import os
import platform
import subprocess
import sys
import types
import typing
from importlib import metadata
from pathlib import Path
from typing import Any, TypeVar

import yaml

from vo.errors import ConfigError

C = TypeVar("C")


def _field_types(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _convert(value: Any, annotation: Any, key: str) -> Any:
    """Convert a YAML or command-line value to ``annotation`` (dataclass, Optional, list, scalar)."""
    origin = typing.get_origin(annotation)
    args = typing.get_args(annotation)
    if origin in (typing.Union, types.UnionType):
        if value is None or (isinstance(value, str) and value.lower() in ("none", "null")):
            if type(None) in args:
                return None
        inner = [a for a in args if a is not type(None)]
        return _convert(value, inner[0], key)
    if dataclasses.is_dataclass(annotation):
        if not isinstance(value, dict):
            raise ConfigError(f"{key}: expected a section (mapping), got {value!r}")
        return _build(annotation, value, prefix=f"{key}.")
    if origin in (list, tuple):
        if isinstance(value, str):
            value = yaml.safe_load(value) if value.startswith("[") else [v for v in value.split(",") if v]
        if not isinstance(value, list | tuple):
            raise ConfigError(f"{key}: expected a list, got {value!r}")
        item = args[0] if args else Any
        converted = [_convert(v, item, key) for v in value]
        return tuple(converted) if origin is tuple else converted
    if annotation is bool:
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "yes", "on", "1", "false", "no", "off", "0"):
            return value.lower() in ("true", "yes", "on", "1")
        raise ConfigError(f"{key}: expected true or false, got {value!r}")
    if annotation in (int, float, str):
        try:
            if annotation is int and isinstance(value, float) and not value.is_integer():
                raise ValueError
            return annotation(value)
        except (TypeError, ValueError):
            raise ConfigError(f"{key}: expected {annotation.__name__}, got {value!r}") from None
    return value


def _build(cls: type[C], values: dict[str, Any], prefix: str = "") -> C:
    types_ = _field_types(cls)
    unknown = sorted(set(values) - set(types_))
    if unknown:
        raise ConfigError(f"unknown config key {prefix}{unknown[0]}; known keys: {', '.join(prefix + k for k in types_)}")
    kwargs = {}
    for name, value in values.items():
        kwargs[name] = _convert(value, types_[name], prefix + name)
    base = cls()
    for name in types_:
        if name not in kwargs and dataclasses.is_dataclass(getattr(base, name)):
            kwargs[name] = getattr(base, name)
    return dataclasses.replace(base, **kwargs)


def _merge(base: dict[str, Any], update: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out


def parse_overrides(pairs: list[str]) -> dict[str, Any]:
    """``["a.b=1", "c=x"]`` as a nested dict of YAML-parsed values."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, raw = pair.partition("=")
        if not sep or not key:
            raise ConfigError(f"override {pair!r} must look like key=value")
        try:
            value = yaml.safe_load(raw) if raw else ""
        except yaml.YAMLError:
            value = raw
        node = out
        parts = key.split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return out


def load_config(cls: type[C], path: str | os.PathLike | None = None, overrides: list[str] | None = None) -> C:
    """Defaults of ``cls``, updated by the YAML file at ``path``, updated by ``key=value`` overrides."""
    values: dict[str, Any] = {}
    if path is not None:
        path = Path(path)
        if not path.is_file():
            raise ConfigError(f"{path}: config file not found")
        try:
            loaded = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise ConfigError(f"{path}: not valid YAML ({exc})") from None
        if not isinstance(loaded, dict):
            raise ConfigError(f"{path}: the top level must be a mapping of keys")
        values = loaded
    values = _merge(values, parse_overrides(overrides or []))
    try:
        return _build(cls, values)
    except ConfigError as exc:
        where = f"{path}: " if path is not None else ""
        raise ConfigError(f"{where}{exc}") from None


def config_to_dict(config: Any) -> dict[str, Any]:
    """Plain nested dict of a config dataclass (tuples become lists), ready for YAML or JSON."""
    def plain(v: Any) -> Any:
        if isinstance(v, tuple | list):
            return [plain(x) for x in v]
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        if isinstance(v, Path):
            return str(v)
        return v

    return plain(dataclasses.asdict(config))


def git_revision(start: str | os.PathLike | None = None) -> str:
    """``git describe``-style revision of the source tree (with ``-dirty``), or ``'unknown'``."""
    cwd = Path(start) if start else Path(__file__).resolve().parent
    try:
        rev = subprocess.run(
            ["git", "describe", "--always", "--dirty", "--abbrev=12"],
            cwd=cwd, capture_output=True, text=True, timeout=5, check=True,
        ).stdout.strip()
        return rev or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


_PACKAGES = ("numpy", "opencv-python-headless", "onnxruntime", "gtsam", "open3d-cpu", "open3d",
             "rerun-sdk", "evo", "scipy", "torch", "onnx")


def environment() -> dict[str, Any]:
    """Python, platform and the versions of the libraries that shape results."""
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return {
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "packages": versions,
        "argv": sys.argv,
        "env": {k: v for k, v in os.environ.items() if k in ("ATEN_CPU_CAPABILITY", "OMP_NUM_THREADS", "KITTI_ROOT")},
    }


def save_run_config(out_dir: str | os.PathLike, config: Any, name: str = "config.yaml") -> Path:
    """Write ``config.yaml`` (merged config, git revision, environment) into ``out_dir``."""
    from vo.trajectory_io import atomic_write_text

    out = Path(out_dir) / name
    doc = {"config": config_to_dict(config), "git_revision": git_revision(), "environment": environment()}
    atomic_write_text(out, yaml.safe_dump(doc, sort_keys=False))
    return out
