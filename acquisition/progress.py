"""Progress of long work: a tqdm bar per stage on a terminal, one line per stage otherwise.

One :class:`Progress` serves a whole command. ``with progress.stage(name, total, unit) as s:``
opens a stage; ``s.update(n)`` counts its items, ``s.note(text)`` shows what the item is;
``for x in progress.iter(items, name, unit=...)`` is the same for a loop.

* On a terminal (the bar stream, stderr by default, *and* stdout are terminals) each stage is
  a tqdm bar with its count, rate and ETA, left on the screen when the stage ends.
* Otherwise (a pipe, a file, a CI log) nothing is drawn: a stage is one line on stdout when it
  starts (``name: total units``), its items are not listed, so a log stays one line per stage.
* ``quiet=True`` (``--quiet`` on the command line) shows neither: no progress display at all.
  Results and summaries are not progress and are printed by the commands as usual, on stdout;
  :meth:`Progress.warn` still writes warnings (to stderr).

Bars go to stderr, so that ``rhinous demo > log.txt`` or ``| tee`` keeps stdout to the stage
lines and the summary, without carriage returns. A bar is drawn only when stdout is a terminal
as well: otherwise stdout would lose the stage lines that the bars replace.

Stages (``fusion.pipeline.process_uvp`` and the like) take ``progress=None`` and run silently
without one; :func:`as_progress` also turns a plain ``callback(message)`` into a
:class:`Progress` that hands it the lines. ``ultrasound`` (pure computation) does not import
this module: its loops take a plain callable.
"""

from __future__ import annotations

import os
import sys
from collections.abc import Callable, Iterable, Iterator, Sized
from contextlib import contextmanager
from typing import TextIO, TypeVar

from tqdm import tqdm

from ultrasound.errors import ParameterError

T = TypeVar("T")

__all__ = ["Progress", "Stage", "as_progress", "QUIET_HELP"]

#: The one meaning of ``--quiet`` on every long command (acquire, uvp, demo, process, benchmarks).
QUIET_HELP = "no progress display (bars on a terminal, one line per stage otherwise); results are still printed"


def _terminal_size(stream) -> tuple[int, int]:
    """(columns, lines) of the terminal behind ``stream``; (0, 0) when unknown (no descriptor)."""
    try:
        return tuple(os.get_terminal_size(stream.fileno()))
    except (AttributeError, ValueError, OSError):
        return 0, 0


def _isatty(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):   # no isatty, or a closed stream
        return False


class Stage:
    """The counter of one stage (from :meth:`Progress.stage`).

    Attributes
    ----------
    name : str
    total : int or None
        Items expected (None: unknown, the bar shows the count and rate only).
    n : int
        Items done so far.
    """

    def __init__(self, name: str, total: int | None, bar: tqdm):
        self.name = name
        self.total = total
        self.n = 0
        self._bar = bar

    def update(self, n: int = 1) -> None:
        """Count ``n`` more items done."""
        self.n += n
        self._bar.update(n)

    def note(self, text: str) -> None:
        """Show ``text`` (the current item: a station, a shot) after the bar; nothing without a bar."""
        self._bar.set_postfix_str(text, refresh=False)


class Progress:
    """Progress display of one command (see the module docstring).

    Parameters
    ----------
    quiet : bool
        No progress display (bars and stage lines); warnings still go to stderr.
    file : text stream, optional
        Where bars are drawn; default ``sys.stderr`` (looked up when the Progress is made).
    out : text stream, optional
        Where stage lines and :meth:`log` messages go; default ``sys.stdout``.
    sink : callable, optional
        ``sink(line)`` receives the stage lines, log messages and warnings instead of ``out``
        (never bars): the callback form of the older ``progress(message)`` arguments.

    Examples
    --------
    >>> import io
    >>> out = io.StringIO()                     # not a terminal: one line per stage
    >>> p = Progress(out=out)
    >>> with p.stage("UVP ensembles", total=3, unit="ensemble") as s:
    ...     for _ in range(3):
    ...         s.update()
    >>> out.getvalue()
    'UVP ensembles: 3 ensembles\\n'
    >>> s.n
    3
    """

    def __init__(self, quiet: bool = False, *, file: TextIO | None = None, out: TextIO | None = None,
                 sink: Callable[[str], object] | None = None):
        self.quiet = bool(quiet)
        self.file = sys.stderr if file is None else file
        self.out = sys.stdout if out is None else out
        self.sink = sink
        #: whether stages are drawn as bars (not quiet, no sink, both streams terminals)
        self.bars = not self.quiet and sink is None and _isatty(self.file) and _isatty(self.out)

    def _line(self, text: str, stream: TextIO) -> None:
        if self.sink is not None:
            self.sink(text)
        elif self.bars:
            tqdm.write(text, file=stream)            # clears and redraws the bar on the terminal
        else:
            stream.write(text + "\n")
            stream.flush()

    def log(self, message: str) -> None:
        """A progress message (a line; nothing when quiet)."""
        if not self.quiet:
            self._line(message, self.out)

    def warn(self, message: str) -> None:
        """A warning: to stderr (or the sink) even when quiet."""
        self._line(message, sys.stderr)

    @contextmanager
    def stage(self, name: str, total: int | None = None, unit: str = "item") -> Iterator[Stage]:
        """A stage of ``total`` items of ``unit``: a bar on a terminal, else one line.

        Parameters
        ----------
        name : str
            Shown before the bar, or as the line.
        total : int, optional
            Items expected; None when unknown (no ETA).
        unit : str
            Singular item name ("station", "ensemble"); the line adds an "s" for several.
        """
        if total is not None:
            if int(total) != total or total < 0:
                raise ParameterError(f"progress stage {name!r}: total = {total!r}; give a count >= 0 or None")
            total = int(total)
        if not self.quiet and not self.bars:
            self.log(name if total is None else f"{name}: {total} {unit}{'' if total == 1 else 's'}")
        # follow the terminal's size where it is known; else (a pty of size 0 x 0, a test stream)
        # 100 columns and 20 lines (tqdm would draw nothing in 0 columns, or hide the bar in 0 lines)
        cols, lines = _terminal_size(self.file) if self.bars else (0, 0)
        known = cols > 0 and lines > 0
        bar = tqdm(total=total, desc=name, unit=unit, file=self.file, disable=not self.bars, leave=True,
                   dynamic_ncols=known, ncols=None if known else 100, nrows=None if known else 20,
                   mininterval=0.2)
        try:
            yield Stage(name, total, bar)
        finally:
            bar.close()

    def iter(self, items: Iterable[T], name: str, total: int | None = None, unit: str = "item") -> Iterator[T]:
        """``items`` as a stage: each item counts as done when the loop asks for the next one.

        ``total`` defaults to ``len(items)`` where that exists.
        """
        if total is None and isinstance(items, Sized):
            total = len(items)
        with self.stage(name, total, unit) as s:
            for it in items:
                yield it
                s.update()


def as_progress(progress: Progress | Callable[[str], object] | None) -> Progress:
    """A :class:`Progress` from a stage's ``progress`` argument.

    None gives a silent one (a stage run from code prints nothing), a :class:`Progress` is
    returned as it is, a callable ``progress(message)`` receives the lines (no bars).
    """
    if progress is None:
        return Progress(quiet=True)
    if isinstance(progress, Progress):
        return progress
    if callable(progress):
        return Progress(sink=progress)
    raise ParameterError(f"progress = {progress!r}: give a Progress, a callable(message) or None")
