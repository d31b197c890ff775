"""A small text progress bar for runs (on stderr: a bar on a terminal, a line every 10% in logs)."""

from __future__ import annotations

import sys
import time


class Progress:
    """Episodes done so far, with the elapsed time and a short note."""

    def __init__(self, total: int, enabled: bool = True, width: int = 30) -> None:
        self.total, self.width, self.enabled = total, width, enabled
        self.stream = sys.stderr
        self.tty = self.stream.isatty()
        self.start = time.perf_counter()
        self._last_pct = -1

    def update(self, done: int, note: str = "") -> None:
        """Redraw the bar (on a terminal) or print a line every 10% (in logs)."""
        if not self.enabled:
            return
        frac = done / self.total
        filled = int(frac * self.width)
        bar = "#" * filled + "." * (self.width - filled)
        line = f"[{bar}] {done}/{self.total} episodes {time.perf_counter() - self.start:5.1f}s {note}"
        if self.tty:
            self.stream.write("\r" + line + ("\n" if done == self.total else ""))
            self.stream.flush()
        elif int(frac * 10) > self._last_pct or done == self.total:
            self._last_pct = int(frac * 10)
            self.stream.write(line + "\n")
            self.stream.flush()
