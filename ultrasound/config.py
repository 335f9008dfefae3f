"""Reading and checking the project's TOML configuration files (probes, scenes, robots, frames).

One place for the rules every configuration follows: a file is given by path or by the
name of a file shipped in a package folder; every value is checked on load, and an error
names the file, the table and key, and the allowed range.

Examples
--------
>>> doc = {"array": {"pitch": 2.5e-3, "n_elements": 7}}
>>> ck = TomlChecker("my-probe.toml")
>>> ck.number(doc["array"], "array", "pitch", float, 1e-6, 0.1, unit="m")
0.0025
>>> ck.number(doc["array"], "array", "n_elements", int, 1, 6)
Traceback (most recent call last):
...
ultrasound.errors.ConfigError: my-probe.toml: [array] n_elements = 7 is outside the allowed range [1, 6]
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from pathlib import Path

from .errors import ConfigError

__all__ = ["read_toml", "shipped_names", "TomlChecker", "setting"]


def setting(default, *, lo=-math.inf, hi=math.inf, unit: str = "", required: bool = False):
    """A dataclass field that a configuration file sets: its default, allowed range and unit.

    The one place a setting's default and range are written: the dataclass uses the default
    when built in code, :meth:`TomlChecker.fields` uses default, range and unit when reading a
    file. ``required=True``: a file must give the value (a physical dimension of the rig, say),
    although code may rely on the default.

    Examples
    --------
    >>> from dataclasses import dataclass
    >>> @dataclass(frozen=True)
    ... class Drum:
    ...     diameter: float = setting(0.06, lo=1e-3, hi=1.0, unit="m", required=True)
    ...     turns: int = setting(10, lo=1, hi=100)
    >>> Drum(**TomlChecker("winch.toml").fields({"diameter": 0.05}, "drum", Drum))
    Drum(diameter=0.05, turns=10)
    >>> TomlChecker("winch.toml").fields({"diameter": 5.0}, "drum", Drum)
    Traceback (most recent call last):
    ...
    ultrasound.errors.ConfigError: winch.toml: [drum] diameter = 5.0 m is outside the allowed range [0.001, 1] m
    """
    return dataclasses.field(default=default, metadata={"lo": lo, "hi": hi, "unit": unit, "required": required})


def shipped_names(folder) -> list[str]:
    """Stems of the ``*.toml`` files in ``folder`` (a Path or importlib Traversable)."""
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def read_toml(name_or_path, folder, *, what: str = "configuration", label: str | None = None) -> tuple[dict, str]:
    """Parse a TOML file given by path, or by the name of a file shipped in ``folder``.

    Parameters
    ----------
    name_or_path : str or path-like
        A path (anything ending in ``.toml``, containing a ``/`` or existing on disk) or the
        stem of a shipped file.
    folder : Path or Traversable
        Where the shipped files live.
    what : str
        What the file describes, for messages ("probe", "scene", ...).
    label : str, optional
        How to name a shipped file in messages (default ``folder/name.toml``).

    Returns
    -------
    document, where : dict, str
        The parsed document and the file's name for error messages.

    Raises
    ------
    ConfigError
        Unknown name (listing the shipped ones), missing or unreadable file, invalid TOML.
    """
    s = str(name_or_path)
    if s.endswith(".toml") or "/" in s or Path(s).exists():
        path, where = Path(s), s
        if not path.is_file():
            raise ConfigError(f"{what} file {s!r} does not exist")
    else:
        path = folder / f"{s}.toml"
        where = label or f"{getattr(folder, 'name', folder)}/{s}.toml"
        if not path.is_file():
            raise ConfigError(f"unknown {what} {s!r}; shipped: {', '.join(shipped_names(folder)) or 'none'}")
    try:
        text = path.read_bytes().decode("utf-8")
    except OSError as exc:
        raise ConfigError(f"{where}: cannot read the {what} file: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{where}: the {what} file is not UTF-8 text (byte {exc.start} = "
                          f"0x{exc.object[exc.start]:02x}); TOML files must be UTF-8") from None
    try:
        return tomllib.loads(text), where
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML: {exc}") from None


def _kind(v) -> str:
    """How a TOML value's type reads in a message ("an integer", "a string", ...)."""
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string", list: "an array",
            dict: "a table"}.get(type(v), f"a {type(v).__name__}")


class TomlChecker:
    """Typed, range-checked access to the tables of one TOML document.

    Every failure is a :class:`~ultrasound.errors.ConfigError` reading
    ``"<where>: [<section>] <key> ..."``.
    """

    def __init__(self, where: str):
        self.where = where

    @staticmethod
    def _full(section: str, key: str) -> str:
        return f"[{section}] {key}" if section else key

    def err(self, key: str, msg: str) -> ConfigError:
        """A ConfigError about ``key`` (already qualified with its section)."""
        return ConfigError(f"{self.where}: {key} {msg}")

    def _get(self, table: dict, section: str, key: str, default):
        if key not in table:
            if default is None:
                raise self.err(self._full(section, key), "is missing")
            return default, True
        return table[key], False

    def number(self, table: dict, section: str, key: str, typ=float, lo=-math.inf, hi=math.inf,
               default=None, unit: str = ""):
        """``table[key]`` as ``typ`` (float or int) inside ``[lo, hi]``; ``default`` if absent."""
        v, absent = self._get(table, section, key, default)
        if absent:
            return v
        full = self._full(section, key)
        u = f" {unit}" if unit else ""
        if isinstance(v, bool) or not isinstance(v, (int, float)) or (typ is int and not isinstance(v, int)):
            raise self.err(full, f"= {v!r} must be {'an integer' if typ is int else 'a number'}")
        if not (math.isfinite(v) and lo <= v <= hi):
            raise self.err(full, f"= {v!r}{u} is outside the allowed range [{lo:g}, {hi:g}]{u}")
        return typ(v)

    def fields(self, table: dict, section: str, cls) -> dict:
        """Keyword arguments for the dataclass ``cls`` from ``table``: each field declared with
        :func:`setting`, as its annotated type (``int`` or ``float``), checked against its range;
        an absent key takes the field's default unless the setting is ``required``. Fields
        without a :func:`setting` are left to the caller."""
        hints = typing.get_type_hints(cls)
        out = {}
        for f in dataclasses.fields(cls):
            m = f.metadata
            if "lo" not in m:
                continue
            typ = hints[f.name]
            if typ not in (int, float):
                raise TypeError(f"setting {cls.__name__}.{f.name} must be int or float, not {typ!r}")
            out[f.name] = self.number(table, section, f.name, typ, m["lo"], m["hi"],
                                      None if m["required"] else f.default, m["unit"])
        return out

    def vec3(self, table: dict, section: str, key: str, lim: float = 10.0, default=None) -> list[float]:
        """``table[key]`` as 3 finite floats with ``|value| <= lim``."""
        v, absent = self._get(table, section, key, default)
        if absent:
            return [float(x) for x in v]
        if not isinstance(v, list) or len(v) != 3 or not all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) and abs(x) <= lim
                for x in v):
            raise self.err(self._full(section, key),
                           f"= {v!r} must be 3 finite numbers (x, y, z) with |value| <= {lim:g}")
        return [float(x) for x in v]

    def string(self, table: dict, section: str, key: str, choices=None, default=None) -> str:
        """``table[key]`` as a string, one of ``choices`` when given."""
        v, absent = self._get(table, section, key, default)
        if absent:
            return v
        full = self._full(section, key)
        if not isinstance(v, str):
            raise self.err(full, f"= {v!r} must be a string")
        if choices is not None and v not in choices:
            raise self.err(full, f"= {v!r} must be one of {', '.join(map(repr, choices))}")
        return v

    def table(self, doc: dict, section: str) -> dict:
        """The sub-table ``doc[section]``, which must exist."""
        t = doc.get(section)
        if t is None:
            raise ConfigError(f"{self.where}: missing the [{section}] table")
        self._is_table(t, section)
        return t

    def _is_table(self, table, section: str) -> None:
        """Refuse a value that is not a table where ``[section]`` must be one."""
        if isinstance(table, dict):
            return
        name = f"[{section}]" if section else "the document"
        if isinstance(table, list):
            raise self.err(name, f"is an array ([[{section}]] or a list), but must be a single [{section}] table")
        raise self.err(name, f"= {table!r} must be a table ([{section}] with keys), not {_kind(table)}")

    def optional_table(self, doc: dict, section: str) -> dict | None:
        """The sub-table ``doc[section]`` or None when absent; a scalar or an array of tables
        (``[[section]]``) in its place is refused."""
        if section not in doc:
            return None
        self._is_table(doc[section], section)
        return doc[section]

    def tables(self, doc: dict, section: str, default=()) -> list[dict]:
        """The array of tables ``[[section]]`` (``default`` when absent, a list of dicts).

        A single ``[section]`` table where ``[[section]]`` is meant is refused rather than
        dropped, and so is a scalar or a list holding anything but tables.

        Examples
        --------
        >>> TomlChecker("scene.toml").tables({"wall": {"size": [1, 1]}}, "wall")
        Traceback (most recent call last):
        ...
        ultrasound.errors.ConfigError: scene.toml: [wall] is a single table, but must be an array of tables: write [[wall]] for each one
        """
        if section not in doc:
            return [dict(t) for t in default]
        v = doc[section]
        if isinstance(v, dict):
            raise self.err(f"[{section}]", f"is a single table, but must be an array of tables: write "
                                           f"[[{section}]] for each one")
        if not isinstance(v, list):
            raise self.err(f"[[{section}]]", f"= {v!r} must be an array of tables, not {_kind(v)}")
        for i, t in enumerate(v):
            if not isinstance(t, dict):
                raise self.err(f"[[{section}]] entry {i}", f"= {t!r} must be a table, not {_kind(t)}")
        return v

    def known(self, table: dict, section: str, allowed) -> None:
        """Refuse keys of ``table`` that are not in ``allowed`` (catches typos), and a
        ``table`` that is not a table at all (``scene = 5`` where ``[scene]`` is meant)."""
        self._is_table(table, section)
        extra = sorted(set(table) - set(allowed))
        if extra:
            raise self.err(f"[{section}]" if section else "top level",
                           f"has unknown key(s) {extra}; allowed: {sorted(allowed)}")
