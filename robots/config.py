"""Robot configuration files (TOML): shipped under ``robots/configs/`` or given by path.

Values are checked on load with :class:`ultrasound.config.TomlChecker` (settings declared
with :func:`ultrasound.config.setting` on the config dataclasses carry their default, range
and unit in one place); a :class:`~ultrasound.errors.ConfigError` names the file, the table
and key, and the allowed range.
"""

from __future__ import annotations

from pathlib import Path

from ultrasound.config import TomlChecker, read_toml, shipped_names

__all__ = ["config_dir", "available_configs", "load_config"]


def config_dir() -> Path:
    """Folder of the shipped robot configurations."""
    return Path(__file__).resolve().parent / "configs"


def available_configs() -> list[str]:
    """Names of the shipped configurations (file stems)."""
    return shipped_names(config_dir())


def load_config(name_or_path) -> tuple[dict, str]:
    """Parse a shipped configuration (by name) or a TOML file; returns ``(document, where)``.

    Example
    -------
    >>> doc, where = load_config("rhinous2-base")
    >>> doc["base"]["wheel_diameter"], where
    (0.3, 'robots/configs/rhinous2-base.toml')
    """
    s = str(name_or_path)
    return read_toml(s, config_dir(), what="robot configuration", label=f"robots/configs/{s}.toml")
