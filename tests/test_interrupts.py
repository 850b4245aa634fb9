"""Interrupts are never lost: SIGTERM stops like Ctrl-C, and one that a callback swallowed is
raised again at the next safe point (tissuejax.interrupts)."""

import gc
import os
import signal
import time

import pytest

from tissuejax import interrupts, output


def test_sigterm_raises_keyboard_interrupt_and_the_handlers_are_restored():
    before = signal.getsignal(signal.SIGTERM)
    with interrupts.handle_signals():
        with pytest.raises(KeyboardInterrupt):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(2.0)  # the handler runs at the next bytecode boundary
        assert interrupts.requested()
    assert not interrupts.requested() and signal.getsignal(signal.SIGTERM) == before


@pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")  # the swallowed interrupt, on purpose
def test_an_interrupt_swallowed_by_a_gc_callback_is_raised_at_the_next_safe_point():
    def callback(phase, info):  # like JAX's _xla_gc_callback: Python ignores what it raises
        if phase == "start":
            gc.callbacks.remove(callback)
            interrupts.request()

    bar = output.Progress(None, enabled=False)
    with interrupts.handle_signals():
        gc.callbacks.append(callback)
        gc.collect()  # "Exception ignored in: <function callback ...>": the interrupt did not propagate
        assert callback not in gc.callbacks and interrupts.requested()
        with pytest.raises(KeyboardInterrupt):
            bar.update(1)  # the runners' per-step safe point
        interrupts.clear()
        bar.update(1)  # handled: no second interrupt
    assert bar.n == 1  # the interrupted update did not count
