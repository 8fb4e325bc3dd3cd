"""Loading presets: TOML file -> checked dict -> `Config`, with `--set section.key=value` overrides."""

from __future__ import annotations

import dataclasses
import tomllib
import typing
from pathlib import Path
from typing import Any

from .sections import (CONFIG_DIR, Config, ConfigError, DataConfig, EvalConfig, LLMConfig,
                       ModelConfig, TrainConfig)

__all__ = ["load_config", "apply_overrides", "config_from_dict", "config_to_dict", "preset_path",
           "list_presets"]

_SECTIONS = {"data": DataConfig, "model": ModelConfig, "llm": LLMConfig,
             "train": TrainConfig, "eval": EvalConfig}
_TOP = ("name", "description")


def _check_value(where: str, key: str, tp: Any, value: Any) -> Any:
    origin = typing.get_origin(tp)
    if origin is tuple:
        (elem, _) = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: {key} must be a list of {elem.__name__}, got {value!r}")
        return tuple(_check_value(where, f"{key}[{i}]", elem, v) for i, v in enumerate(value))
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: {key} must be a bool, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: {key} must be an int, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: {key} must be a float, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: {key} must be a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {tp}")


def _section(where: str, cls, values: dict[str, Any], name: str = "",
             sources: dict[str, str] | None = None):
    """A section dataclass from `values`; an error names the `--set` (in `sources`, by key)
    that gave the offending value, else `where`."""
    sources = sources or {}
    hints = typing.get_type_hints(cls)
    valid = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(values) - set(valid))
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown}; valid keys: {valid}")
    prefix = f"{name}." if name else ""
    checked = {k: _check_value(sources.get(k, where), prefix + k, hints[k], v)
               for k, v in values.items()}
    try:
        return cls(**checked)
    except ConfigError as e:
        raise ConfigError(f"{sources.get(e.key, where)}: {e}", key=e.key) from None


def config_from_dict(raw: dict[str, Any], where: str = "<config>",
                     overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Builds a Config from a nested dict and `section.key=value` overrides, rejecting
    unknown sections and keys; an error in an overridden value names its `--set`."""
    raw, sources = _apply_overrides(raw, overrides)
    valid = list(_TOP) + list(_SECTIONS)
    unknown = sorted(set(raw) - set(valid))
    if unknown:
        raise ConfigError(f"{where}: unknown section(s) or key(s) {unknown}; valid: {valid}")
    sections = {}
    for name, cls in _SECTIONS.items():
        values = raw.get(name, {})
        if not isinstance(values, dict):
            raise ConfigError(f"{where}: [{name}] must be a table")
        sections[name] = _section(f"{where} [{name}]", cls, values, name,
                                  {k: v for (sec, k), v in sources.items() if sec == name})
    top = {k: _check_value(where, k, str, raw[k]) for k in _TOP if k in raw}
    try:
        return Config(**top, **sections)
    except ConfigError as e:
        raise ConfigError(f"{where}: {e}") from None


def config_to_dict(cfg: Config) -> dict[str, Any]:
    """A JSON/TOML-ready nested dict (tuples become lists)."""
    def plain(v):
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        return v
    out: dict[str, Any] = {k: getattr(cfg, k) for k in _TOP}
    for name in _SECTIONS:
        sec = getattr(cfg, name)
        out[name] = {f.name: plain(getattr(sec, f.name)) for f in dataclasses.fields(sec)}
    return out


def _parse_literal(text: str) -> Any:
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def apply_overrides(raw: dict[str, Any], overrides: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """Applies `section.key=value` overrides to a raw nested dict (returns a copy)."""
    return _apply_overrides(raw, overrides)[0]


def _apply_overrides(raw, overrides):
    """(the overridden copy of raw, {(section, key): "--set section.key=value"})."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in raw.items()}
    sources: dict[tuple[str, str], str] = {}
    for item in overrides or ():
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected section.key=value")
        path, text = item.split("=", 1)
        parts = path.strip().split(".")
        value = _parse_literal(text.strip())
        if len(parts) == 1 and parts[0] in _TOP:
            out[parts[0]] = value
            continue
        if len(parts) == 2 and parts[0] in out and not isinstance(out[parts[0]], dict):
            raise ConfigError(f"--set {item!r}: [{parts[0]}] is not a table")
        if len(parts) != 2 or parts[0] not in _SECTIONS:
            raise ConfigError(
                f"--set {item!r}: expected section.key with section in {list(_SECTIONS)}")
        sec, key = parts
        valid = [f.name for f in dataclasses.fields(_SECTIONS[sec])]
        if key not in valid:
            raise ConfigError(f"--set {item!r}: unknown key {sec}.{key}; valid keys: {valid}")
        out.setdefault(sec, {})[key] = value
        sources[(sec, key)] = f"--set {item.strip()}"
    return out, sources


def list_presets() -> list[str]:
    return sorted(p.stem for p in CONFIG_DIR.glob("*.toml"))


def preset_path(name_or_path: str | Path) -> Path:
    """A preset name (`pangumotion`) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        if not p.exists():
            raise ConfigError(f"config file {p} does not exist")
        return p
    cand = CONFIG_DIR / f"{name_or_path}.toml"
    if not cand.exists():
        raise ConfigError(f"no preset named {name_or_path!r}; presets: {list_presets()}")
    return cand


def load_config(name_or_path: str | Path, overrides: list[str] | tuple[str, ...] = ()) -> Config:
    """Loads a preset by name or path, with `section.key=value` overrides."""
    path = preset_path(name_or_path)
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML: {e}") from None
    return config_from_dict(raw, where=str(path), overrides=overrides)
