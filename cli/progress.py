"""What the command says on stderr while it works: stage lines, a progress bar within long stages,
warnings.  One :class:`Reporter` per command run, built from ``-q`` / ``-v`` (``options.verbosity``).

* ``-q`` (verbosity -1): warnings only.
* default (0): one line per finished stage; on a terminal, a bar within long stages (the levels'
  decimate / measure / re-unwrap steps, the imposter's views), erased when the stage line comes.
  When stderr is not a terminal (a CI log, a pipe) there is no bar: the stage lines alone.
* ``-v`` (1+): also the detail lines (what the loader cleaned, ...).
"""
from __future__ import annotations

import shutil
import sys
from typing import TextIO

import click

from instlod.runtime.errors import printable  # the one escaping of untrusted text (also for cmd_*.py)


class Reporter:
    """Stage lines, a progress bar and warnings on ``stream`` (default: stderr)."""

    def __init__(self, verbosity: int = 0, stream: TextIO | None = None):
        self.verbosity = verbosity
        self.stream = stream if stream is not None else sys.stderr
        isatty = getattr(self.stream, "isatty", None)
        self.bar = verbosity >= 0 and bool(isatty and isatty())
        self._bar_shown = False

    # -- output ----------------------------------------------------------------------------------

    def _line(self, text: str) -> None:
        self._clear()
        click.echo(printable(text), file=self.stream)

    def _clear(self) -> None:
        if self._bar_shown:
            self.stream.write("\r\x1b[K")
            self.stream.flush()
            self._bar_shown = False

    # -- what commands call -------------------------------------------------------------------------

    def stage(self, name: str, seconds: float, detail: str) -> None:
        """A finished stage: ``  load        0.46 s  3080 triangles, 2 materials``."""
        if self.verbosity >= 0:
            self._line(f"  {name:<9} {seconds:7.2f} s  {detail}")

    def step(self, label: str, done: int, total: int) -> None:
        """Within a stage: ``label`` runs next, ``done`` of ``total`` parts are finished (a bar on a
        terminal, nothing otherwise)."""
        if not self.bar:
            return
        width = max(10, min(30, shutil.get_terminal_size((80, 20)).columns - len(label) - 20))
        total = max(total, 1)
        filled = round(width * min(max(done, 0), total) / total)
        self.stream.write(f"\r\x1b[K  [{'#' * filled}{'.' * (width - filled)}] {done}/{total}  {label}")
        self.stream.flush()
        self._bar_shown = True

    def detail(self, text: str) -> None:
        """A line for ``-v`` only."""
        if self.verbosity >= 1:
            self._line(f"  {text}")

    def info(self, text: str) -> None:
        """A line shown unless ``-q``."""
        if self.verbosity >= 0:
            self._line(text)

    def warn(self, text: str) -> None:
        """A warning: always shown (``-q`` too)."""
        self._line(f"instlod: warning: {text}")

    def note(self, text: str) -> None:
        """A note about what was left out (``-q`` too): ``instlod: note: ...``."""
        self._line(f"instlod: note: {text}")

    def close(self) -> None:
        self._clear()
