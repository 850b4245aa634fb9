"""Interrupts that are never lost: Ctrl-C and SIGTERM as ``KeyboardInterrupt`` at a safe point.

Python raises ``KeyboardInterrupt`` from a signal handler wherever the main thread happens to
be.  When that is inside a callback whose exceptions Python ignores (a garbage-collector
callback such as JAX's ``_xla_gc_callback``, a ``__del__``), the interrupt is printed as
"Exception ignored" and lost: the run goes on.  So the handler of :func:`handle_signals`
records the request (:func:`requested`) *and* raises; long loops call :func:`check` at each
step (the progress bar does), which raises again while a request is pending, and code that
has handled the interrupt calls :func:`clear`.  Only the main thread can install handlers.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from typing import Iterator

__all__ = ["handle_signals", "requested", "check", "clear", "request"]

_pending = threading.Event()


def request(signum: int | None = None, frame=None) -> None:
    """Record an interrupt request and raise ``KeyboardInterrupt`` (a signal handler)."""
    _pending.set()
    raise KeyboardInterrupt


def requested() -> bool:
    """True while an interrupt request has not been handled (:func:`clear`)."""
    return _pending.is_set()


def check() -> None:
    """Raise ``KeyboardInterrupt`` if an interrupt request is pending (a safe point)."""
    if _pending.is_set():
        raise KeyboardInterrupt


def clear() -> None:
    """Mark the pending interrupt request as handled."""
    _pending.clear()


@contextlib.contextmanager
def handle_signals(signals: tuple[int, ...] = (signal.SIGINT, signal.SIGTERM)) -> Iterator[None]:
    """While the block runs, each of ``signals`` records a request and raises KeyboardInterrupt
    (:func:`request`), so SIGTERM (``kill PID``) stops a command exactly as Ctrl-C does; the
    previous handlers are restored and the request cleared after.  Outside the main thread
    nothing changes."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {}
    try:
        for s in signals:
            previous[s] = signal.signal(s, request)
        yield
    finally:
        for s, prev in previous.items():
            with contextlib.suppress(ValueError, TypeError):
                signal.signal(s, prev if prev is not None else signal.SIG_DFL)
        clear()
