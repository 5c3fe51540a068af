"""Terminal progress for long work: a one-line bar on a TTY, periodic log lines otherwise."""

from __future__ import annotations

import logging
import sys
import time

log = logging.getLogger("lorna_geo.cli")


class TerminalProgress:
    """Callable ``(done, total, message)`` matching :data:`lorna_geo.core.progress.ProgressFn`."""

    def __init__(self, label: str, stream=None, min_interval_s: float = 0.1) -> None:  # noqa: ANN001
        self.label = label
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.min_interval_s = min_interval_s
        self._last = 0.0
        self._last_decile = -1
        self.t0 = time.perf_counter()

    def __call__(self, done: int, total: int, message: str = "") -> None:
        now = time.perf_counter()
        frac = done / total if total else 1.0
        if self.tty:
            if now - self._last < self.min_interval_s and done < total:
                return
            self._last = now
            n = int(30 * frac)
            bar = "#" * n + "-" * (30 - n)
            elapsed = now - self.t0
            self.stream.write(f"\r{self.label} [{bar}] {done}/{total} {elapsed:5.1f}s {message[:40]:<40}")
            if done >= total:
                self.stream.write("\n")
            self.stream.flush()
        else:
            decile = int(frac * 10)
            if decile != self._last_decile or done >= total:
                self._last_decile = decile
                log.info("%s: %d/%d (%.0f%%, %.1fs) %s", self.label, done, total, 100 * frac,
                         now - self.t0, message)
