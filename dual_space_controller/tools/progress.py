"""Progress of long work: a carriage-return line on a terminal, one plain line per ``step`` % in a log.

    with Progress('report: decoding', total=len(messages)) as p:
        for m in messages:
            ...
            p.advance()

On a TTY the line is redrawn in place at most every ``interval`` s (``label  42% (8400/20000) 3.1 s``) and
finished with a newline; otherwise (a log file, a pipe, CI) one line is written each time another ``step`` %
is done (``label: 40% (8000/20000, 3.1 s)``) and one at the end (``label: done (...)``, written by
:meth:`Progress.close`, or ``stopped`` when the work ended early), so logs stay line-oriented. Nothing at all
is written for work that ends within ``delay`` s (short runs and tests stay quiet). :meth:`Progress.advance`
costs one integer comparison until the next line is due, so it can be called per message.
"""

from __future__ import annotations

import sys
import time
from types import TracebackType
from typing import TextIO


class Progress:
    """A progress indicator for ``total`` units of work (see the module docstring)."""

    def __init__(self, label: str, total: int = 0, *, stream: TextIO | None = None, step: float = 10.0,
                 delay: float = 1.0, interval: float = 0.2, tty: bool | None = None, enabled: bool = True) -> None:
        if not step > 0.0:
            raise ValueError(f'progress step must be > 0 (%), got {step!r}')
        self.label = label
        self.total = max(0, int(total))
        self.stream = stream if stream is not None else sys.stderr
        self.step = float(step)
        self.delay = float(delay)
        self.interval = float(interval)
        self.enabled = enabled
        isatty = getattr(self.stream, 'isatty', None)
        self.tty = bool(isatty()) if tty is None and isatty is not None else bool(tty)
        self.done = 0
        self.lines = 0                  #: lines (log) or redraws (TTY) written so far
        self._t0 = time.monotonic()
        self._last_draw = -1.0
        self._next_pct = self.step      # log mode: the next boundary (%) to report
        self._next = self._due()        # the count at which to look again

    def _due(self) -> int:
        """The next count at which :meth:`advance` looks at the clock."""
        if not self.enabled or self.total == 0:
            return sys.maxsize
        if self.tty:
            return self.done + max(1, self.total // 500)
        return max(self.done + 1, -(-int(self._next_pct * self.total) // 100))

    def set_total(self, total: int) -> None:
        """The amount of work, when it is known only after the start."""
        self.total = max(0, int(total))
        self._next = self._due()

    def advance(self, k: int = 1) -> None:
        """``k`` more units done."""
        self.done += k
        if self.done >= self._next:
            self._check()

    def update(self, done: int) -> None:
        """``done`` units done in all."""
        self.done = int(done)
        if self.done >= self._next:
            self._check()

    def _pct(self) -> float:
        return 100.0 * min(self.done, self.total) / self.total if self.total else 100.0

    def _check(self) -> None:
        now = time.monotonic()
        elapsed = now - self._t0
        if elapsed < self.delay:       # look again a little later
            self._next = self.done + max(1, self.total // 500)
            return
        if self.tty:
            if now - self._last_draw >= self.interval:
                self._draw(elapsed, end='')
                self._last_draw = now
        else:
            pct = self._pct()
            if pct >= 100.0:           # the end is close()'s line
                self._next = sys.maxsize
                return
            if pct >= self._next_pct:
                self._write(f'{self.label}: {pct:.0f}% ({self.done}/{self.total}, {elapsed:.1f} s)\n')
                while self._next_pct <= pct:
                    self._next_pct += self.step
        self._next = self._due()

    def _draw(self, elapsed: float, end: str) -> None:
        self._write(f'\r{self.label}  {self._pct():3.0f}% ({self.done}/{self.total}) {elapsed:.1f} s{end}')

    def _write(self, text: str) -> None:
        self.stream.write(text)
        self.stream.flush()
        self.lines += 1

    def close(self, ok: bool = True) -> None:
        """Finish: the final line (only if a line was written before: quiet work stays quiet).

        ``ok`` False: the work stopped early (say where, and end the TTY line so an error starts on its own).
        """
        if not self.enabled or self.lines == 0:
            self.enabled = False
            return
        elapsed = time.monotonic() - self._t0
        word = 'done' if ok else 'stopped'
        if self.tty:
            self._draw(elapsed, end=f' {word}\n')
        else:
            self._write(f'{self.label}: {word} ({self.done}/{self.total}, {elapsed:.1f} s)\n')
        self.enabled = False
        self._next = sys.maxsize

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, typ: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None) -> None:
        self.close(ok=typ is None)
