"""What every console script of WECS shares: one-line usage errors, and its stop signals.

``OneLineParser`` is an :class:`argparse.ArgumentParser` whose errors are one line on
stderr, ``PROG: error: message`` (a message with line breaks is joined), and exit status
:data:`EXIT_USAGE`; nothing has started when it exits. Every ``build_parser()`` of the
tools (``wecs-service``, ``wecs-sim``, ``wecs-demo``, ``wecs-dashboard``,
``wecs-experiment``, ``wecs-bench``, ``wecs-soak``, ``wecs-export``, ``wecs-replay``,
``wecs-foxglove``) builds one, so each parser can be tested on its own.

:func:`handled_signals` installs a tool's handler for SIGINT and SIGTERM for the length of
a ``with`` block and puts the previous handlers back after it. A tool takes both signals
itself, whatever its caller set (a shell's background job starts it with SIGINT ignored).
A tool that stops (or resets) by a :class:`threading.Event` takes :func:`sets_event` as
its handler, never one that calls ``Event.set`` itself.
"""

from __future__ import annotations

import argparse
import logging
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Final, NoReturn

EXIT_USAGE: Final = 2
"""Exit status of a command line that cannot be used (argparse's own)."""


def one_line(text: object) -> str:
    """``text`` with every run of whitespace (line breaks included) as one space."""
    return " ".join(str(text).split())


class OneLineParser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors are one line: ``PROG: error: ...``, status 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {one_line(message)}\n")


SignalHandler = Callable[[int, FrameType | None], None]
STOP_SIGNALS: Final = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def handled_signals(handler: SignalHandler,
                    signals: tuple[signal.Signals, ...] = STOP_SIGNALS) -> Iterator[None]:
    """``handler`` for ``signals`` while the block runs, the previous handlers again after
    it. Python sets handlers from the main thread only: called from another thread (a
    test running a tool's ``main``), it installs nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {s: signal.signal(s, handler) for s in signals}
    try:
        yield
    finally:
        for signum, old in previous.items():
            signal.signal(signum, old)


def sets_event(event: threading.Event, log: logging.Logger | None = None) -> SignalHandler:
    """A signal handler (for :func:`handled_signals`) that sets ``event``, from a thread of
    its own, after a line on ``log`` (``SIGTERM received``) if one is given.

    A Python signal handler runs in the main thread between two bytecodes, possibly while
    that thread holds the event's lock (inside ``event.wait`` or a first handler's
    ``event.set``). ``Event.set`` there would wait for that lock for good: the tool hangs
    in its stop (seen with wecs-service, whose handler did so). The helper thread takes
    the lock once the main thread lets it go. Starting a thread takes only the
    interpreter's reentrant thread-registry lock, which the main thread may hold."""

    def handler(signum: int, _frame: FrameType | None) -> None:
        if log is not None:
            log.info("%s received", signal.Signals(signum).name)
        threading.Thread(target=event.set, name="signal-handler", daemon=True).start()

    return handler
