"""acquisition.progress: a tqdm bar per stage on a terminal, one line per stage otherwise, none when quiet.

A terminal is faked with a StringIO whose ``isatty()`` is True (tqdm draws on any stream); the
CLI tests put such streams in place of ``sys.stdout`` / ``sys.stderr``. No wall-clock asserts:
only what is drawn, the counts and the totals.
"""

from __future__ import annotations

import io
import re
import sys

import pytest

from acquisition.progress import Progress, as_progress
from fusion.cli import main
from ultrasound.errors import ParameterError


class TTY(io.StringIO):
    """A stream that says it is a terminal."""

    def isatty(self):
        return True


BAR = re.compile(r"(\d+)/(\d+) \[")          # tqdm's "n/total [elapsed<eta, rate]"


def _final_counts(text: str, name: str) -> tuple[int, int]:
    """The last drawn ``n/total`` of the bar named ``name`` in a terminal stream's text."""
    frames = [f for f in re.split(r"[\r\n]", text) if f.startswith(name + ":")]
    assert frames, f"no bar named {name!r} in {text!r}"
    m = BAR.findall(frames[-1])
    assert m, frames[-1]
    return int(m[-1][0]), int(m[-1][1])


def test_bar_on_a_terminal_with_rate_and_eta():
    err, out = TTY(), TTY()
    p = Progress(file=err, out=out)
    assert p.bars
    with p.stage("UVP ensembles", total=7, unit="ensemble") as s:
        for k in range(7):
            s.update()
            s.note(f"line {k}")
            if k == 3:
                p.log("a message between two updates")
    drawn = err.getvalue()
    assert _final_counts(drawn, "UVP ensembles") == (7, 7) and s.n == 7
    assert "100%" in drawn and "ensemble/s" in drawn and "<" in drawn      # percentage, rate, ETA
    assert "line 6" in drawn                                               # the note
    # stdout holds the message only: no bar, no stage line (the bar replaces it)
    assert out.getvalue() == "a message between two updates\n"


@pytest.mark.parametrize("err_tty, out_tty", [(True, False), (False, True), (False, False)])
def test_no_bar_unless_both_streams_are_terminals(err_tty, out_tty):
    err = TTY() if err_tty else io.StringIO()
    out = TTY() if out_tty else io.StringIO()
    p = Progress(file=err, out=out)
    assert not p.bars
    with p.stage("survey of 3 stations", total=10, unit="acquisition") as s:
        for _ in range(10):
            s.update()
            s.note("station 1/3")
    with p.stage("aligning") as s2:
        s2.update()
    assert err.getvalue() == ""
    # one line per stage, not one per item
    assert out.getvalue() == "survey of 3 stations: 10 acquisitions\naligning\n"
    assert s.n == 10 and s.total == 10


def test_quiet_draws_and_prints_nothing_but_warnings(capsys):
    err, out = TTY(), TTY()
    p = Progress(quiet=True, file=err, out=out)
    assert not p.bars
    for _ in p.iter(range(5), "TFM images", unit="capture"):
        pass
    p.log("not shown")
    p.warn("warning: clipped")
    assert err.getvalue() == "" and out.getvalue() == ""
    assert capsys.readouterr().err == "warning: clipped\n"


def test_iter_counts_done_items_and_closes_on_break():
    err, out = TTY(), TTY()
    p = Progress(file=err, out=out)
    for k in p.iter(["a", "b", "c", "d"], "shots", unit="shot"):
        if k == "c":
            break
    # "a" and "b" finished; the loop left during "c": the bar is closed at 2 of 4
    assert _final_counts(err.getvalue(), "shots") == (2, 4)
    assert err.getvalue().endswith("\n")


def test_as_progress_and_bad_input():
    assert as_progress(None).quiet
    p = Progress()
    assert as_progress(p) is p
    lines = []
    cb = as_progress(lines.append)
    assert not cb.bars
    for _ in cb.iter(range(3), "UVP ensembles", unit="ensemble"):
        pass
    cb.log("done")
    assert lines == ["UVP ensembles: 3 ensembles", "done"]
    with pytest.raises(ParameterError, match="progress = 3"):
        as_progress(3)
    with pytest.raises(ParameterError, match="total = -1"):
        with Progress(quiet=True).stage("x", total=-1):
            pass


SCENE = """
[scene]
name = "small"
seed = 3

[device]
fs = 20e6
n_samples = 1000
t0 = 40e-6
prf = 2000.0
snr_db = 30.0
gain_db = 0.0
full_scale = 50.0
allow_grating_lobes = true

[[shot]]
subarray = "upper"

[[shot]]
subarray = "lower"
theta = 0.1

[[shot]]
subarray = "upper"
theta = -0.1

[[point]]
position = [0.045, 0.0, 0.0085]

[particles]
count = 100
region_min = [0.030, -0.012, -0.006]
region_max = [0.060, 0.012, 0.006]
velocity = [0.03, 0.0, 0.0]
amplitude = 0.05
"""


def _terminal(monkeypatch):
    """sys.stdout and sys.stderr replaced by fake terminals, in the test body (pytest's own
    capture puts its streams back after the fixtures): (out, err)."""
    out, err = TTY(), TTY()
    monkeypatch.setattr(sys, "stdout", out)
    monkeypatch.setattr(sys, "stderr", err)
    return out, err


def test_acquire_draws_a_bar_with_its_total_and_quiet_draws_none(tmp_path, monkeypatch):
    out, err = _terminal(monkeypatch)
    scene = tmp_path / "small.toml"
    scene.write_text(SCENE)
    assert main(["acquire", "--scene", str(scene), "--out", str(tmp_path / "r1"), "--records", "48"]) == 0
    assert _final_counts(err.getvalue(), "acquire") == (48, 48)
    assert "pulse/s" in err.getvalue()
    assert "acquired 48 pulses" in out.getvalue()           # the summary stays on stdout
    out.seek(0), out.truncate(), err.seek(0), err.truncate()
    assert main(["acquire", "--scene", str(scene), "--out", str(tmp_path / "r2"), "--records", "48",
                 "--quiet"]) == 0
    assert err.getvalue() == ""
    assert "acquire:" not in out.getvalue() and "acquired 48 pulses" in out.getvalue()


def test_uvp_of_a_recording_counts_its_shots(tmp_path, monkeypatch):
    out, err = _terminal(monkeypatch)
    scene = tmp_path / "small.toml"
    scene.write_text(SCENE)
    assert main(["acquire", "--scene", str(scene), "--out", str(tmp_path / "run"), "--records", "60",
                 "--quiet"]) == 0
    assert err.getvalue() == ""
    # 3 shots in the scene's sequence: 20 pulses each
    assert main(["uvp", str(tmp_path / "run"), "--out", str(tmp_path / "uvp")]) == 0
    assert _final_counts(err.getvalue(), "run.h5: shots") == (3, 3)
    assert "UVP flow map of 3 lines" in out.getvalue() and "valid gates" in out.getvalue()
    out.seek(0), out.truncate(), err.seek(0), err.truncate()
    assert main(["uvp", str(tmp_path / "run"), "--out", str(tmp_path / "uvp2"), "--quiet"]) == 0
    assert err.getvalue() == "" and "flow map of" not in out.getvalue() and "valid gates" in out.getvalue()


def test_survey_and_processing_stages_report_their_totals(tmp_path):
    """A two-station survey: the survey stage counts every acquisition, UVP and TFM every record group."""
    from fusion.pipeline import align, process_fmc, process_uvp, read_recording
    from fusion.sim.survey import _CONFIGS, load_survey, run_survey

    quick = (_CONFIGS / "survey-quick.toml").read_text()
    head = quick[:quick.index("[[station]]")]
    cfg_file = tmp_path / "survey-tiny.toml"
    cfg_file.write_text(head + """
[[station]]
exit = [0.555, 0.0]
depths = [0.50]
yaws = [0.0, 90.0]
flow = true

[[station]]
exit = [0.85, 0.0]
depths = [0.50]
yaws = [0.0]
fmc = ["upper", "lower"]
""")
    cfg = load_survey(str(cfg_file))
    err, out = TTY(), TTY()
    p = Progress(file=err, out=out)
    sv = run_survey(cfg, tmp_path / "run", progress=p)
    n_theta = len(cfg.acquisition["thetas"])
    assert (sv.n_uvp, sv.n_fmc) == (2 * n_theta, 2)
    assert _final_counts(err.getvalue(), "survey of 2 stations") == (sv.n_uvp + sv.n_fmc,) * 2
    assert "station 2/2" in err.getvalue()
    with read_recording(sv.run_file) as rec:
        al = align(rec)
        uvp = process_uvp(rec, al, progress=p)
        fmc = process_fmc(rec, al, progress=p)
        n_pulses = int(rec["uvp_rf"].attrs["n_pulses"])
        n_rf = len(rec["uvp_rf"])
    # the totals are the recording's ensembles (records / pulses per ensemble) and captures
    assert _final_counts(err.getvalue(), "UVP ensembles") == (n_rf // n_pulses,) * 2 == (len(uvp),) * 2
    assert _final_counts(err.getvalue(), "TFM images") == (2, 2) and len(fmc) == 2
    assert out.getvalue() == ""          # bars only: no stage lines on a terminal
