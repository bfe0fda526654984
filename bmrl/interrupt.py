"""Ctrl-C while a command runs: the first press stops it, every later one is ignored.

Python runs a signal handler between any two bytecodes, also inside a callback (a weakref's, a
finalizer's), where the exception it raises is only printed: there the press's KeyboardInterrupt
would be lost and the command would run on. So a press is also remembered, and the command's
progress (``Interruptible``) raises KeyboardInterrupt again at its next call.
"""

from __future__ import annotations

import signal
import sys
import threading
from contextlib import contextmanager

PRESSED = threading.Event()  # Ctrl-C was pressed during the command that runs now


def on_ctrl_c(signum, frame) -> None:
    if not PRESSED.is_set():  # a further press, while the command stops, is ignored
        PRESSED.set()
        raise KeyboardInterrupt


class Interruptible:
    """A phase's progress (``bmrl.progress.Progress``) that raises KeyboardInterrupt at its next call
    once Ctrl-C was pressed."""

    def __init__(self, progress):
        self.progress = progress

    def __getattr__(self, name: str):
        if PRESSED.is_set():
            raise KeyboardInterrupt
        return getattr(self.progress, name)


@contextmanager
def ctrl_c_stops_once():
    """The block with ``on_ctrl_c`` as SIGINT's handler, in the main thread of a process that does not
    ignore SIGINT (a background job of a shell script keeps ignoring it). After a Ctrl-C, SIGINT stays
    ignored until the process ends, through the interpreter's shutdown too, which would otherwise put
    the default handler back; without one, the block leaves the handler as it was."""
    PRESSED.clear()
    ours = (threading.current_thread() is threading.main_thread()
            and signal.getsignal(signal.SIGINT) is signal.default_int_handler)
    hook = sys.unraisablehook

    def unraisable(raised) -> None:  # a press handled inside a callback: the next progress call stops
        if not (PRESSED.is_set() and isinstance(raised.exc_value, KeyboardInterrupt)):
            hook(raised)

    if ours:
        signal.signal(signal.SIGINT, on_ctrl_c)
        sys.unraisablehook = unraisable
    try:
        yield
        if PRESSED.is_set():  # a press Python swallowed after the last progress call: it still counts
            raise KeyboardInterrupt
    except KeyboardInterrupt:
        if ours:
            signal.signal(signal.SIGINT, signal.SIG_IGN)
        raise
    finally:
        sys.unraisablehook = hook
        if ours and signal.getsignal(signal.SIGINT) is on_ctrl_c:
            signal.signal(signal.SIGINT, signal.default_int_handler)
