"""Blur degree D (Eq. 5.1) and SfM dataset selection (thesis Section 5.2)."""

import csv

import cv2
import numpy as np
import pytest

from robots.vision.blur import blur_degree, blur_map, motion_blur, singular_value_share
from robots.vision.dataset import MotionLabel, create_dataset, load_labels, select_images
from robots.vision.render import GratingFloor
from ultrasound.errors import ConfigError, ParameterError, ShapeError


@pytest.fixture(scope="module")
def sharp():
    floor = GratingFloor(x_range=(0.0, 0.24), y_range=(0.0, 0.32), printed_texture=True, seed=4)
    return floor.image


def test_singular_value_share_known_cases():
    rng = np.random.default_rng(0)
    assert singular_value_share(np.outer(rng.uniform(1, 2, 30), rng.uniform(1, 2, 40)), k=1) == pytest.approx(1.0)
    eye = np.eye(20) * 5.0
    assert singular_value_share(eye, k=5) == pytest.approx(0.25)   # equal singular values
    with pytest.raises(ParameterError):
        singular_value_share(eye, k=0)
    with pytest.raises(ShapeError):
        singular_value_share(np.zeros((2, 3, 4, 5)))


@pytest.mark.parametrize("angle", [0.0, 0.7, np.pi / 2])
def test_blur_degree_monotonic_in_blur_length(sharp, angle):
    lengths = [0, 3, 6, 12, 24]
    d = [blur_degree(motion_blur(sharp, L, angle)) for L in lengths]
    assert all(b > a for a, b in zip(d, d[1:])), d
    assert d[0] < 0.35 and d[-1] > 0.5


def test_blur_map_marks_the_blurred_half(sharp):
    img = sharp.astype(np.float32).copy()
    half = img.shape[1] // 2
    img[:, half:] = motion_blur(sharp, 15)[:, half:]
    m = blur_map(img)
    left, right = m[:, : m.shape[1] // 2 - 2], m[:, m.shape[1] // 2 + 1:]
    assert np.mean(right > 0.95) > 0.8 and np.mean(left > 0.95) < 0.2


def test_select_images_rules():
    labels = [MotionLabel("rotation", 0.0, 5.0), MotionLabel("transition", 5.0, 6.0),
              MotionLabel("rotation", 6.0, 10.0)]
    times = np.arange(0, 10.0, 0.5)
    blurry = {0, 1, 9, 12, 13, 19}          # indices with D = 0.8, the rest 0.2
    calls = []

    def blur_fn(i):
        calls.append(i)
        return 0.8 if i in blurry else 0.2

    d = select_images(times, labels, blur_fn, threshold=0.5, settle_time=1.0)
    kept = [x.index for x in d if x.kept]
    dropped = {x.index: x.reason for x in d if not x.kept}
    assert dropped[10].startswith("transition") and dropped[11].startswith("transition")
    assert all(dropped[i].startswith("blurred") for i in (0, 1, 9, 12, 13, 19))
    # blur is computed only inside the 1 s settling windows; index 5 (2.5 s) is never blurred-tested
    assert 5 in kept and 5 not in calls
    assert sorted(calls) == [0, 1, 8, 9, 12, 13, 18, 19]
    assert len(kept) + len(dropped) == times.size


def test_create_dataset_writes_colmap_folder(tmp_path, sharp):
    frames = tmp_path / "frames"
    frames.mkdir()
    rows = []
    for i in range(12):
        t = 0.25 * i
        L = 20 if i in (0, 11) else 0      # blurry at the start and the stop
        cv2.imwrite(str(frames / f"img_{i:03d}.png"), motion_blur(sharp, L, 0.3))
        rows.append((f"img_{i:03d}.png", t))
    with (frames / "times.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["name", "time_s"])
        w.writerows(rows)
    labels = tmp_path / "labels.csv"
    labels.write_text("kind,t_start,t_end\nrotation,0.0,1.5\ntransition,1.5,2.0\nrotation,2.0,3.0\n")
    out = tmp_path / "out"
    d = create_dataset(frames, labels, out, threshold=0.5)
    kept = sorted(p.name for p in (out / "images").iterdir())
    assert kept == (out / "image_list.txt").read_text().split()
    assert "img_000.png" not in kept and "img_011.png" not in kept
    assert "img_006.png" not in kept and "img_007.png" not in kept     # transition 1.5-2.0 s
    assert "img_003.png" in kept and "img_010.png" in kept
    with (out / "selection.csv").open() as fh:
        sel = list(csv.DictReader(fh))
    assert len(sel) == 12 and sel[0]["kept"] == "0" and "blurred" in sel[0]["reason"]
    assert sum(x.kept for x in d) == len(kept)


def test_labels_errors(tmp_path):
    p = tmp_path / "l.csv"
    p.write_text("kind,t_start\nrotation,0\n")
    with pytest.raises(ConfigError, match="header"):
        load_labels(p)
    p.write_text("kind,t_start,t_end\nspin,0,1\n")
    with pytest.raises(ConfigError, match="line 2"):
        load_labels(p)
    with pytest.raises(ConfigError, match="does not exist"):
        load_labels(tmp_path / "none.csv")
    with pytest.raises(ParameterError):
        MotionLabel("rotation", 2.0, 1.0)


def test_gram_singular_values_match_svd(sharp):
    from robots.vision.blur import _singular_values
    img = sharp[:90, :130].astype(float)
    assert np.allclose(_singular_values(img), np.linalg.svd(img, compute_uv=False), rtol=1e-6, atol=1e-6)
    patches = np.random.default_rng(1).uniform(0, 255, (7, 20, 20))
    assert np.allclose(_singular_values(patches), np.linalg.svd(patches, compute_uv=False), atol=1e-6)


def test_arm_trajectory_labels_drive_the_dataset_selection():
    """The robots issue's designed trajectory labels every motion; images taken during its
    transitions are dropped, images in the middle of its rotations are kept."""
    from robots.arm import thesis_trajectory
    from robots.vision.dataset import labels_from_trajectory

    traj = thesis_trajectory()
    labels = labels_from_trajectory(traj)
    assert len(labels) == len(traj.motions) and {lab.kind for lab in labels} <= {"rotation", "transition"}
    mids = [(lab.t_start + lab.t_end) / 2 for lab in labels]
    decisions = select_images(mids, labels, lambda i: 0.0, settle_time=0.01)
    for lab, dec in zip(labels, decisions):
        assert dec.kept == (lab.kind == "rotation")
