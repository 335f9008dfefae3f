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
