"""The project's own error base class: :class:`WecsError`.

Every error the project raises for bad input — a scenario (``ScenarioError``), the service
configuration (``ConfigError``), a ``[machine]`` table, the DBC (``ProtocolConfigError``), a
frame that cannot be encoded, a zenoh setting, a token file, a record directory, a fault
spec — derives from it, with a message that is one line naming where the problem is and
what it is. The command-line tools print that line and exit with status 2; a caller that
embeds the project catches ``WecsError`` for all of them. The subclasses also derive from
``ValueError`` (what they were before), so existing ``except ValueError`` handlers still
see them.
"""

from __future__ import annotations


class WecsError(Exception):
    """Base of the project's errors: the message is one line naming the problem."""


def one_line(text: str) -> str:
    """``text`` with its line breaks replaced by spaces (error messages are one line)."""
    return text.replace("\r", " ").replace("\n", " ")
