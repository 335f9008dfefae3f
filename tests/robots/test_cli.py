"""rhinous robot / winch / arm --sim: run through the real entry point, summary.json figures."""

import json
from pathlib import Path

import numpy as np
import pytest

from fusion.cli import main
from fusion.cli.robot import load_drive_script
from robots.config import config_dir
from ultrasound.errors import ConfigError

EXAMPLE = config_dir() / "drive-example.toml"


def test_robot_drive_writes_summary(tmp_path, capsys):
    assert main(["robot", "--sim", "drive", str(EXAMPLE), "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    out = capsys.readouterr().out
    assert "final odometry" in out and "watchdog stop" in out
    assert s["watchdog_stops"] == 1
    # 1 m, quarter turn, 1 m: the odometry believes a 0.60 m track, the plant scrubs to 0.62 m
    assert s["final_pose"]["x_m"] == pytest.approx(1.0, abs=0.03)
    assert s["final_pose"]["y_m"] == pytest.approx(1.0, abs=0.03)
    assert s["true_pose"]["theta_rad"] == pytest.approx(s["final_pose"]["theta_rad"] * 0.60 / 0.62, rel=2e-3)
    assert 0.01 < s["odometry_error"]["position_m"] < 0.1


def test_winch_lower_reports_depth_error_and_slip(tmp_path):
    assert main(["winch", "--sim", "lower", "1.2", "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert abs(s["depth_error_m"]) <= 0.002 and s["slip_reported"] is True
    assert s["slip_ratio_measured"] == pytest.approx(0.25, abs=0.01)


def test_winch_refusals_are_clean_errors(tmp_path, capsys):
    assert main(["winch", "--sim", "lower", "3.9"]) == 1
    assert "outside [0, 3.8] m" in capsys.readouterr().err
    assert main(["winch", "--sim", "lower", "0.5", "--offset", "0", "0.01", "--out", str(tmp_path)]) == 1
    assert "lowering refused" in capsys.readouterr().err
    assert not (tmp_path / "summary.json").exists()
    assert main(["winch", "lower", "0.5"]) == 1
    assert "--sim" in capsys.readouterr().err


def test_arm_trajectory_summary_and_samples(tmp_path):
    assert main(["arm", "--sim", "trajectory", "--rotation-speed", "90", "--rate", "10",
                 "--out", str(tmp_path)]) == 0
    s = json.loads((tmp_path / "summary.json").read_text())
    assert [m["label"] for m in s["motions"]].count("rotation") == 2
    assert max(s["max_joint_tracking_error_deg"]) < 0.5
    z = np.load(tmp_path / "trajectory.npz")
    assert z["q"].shape == (s["n_samples"], 3) and set(z["labels"]) == {"rotation", "transition"}


def test_drive_script_errors(tmp_path):
    p = Path(tmp_path) / "s.toml"
    p.write_text("[[step]]\nv = 0.1\n")
    with pytest.raises(ConfigError, match=r"\[step 1\] duration is missing"):
        load_drive_script(p)
    p.write_text("[[step]]\nv = 0.1\nomgea = 0.5\nduration = 1.0\n")     # misspelt key: refused, not ignored
    with pytest.raises(ConfigError, match=r"\[step 1\] has unknown key\(s\) \['omgea'\]; allowed: .*'omega'"):
        load_drive_script(p)
    p.write_text("[step]\nv = 0.1\nduration = 1.0\n")                     # [step] where [[step]] is meant
    with pytest.raises(ConfigError, match=r"\[step\] is a single table.*\[\[step\]\]"):
        load_drive_script(p)
    p.write_bytes(b"\xff[[step]]\nduration = 1.0\n")
    with pytest.raises(ConfigError, match="not UTF-8"):
        load_drive_script(p)
    p.write_text("x = 1\n")
    with pytest.raises(ConfigError, match=r"top level has unknown key\(s\) \['x'\]"):
        load_drive_script(p)
    p.write_text("# no steps\n")
    with pytest.raises(ConfigError, match=r"\[\[step\]\]"):
        load_drive_script(p)
    assert main(["robot", "--sim", "drive", str(p)]) == 1
