"""One progress line on stderr, for every long command: redrawn in place on a terminal,
a line per tenth of the work otherwise (a log or CI keeps ten lines, not thousands)."""

from __future__ import annotations

import sys


class ProgressLine:
    def __init__(self, stream=None):
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self._tenth = -1
        self._ended = False

    def show(self, n: int, total: int, line: str, final: bool = False) -> None:
        """`line` for `n` of `total` done; the last one (n >= total, or `final`: the work
        ended short of its total) ends the line, once."""
        tenth = (10 * n) // max(total, 1)
        if self._ended or (not self.tty and tenth == self._tenth and not final):
            return
        self._tenth = tenth
        self._ended = n >= total or final
        if self.tty:
            self.stream.write("\r" + line + "\x1b[K" + ("\n" if self._ended else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()
