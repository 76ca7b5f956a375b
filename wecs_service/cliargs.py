"""What every console script of WECS does with bad arguments: one line, exit status 2.

``OneLineParser`` is an :class:`argparse.ArgumentParser` whose errors are one line on
stderr, ``PROG: error: message`` (a message with line breaks is joined), and exit status
:data:`EXIT_USAGE`; nothing has started when it exits. Every ``build_parser()`` of the
tools (``wecs-service``, ``wecs-sim``, ``wecs-demo``, ``wecs-dashboard``,
``wecs-experiment``, ``wecs-bench``, ``wecs-soak``, ``wecs-export``, ``wecs-replay``,
``wecs-foxglove``) builds one, so each parser can be tested on its own.
"""

from __future__ import annotations

import argparse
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
