"""Robot configuration files (TOML): shipped under ``robots/configs/`` or given by path.

Values are checked on load; a :class:`~ultrasound.errors.ConfigError` names the file,
the key and the allowed range.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

from ultrasound.errors import ConfigError

__all__ = ["config_dir", "available_configs", "load_config", "number", "integer"]


def config_dir() -> Path:
    """Folder of the shipped robot configurations."""
    return Path(__file__).resolve().parent / "configs"


def available_configs() -> list[str]:
    """Names of the shipped configurations (file stems)."""
    return sorted(p.stem for p in config_dir().glob("*.toml"))


def load_config(name_or_path) -> tuple[dict, str]:
    """Parse a shipped configuration (by name) or a TOML file; returns ``(document, where)``.

    Example
    -------
    >>> doc, where = load_config("rhinous2-base")
    >>> doc["base"]["wheel_diameter"], where
    (0.3, 'robots/configs/rhinous2-base.toml')
    """
    s = str(name_or_path)
    if s.endswith(".toml") or "/" in s:
        path = Path(s)
        where = str(path)
    else:
        path = config_dir() / f"{s}.toml"
        where = f"robots/configs/{s}.toml"
        if not path.is_file():
            raise ConfigError(f"unknown robot configuration {s!r}; shipped: {', '.join(available_configs())}")
    if not path.is_file():
        raise ConfigError(f"configuration file {s!r} does not exist")
    try:
        return tomllib.loads(path.read_text()), where
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from None


def _get(table: dict, key: str, where: str, default):
    if key not in table:
        if default is None:
            raise ConfigError(f"{where}: missing key {key!r}")
        return default
    return table[key]


def number(table: dict, key: str, where: str, lo: float, hi: float, default=None, unit: str = "") -> float:
    """``table[key]`` as a float inside ``[lo, hi]``, else :class:`ConfigError`."""
    v = _get(table, key, where, default)
    u = f" {unit}" if unit else ""
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
        raise ConfigError(f"{where}: {key} = {v!r}{u} must be a number in [{lo:g}, {hi:g}]{u}")
    return float(v)


def integer(table: dict, key: str, where: str, lo: int, hi: int, default=None) -> int:
    """``table[key]`` as an int inside ``[lo, hi]``, else :class:`ConfigError`."""
    v = _get(table, key, where, default)
    if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
        raise ConfigError(f"{where}: {key} = {v!r} must be an integer in [{lo}, {hi}]")
    return int(v)
