"""Typed configuration: frozen dataclasses loaded from TOML presets in `configs/`.

A preset is a TOML file with the sections `[data]`, `[model]`, `[llm]`, `[train]`, `[eval]` and
the optional top-level keys `name` and `description`. Every key is optional (the defaults are the
upstream PanguMotion values); an unknown key or a value of the wrong type is rejected with an
error that names the file, the key and the valid keys.

Overrides: `--set section.key=value`, where value is a TOML literal (`3`, `1e-4`, `true`,
`[25, 24]`, `"pangu"`); a bare word is taken as a string.
"""

from .loading import (apply_overrides, config_from_dict, config_to_dict, list_presets, load_config,
                      preset_path)
from .sections import (CONFIG_DIR, Config, ConfigError, DataConfig, EvalConfig, LLMConfig,
                       ModelConfig, TrainConfig)

__all__ = [
    "ConfigError", "DataConfig", "ModelConfig", "LLMConfig", "TrainConfig", "EvalConfig",
    "Config", "load_config", "apply_overrides", "config_from_dict", "config_to_dict",
    "preset_path", "list_presets", "CONFIG_DIR",
]
