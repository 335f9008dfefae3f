"""``rhinous vo``, ``rhinous dataset`` and ``rhinous metrics`` end to end."""

import csv
import json

import cv2
import numpy as np
import pytest

from fusion.cli import main
from robots.vision.blur import motion_blur
from robots.vision.metrics import write_ply
from robots.vision.render import GratingFloor


def test_metrics_command(tmp_path, capsys):
    truth = np.array([[0, 0, 0], [0.1, 0, 0], [0.2, 0, 0], [0.3, 0, 0]], float)
    rec = np.array([[0.005, 0, 0], [0.1, 0.015, 0], [1.0, 1.0, 0.0]])
    write_ply(tmp_path / "rec.ply", rec)
    write_ply(tmp_path / "truth.ply", truth, binary=False)
    assert main(["metrics", str(tmp_path / "rec.ply"), str(tmp_path / "truth.ply"), "--threshold", "0.02",
                 "--json", str(tmp_path / "m.json")]) == 0
    d = json.loads(capsys.readouterr().out)
    assert d["accuracy"] == pytest.approx(2 / 3) and d["completeness"] == pytest.approx(0.5)
    assert json.loads((tmp_path / "m.json").read_text()) == d
    write_ply(tmp_path / "mm.ply", truth * 1000 + np.arange(12).reshape(4, 3))
    assert main(["metrics", str(tmp_path / "mm.ply"), str(tmp_path / "truth.ply")]) == 1
    assert "units" in capsys.readouterr().err


def test_vo_simulate_then_vo_on_the_frames(tmp_path, capsys):
    sim = tmp_path / "sim"
    assert main(["vo", "--simulate", "--no-failures", "--length", "0.4", "--save-frames", "--out", str(sim)]) == 0
    summary = json.loads((sim / "summary.json").read_text())
    err = summary["end_point_error_compensated"]
    assert abs(err["x_m"]) < 0.02 and abs(err["y_m"]) < 0.02
    assert summary["failures"] == [] and summary["gr_map"] > 0.8
    assert (sim / "mosaic.png").is_file() and (sim / "calib.toml").is_file()
    real = tmp_path / "real"
    assert main(["vo", str(sim / "frames"), "--calib", str(sim / "calib.toml"), "--out", str(real)]) == 0
    with (real / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == summary["frames"]
    end = json.loads((real / "summary.json").read_text())["end_pose"]
    assert float(rows[-1]["x_m"]) == pytest.approx(end["x_m"], abs=1e-6)
    assert end["x_m"] == pytest.approx(summary["end_pose"]["x_m"], abs=1e-6)  # same frames, same answer
    assert main(["vo", str(sim / "frames"), "--out", str(real)]) == 1
    assert "--calib" in capsys.readouterr().err


def test_dataset_command(tmp_path, capsys):
    img = GratingFloor(x_range=(0, 0.2), y_range=(0, 0.25), printed_texture=True, seed=2).image
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(8):                       # 10 fps: 0.0 .. 0.7 s
        cv2.imwrite(str(frames / f"{i:02d}.png"), motion_blur(img, 20 if i == 0 else 0))
    (tmp_path / "labels.csv").write_text("kind,t_start,t_end\nrotation,0.0,0.45\ntransition,0.45,0.8\n")
    out = tmp_path / "ds"
    assert main(["dataset", str(frames), "--labels", str(tmp_path / "labels.csv"), "--out", str(out),
                 "--settle", "0.2"]) == 0
    assert sorted(p.name for p in (out / "images").iterdir()) == ["01.png", "02.png", "03.png", "04.png"]
    assert "kept 4 of 8" in capsys.readouterr().out
    assert main(["dataset", str(frames), "--labels", str(tmp_path / "none.csv"), "--out", str(out)]) == 1
