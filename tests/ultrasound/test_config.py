"""The shared TOML reader and checker: every error names the file, the key and the range."""

import pytest

from ultrasound import ConfigError
from ultrasound.array import load_probe
from ultrasound.config import TomlChecker, read_toml, shipped_names


def test_read_toml_by_path_and_by_name(tmp_path):
    (tmp_path / "a.toml").write_text("[t]\nx = 1\n")
    doc, where = read_toml(tmp_path / "a.toml", tmp_path)
    assert doc == {"t": {"x": 1}} and where.endswith("a.toml")
    doc, where = read_toml("a", tmp_path, what="scene", label="pkg/a.toml")
    assert where == "pkg/a.toml" and shipped_names(tmp_path) == ["a"]
    with pytest.raises(ConfigError, match="unknown scene 'b'; shipped: a"):
        read_toml("b", tmp_path, what="scene")
    with pytest.raises(ConfigError, match="does not exist"):
        read_toml(tmp_path / "missing.toml", tmp_path)
    (tmp_path / "bad.toml").write_text("x = [")
    with pytest.raises(ConfigError, match="bad.toml: not valid TOML"):
        read_toml(tmp_path / "bad.toml", tmp_path)


def test_checker_messages():
    ck = TomlChecker("f.toml")
    t = {"n": 3, "v": [1, 2], "s": "up", "flag": True}
    assert ck.number(t, "sec", "n", int, 1, 5) == 3
    assert ck.number(t, "sec", "absent", float, 0, 1, 0.5) == 0.5
    with pytest.raises(ConfigError, match=r"f.toml: \[sec\] n = 3 m is outside the allowed range \[4, 5\] m"):
        ck.number(t, "sec", "n", float, 4, 5, unit="m")
    with pytest.raises(ConfigError, match=r"\[sec\] flag = True must be a number"):
        ck.number(t, "sec", "flag")
    with pytest.raises(ConfigError, match=r"\[sec\] gone is missing"):
        ck.number(t, "sec", "gone")
    with pytest.raises(ConfigError, match="3 finite numbers"):
        ck.vec3(t, "sec", "v")
    with pytest.raises(ConfigError, match="must be one of 'down'"):
        ck.string(t, "sec", "s", ("down",))
    with pytest.raises(ConfigError, match=r"\[sec\] has unknown key\(s\) \['flag'\]"):
        ck.known(t, "sec", {"n", "v", "s"})


def test_probe_typo_is_caught(tmp_path):
    p = tmp_path / "typo.toml"
    p.write_text('[probe]\nkind = "linear"\n[array]\nn_elements = 8\npitch = 1e-3\nf0 = 5e6\nbandwdth = 0.5\n')
    with pytest.raises(ConfigError, match=r"typo.toml: \[array\] has unknown key\(s\) \['bandwdth'\]"):
        load_probe(p)


def test_settings_default_and_range_live_on_the_dataclass(tmp_path):
    """A config file that gives only the required keys gets the dataclass defaults (one source),
    and an out-of-range or wrongly typed value is refused with its range."""
    import dataclasses

    from robots.winch import LatticeConfig, RotationConfig, WinchConfig, load_winch_config

    req = {cls: {f.name: f.default for f in dataclasses.fields(cls) if f.metadata.get("required")}
           for cls in (WinchConfig, RotationConfig, LatticeConfig)}
    text = "".join(f"[{t}]\n" + "".join(f"{k} = {v!r}\n" for k, v in req[c].items())
                   for t, c in (("winch", WinchConfig), ("rotation", RotationConfig), ("lattice", LatticeConfig)))
    p = tmp_path / "w.toml"
    p.write_text(text)
    assert load_winch_config(p) == (WinchConfig(), RotationConfig(), LatticeConfig())
    ck = TomlChecker("w.toml")
    with pytest.raises(ConfigError, match=r"w.toml: \[winch\] max_depth = 200.0 m is outside the allowed range"):
        ck.fields({**req[WinchConfig], "max_depth": 200.0}, "winch", WinchConfig)
    with pytest.raises(ConfigError, match=r"\[winch\] max_iterations = 2.5 must be an integer"):
        ck.fields({**req[WinchConfig], "max_iterations": 2.5}, "winch", WinchConfig)
