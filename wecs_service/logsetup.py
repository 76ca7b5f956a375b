"""``--log-level`` for every tool: case-insensitive, ``WECS_LOG_LEVEL`` when not given.

Precedence as for the service's settings: the flag, then the environment variable
``WECS_LOG_LEVEL``, then the tool's default. A bad value is a one-line error (exit 2): the
flag's through argparse, the variable's through :class:`LogLevelError`.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Mapping
from typing import Final

from wecs_service.errors import WecsError

LEVELS: Final = ("DEBUG", "INFO", "WARNING", "ERROR")
ENV_LOG_LEVEL: Final = "WECS_LOG_LEVEL"
FORMAT: Final = "%(asctime)s %(levelname)s %(name)s: %(message)s"


class LogLevelError(WecsError, ValueError):
    """``WECS_LOG_LEVEL`` holds no logging level (one line)."""


def _level(text: str) -> str:
    level = text.strip().upper()
    if level not in LEVELS:
        raise argparse.ArgumentTypeError(
            f"unknown log level {text!r} (choose from {', '.join(LEVELS)}, any case)")
    return level


def add_log_level_arg(parser: argparse.ArgumentParser | argparse._ArgumentGroup,
                      default: str = "INFO") -> None:
    """Add ``--log-level LEVEL`` (None when not given: :func:`log_level` resolves it)."""
    parser.add_argument("--log-level", type=_level, default=None, metavar="LEVEL",
                        help=f"{'|'.join(LEVELS)}, any case (default: ${ENV_LOG_LEVEL}, "
                        f"else {default})")


def log_level(given: str | None, default: str = "INFO",
              env: Mapping[str, str] | None = None) -> str:
    """The level to use: ``given`` (the flag), else ``$WECS_LOG_LEVEL``, else ``default``.

    Raises :class:`LogLevelError` for a bad ``WECS_LOG_LEVEL``."""
    if given is not None:
        return given
    text = (os.environ if env is None else env).get(ENV_LOG_LEVEL, "").strip()
    if not text:
        return default
    try:
        return _level(text)
    except argparse.ArgumentTypeError as exc:
        raise LogLevelError(f"{ENV_LOG_LEVEL}: {exc}") from None


def setup_logging(level: str) -> None:
    """Log to stderr at ``level`` with the project's format.

    The level is the handler's as well as the root logger's: a library that sets its own
    loggers lower (``dask.distributed`` logs its scheduler's and workers' start at INFO)
    is not printed below ``level``."""
    handler = logging.StreamHandler(sys.stderr)
    handler.setLevel(level)
    handler.setFormatter(logging.Formatter(FORMAT))
    logging.basicConfig(level=level, handlers=[handler])
