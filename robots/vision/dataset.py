"""SfM dataset creation for the wire-driven arm (thesis Section 5.2).

Step 1 removes the images taken during *transition* motions (rapid multi-joint translations
with large positional deviation), known from the trajectory labels. Step 2 computes the blur
degree D (Eq. 5.1) of the images in the first and last ``settle_time`` (1 s, the arm's
stabilisation time) of every remaining motion and drops those whose D exceeds a threshold.
The kept images are copied into a COLMAP-ready folder (``images/`` plus ``image_list.txt``)
and every decision, with its reason, is written to ``selection.csv``.

Labels file (CSV with a header): ``kind,t_start,t_end`` per motion, times in s, kind one of
``rotation``, ``translation``, ``transition`` or ``still``.
"""

from __future__ import annotations

import csv
import shutil
from dataclasses import dataclass
from pathlib import Path

from ._cv import cv2
import numpy as np

from acquisition.files import atomic_path, write_text
from ultrasound.errors import ConfigError, DataError, ParameterError, ShapeError
from ultrasound.validate import in_range, positive

from .blur import blur_degree

__all__ = ["MotionLabel", "Decision", "load_labels", "labels_from_trajectory", "select_images", "create_dataset",
           "IMAGE_SUFFIXES", "list_images"]

KINDS = ("rotation", "translation", "transition", "still")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")


@dataclass
class MotionLabel:
    """One labelled motion of the arm: kind and time span (s)."""

    kind: str
    t_start: float
    t_end: float

    def __post_init__(self):
        if self.kind not in KINDS:
            raise ParameterError(f"motion kind {self.kind!r} must be one of {KINDS}")
        if not self.t_end > self.t_start:
            raise ParameterError(f"motion span [{self.t_start}, {self.t_end}] s must have t_end > t_start")


@dataclass
class Decision:
    """Whether one image is kept and why."""

    index: int
    time: float
    kept: bool
    reason: str
    motion: int
    blur: float


def labels_from_trajectory(trajectory) -> list:
    """Motion labels from a designed arm trajectory (``robots.arm.design_trajectory``).

    Each of the trajectory's motions (``label`` "rotation" or "transition", ``t_start``,
    ``t_stop`` in s) becomes a :class:`MotionLabel`.
    """
    return [MotionLabel(m.label, float(m.t_start), float(m.t_stop)) for m in trajectory.motions]


def load_labels(path) -> list:
    """Read motion labels from a CSV with header ``kind,t_start,t_end``.

    Raises
    ------
    ConfigError
        Missing file or column, bad value; the message names the file and line.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"labels file {p} does not exist")
    out = []
    with p.open(newline="") as fh:
        rd = csv.DictReader(fh)
        need = {"kind", "t_start", "t_end"}
        if rd.fieldnames is None or not need <= set(rd.fieldnames):
            raise ConfigError(f"{p}: header must contain {sorted(need)}, got {rd.fieldnames}")
        for line, row in enumerate(rd, start=2):
            try:
                out.append(MotionLabel(row["kind"].strip(), float(row["t_start"]), float(row["t_end"])))
            except (ValueError, ParameterError) as exc:
                raise ConfigError(f"{p}, line {line}: {exc}") from None
    if not out:
        raise ConfigError(f"{p}: no motion labels")
    return out


def select_images(times, labels, blur_fn, *, threshold: float = 0.5, settle_time: float = 1.0):
    """Decide which images enter the SfM dataset.

    Parameters
    ----------
    times : array_like (n,)
        Image times, s.
    labels : list of MotionLabel
    blur_fn : callable
        ``blur_fn(index) -> D``; called only for images inside a settling window.
    threshold : float
        Largest D kept inside a settling window.
    settle_time : float
        Length of the start and stop windows of each motion, s (thesis: 1 s).

    Returns
    -------
    list of Decision

    Example
    -------
    >>> lab = [MotionLabel("rotation", 0, 5), MotionLabel("transition", 5, 6)]
    >>> d = select_images([0.5, 2.5, 5.5], lab, lambda i: 0.9)
    >>> [(x.kept, x.reason.split(':')[0]) for x in d]
    [(False, 'blurred'), (True, 'kept'), (False, 'transition motion')]
    """
    t = np.asarray(times, float)
    if t.ndim != 1:
        raise ShapeError(f"times must be (n,), got {t.shape}")
    in_range("threshold", threshold, 0.0, 1.0)
    settle_time = positive("settle_time", settle_time, "s")
    out = []
    for i, ti in enumerate(t):
        m = next((j for j, lab in enumerate(labels) if lab.t_start <= ti < lab.t_end), -1)
        if m < 0:
            out.append(Decision(i, float(ti), True, "kept: outside labelled motions", -1, float("nan")))
            continue
        lab = labels[m]
        if lab.kind == "transition":
            out.append(Decision(i, float(ti), False, "transition motion", m, float("nan")))
            continue
        if lab.kind != "still" and (ti - lab.t_start < settle_time or lab.t_end - ti <= settle_time):
            d = float(blur_fn(i))
            if d > threshold:
                out.append(Decision(i, float(ti), False,
                                    f"blurred: D = {d:.3f} > {threshold:g} in the {settle_time:g} s settling window",
                                    m, d))
            else:
                out.append(Decision(i, float(ti), True, "kept: settling window, sharp", m, d))
            continue
        out.append(Decision(i, float(ti), True, "kept", m, float("nan")))
    return out


def list_images(frames_dir) -> list:
    """Image files of a folder in name order."""
    d = Path(frames_dir)
    if not d.is_dir():
        raise ConfigError(f"frames folder {d} does not exist")
    files = sorted(p for p in d.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise DataError(f"no images ({', '.join(IMAGE_SUFFIXES)}) in {d}")
    return files


def _frame_times(files, frames_dir, fps):
    tfile = Path(frames_dir) / "times.csv"
    if tfile.is_file():
        with tfile.open(newline="") as fh:
            rd = csv.DictReader(fh)
            if rd.fieldnames is None or not {"name", "time_s"} <= set(rd.fieldnames):
                raise ConfigError(f"{tfile}: header must be name,time_s")
            table = {row["name"]: float(row["time_s"]) for row in rd}
        missing = [f.name for f in files if f.name not in table]
        if missing:
            raise ConfigError(f"{tfile}: no time for {missing[:3]}{'...' if len(missing) > 3 else ''}")
        return np.array([table[f.name] for f in files])
    fps = positive("fps", fps, "Hz")
    return np.arange(len(files)) / fps


def create_dataset(frames_dir, labels, out_dir, *, fps: float = 10.0, threshold: float = 0.5,
                   settle_time: float = 1.0, blur_kwargs=None):
    """Select images and write a COLMAP-ready folder.

    Parameters
    ----------
    frames_dir : path
        Folder of images; their times come from ``times.csv`` (``name,time_s``) in it if
        present, else from the name order at ``fps``.
    labels : list of MotionLabel or path
    out_dir : path
        Receives ``images/`` (kept images), ``image_list.txt`` and ``selection.csv``.
    fps, threshold, settle_time : see :func:`select_images`
    blur_kwargs : dict, optional
        Passed to :func:`~robots.vision.blur.blur_degree`.

    Returns
    -------
    list of Decision
    """
    files = list_images(frames_dir)
    times = _frame_times(files, frames_dir, fps)
    if not isinstance(labels, (list, tuple)):
        labels = load_labels(labels)
    kw = dict(blur_kwargs or {})

    def blur_fn(i):
        img = cv2.imread(str(files[i]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DataError(f"cannot read image {files[i]}")
        return blur_degree(img, **kw)

    decisions = select_images(times, labels, blur_fn, threshold=threshold, settle_time=settle_time)
    out = Path(out_dir)
    img_dir = out / "images"
    img_dir.mkdir(parents=True, exist_ok=True)
    # selection.csv appears last (renamed into place when the images and the list are written)
    with atomic_path(out / "selection.csv") as tmp_sel:
        with tmp_sel.open("w", newline="") as fh:
            wr = csv.writer(fh)
            wr.writerow(["name", "time_s", "kept", "reason", "motion", "blur_degree"])
            for d in decisions:
                wr.writerow([files[d.index].name, f"{d.time:.6f}", int(d.kept), d.reason, d.motion,
                             "" if np.isnan(d.blur) else f"{d.blur:.4f}"])
        kept = [files[d.index] for d in decisions if d.kept]
        for f in kept:
            shutil.copy2(f, img_dir / f.name)
        write_text(out / "image_list.txt", "".join(f.name + "\n" for f in kept))
    return decisions
