"""Progress of long command-line work on a terminal: stage, item k of n, elapsed, estimate.

One :class:`Progress` per command. It draws with tqdm on stderr, and draws nothing when stderr is
not a terminal (logs, pipes, CI) or with ``--quiet``, so the output of scripts does not change.
The pipeline reports through a plain callable ``(stage, done, total)`` and knows nothing of this
module; the daemon logs per-stage timings per job instead of drawing.
"""

from __future__ import annotations

import sys
from typing import IO, Any


class Progress:
    """A progress display for one command.

    Parameters
    ----------
    label : str
        What is running ("focusd composite"), shown before each stage name.
    quiet : bool
        Draw nothing.
    stream : file, optional
        Where to draw (default ``sys.stderr``); drawing needs it to be a terminal.
    min_interval_s : float
        Redraw at most this often (tqdm's ``mininterval``).

    Use ``stage(name, total)`` to begin a stage of ``total`` items (``None``: unknown count),
    ``advance()`` as items finish, or call the object as ``progress(stage, done, total)`` (the
    form the pipeline reports in). ``close()`` (or leaving a ``with`` block) ends the display.
    """

    def __init__(self, label: str, *, quiet: bool = False, stream: IO[str] | None = None,
                 min_interval_s: float = 0.1):
        self.label = label
        self.min_interval_s = float(min_interval_s)
        self.stream = stream if stream is not None else sys.stderr
        self.enabled = not quiet and bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar: Any = None
        self._stage: str | None = None

    def stage(self, name: str, total: int | None = None) -> None:
        """Begin stage ``name`` of ``total`` items (closing the previous stage's bar)."""
        if not self.enabled:
            return
        if self._stage == name and self._bar is not None and self._bar.total == total:
            return
        self._close_bar()
        from tqdm import tqdm

        self._stage = name
        self._bar = tqdm(total=total, desc=f"{self.label}: {name}", file=self.stream,
                         leave=False, dynamic_ncols=True, unit="",
                         mininterval=self.min_interval_s,
                         bar_format="{desc} {n_fmt}/{total_fmt} |{bar}| {elapsed}<{remaining}"
                         if total else "{desc} {n_fmt} {elapsed}")

    def advance(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def __call__(self, stage: str, done: int, total: int | None) -> None:
        """The pipeline's callback form: ``done`` of ``total`` items of ``stage`` finished."""
        if not self.enabled:
            return
        self.stage(stage, total)
        if self._bar is not None and done > self._bar.n:
            self._bar.update(done - self._bar.n)

    def fraction(self, stage: str, fraction: float) -> None:
        """The pipeline's stage form: ``fraction`` (0..1) of the processing done, now in
        ``stage`` (PreparedStack's ``progress`` callback)."""
        if not self.enabled:
            return
        if self._stage != "processing":
            self.stage("processing", 100)
        self._bar.set_description_str(f"{self.label}: {stage}", refresh=False)
        done = int(round(100 * min(max(fraction, 0.0), 1.0)))
        if done > self._bar.n:
            self._bar.update(done - self._bar.n)
        else:
            self._bar.refresh()

    def write(self, line: str) -> None:
        """Print a result line on stdout without tearing the bar (which is redrawn below it)."""
        if self._bar is not None:
            self._bar.clear()
            print(line, flush=True)
            self._bar.refresh()
        else:
            print(line, flush=True)

    def _close_bar(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None
            self._stage = None

    def close(self) -> None:
        self._close_bar()

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
