"""A dependency-free progress bar (and a safe point for interrupts)."""

from __future__ import annotations

import math
import shutil
import sys
import time
from typing import Any, TextIO

import numpy as np

from .. import interrupts


# ----------------------------------------------------------------------------------------
# progress bar
def _fmt_duration(s: float) -> str:
    if not math.isfinite(s):
        return "?"
    s = int(round(s))
    h, rem = divmod(s, 3600)
    m, sec = divmod(rem, 60)
    return f"{h}:{m:02d}:{sec:02d}" if h else f"{m:02d}:{sec:02d}"


def _fmt_value(v: Any) -> str:
    if isinstance(v, (float, np.floating)):
        return f"{float(v):.3g}"
    if isinstance(v, np.ndarray) and v.size == 1:
        return _fmt_value(v.item())
    return str(v)


class Progress:
    """A progress bar without dependencies.

    ``Progress(total, desc, file=None (sys.stderr), enabled=None)``; use as a context
    manager and call :meth:`update` ``(n=1, **postfix)`` per step (``postfix`` values, e.g.
    ``residual=1e-9``, are shown after the bar).  On a TTY it redraws one line (percentage,
    count, elapsed < ETA, rate) at most every ``min_interval`` seconds (10 Hz); on other
    streams (logs, CI) it prints at most ``max_lines`` plain lines, one per
    ``100/max_lines`` % of ``total`` (with ``total=None``: only the final line).
    ``enabled=None`` draws when the stream exists; ``False`` is silent.  An update costs a
    clock read and a comparison; write errors on the stream disable the bar rather than
    stopping the run.
    """

    def __init__(
        self,
        total: int | None,
        desc: str = "",
        file: TextIO | None = None,
        enabled: bool | None = None,
        *,
        unit: str = "it",
        min_interval: float = 0.1,
        max_lines: int = 10,
    ) -> None:
        self.total = None if total is None else int(total)
        self.desc = desc
        self.file = sys.stderr if file is None else file
        self.enabled = (self.file is not None) if enabled is None else bool(enabled and self.file is not None)
        self.unit = unit
        self.min_interval = float(min_interval)
        self.max_lines = max(1, int(max_lines))
        self.n = 0
        self.postfix: dict[str, Any] = {}
        try:
            self.tty = bool(self.file.isatty())
        except (AttributeError, ValueError, OSError):
            self.tty = False
        self._start = time.monotonic()
        self._last_draw = -math.inf
        self._last_len = 0
        self._milestone = 0
        self._printed_n = -1
        self._closed = False

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def update(self, n: int = 1, **postfix: Any) -> None:
        """Advance by ``n`` steps and set the ``postfix`` values shown after the bar.  A safe
        point for interrupts: raises ``KeyboardInterrupt`` while one is pending
        (:func:`tissuejax.interrupts.check`: a Ctrl-C or SIGTERM that a gc callback swallowed)."""
        interrupts.check()
        self.n += n
        if postfix:
            self.postfix.update(postfix)
        if not self.enabled:
            return
        if self.tty:
            now = time.monotonic()
            if now - self._last_draw >= self.min_interval or (self.total is not None and self.n >= self.total):
                self._last_draw = now
                self._emit(self.format(now), final=False)
        elif self.total:
            mark = min(self.max_lines, self.n * self.max_lines // self.total)
            if mark > self._milestone:
                self._milestone = mark
                self._emit(self.format(), final=False)

    def close(self) -> None:
        """Draw the final state (and end the TTY line). Idempotent."""
        if self._closed:
            return
        self._closed = True
        if not self.enabled:
            return
        if self.tty:
            self._emit(self.format(), final=True)
        elif self._printed_n != self.n or self._milestone == 0:
            self._emit(self.format(), final=True)

    def format(self, now: float | None = None) -> str:
        """The status line: ``desc: 40% |########            | 40/100 [00:02<00:03, 19.8 it/s] k=v``."""
        elapsed = (time.monotonic() if now is None else now) - self._start
        rate = self.n / elapsed if elapsed > 0 else math.inf
        if rate >= 1 or rate == 0 or not math.isfinite(rate):
            speed = f"{rate:.3g} {self.unit}/s" if math.isfinite(rate) else f"? {self.unit}/s"
        else:
            speed = f"{1 / rate:.3g} s/{self.unit}"
        head = f"{self.desc}: " if self.desc else ""
        if self.total:
            frac = min(1.0, self.n / self.total)
            eta = (self.total - self.n) / rate if rate > 0 and math.isfinite(rate) else math.inf
            bar = "#" * int(frac * 20)
            line = f"{head}{frac * 100:3.0f}% |{bar:<20}| {self.n}/{self.total} [{_fmt_duration(elapsed)}<{_fmt_duration(max(eta, 0.0))}, {speed}]"
        else:
            line = f"{head}{self.n} {self.unit} [{_fmt_duration(elapsed)}, {speed}]"
        if self.postfix:
            line += " " + ", ".join(f"{k}={_fmt_value(v)}" for k, v in self.postfix.items())
        return line

    def _emit(self, line: str, final: bool) -> None:
        try:
            if self.tty:
                width = shutil.get_terminal_size((80, 24)).columns - 1
                line = line[:width]
                pad = max(0, self._last_len - len(line))
                self._last_len = len(line)
                self.file.write("\r" + line + " " * pad + ("\n" if final else ""))
            else:
                self.file.write(line + "\n")
            self._printed_n = self.n
            self.file.flush()
        except (OSError, ValueError):  # closed or broken stream: stop drawing, keep running
            self.enabled = False
