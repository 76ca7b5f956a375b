"""The one TOML loader of the project: files into typed, frozen dataclasses.

Scenarios (:mod:`wecs_service.scenario`), the service configuration
(:mod:`wecs_service.daemon.config`, with its ``[machine]`` table) and the simulator's
configuration are all read through here:

- :func:`read_toml` reads a file (or bytes) and parses it, with one-line errors for a
  missing or unreadable file, bytes that are not UTF-8 and invalid TOML;
- :func:`build` checks one table's keys against a dataclass's fields (unknown keys are
  errors) and converts each value to the field's type (:func:`convert`): booleans are not
  numbers, integers are accepted where floats are expected, numbers must be finite, arrays
  become tuples, ``Literal`` fields take one of their values, ``X | None`` an ``X`` (TOML
  has no null).

Each problem is a :class:`TomlValueError` carrying the dotted key and the problem
("must be a number, got string"); the caller wraps it into its own one-line error
(``ScenarioError``, ``ConfigError``) with the origin (the file name).
"""

from __future__ import annotations

import math
import pathlib
import tomllib
import types
from dataclasses import fields
from typing import Any, Literal, Union, get_args, get_origin, get_type_hints

from wecs_service.errors import WecsError, one_line


class TomlValueError(WecsError, ValueError):
    """A TOML file or value is invalid: ``key`` (dotted, "" for the file) and ``problem``."""

    def __init__(self, key: str, problem: str) -> None:
        problem = one_line(problem)
        super().__init__(f"{key} {problem}" if key else problem)
        self.key = key
        self.problem = problem


def toml_type(value: object) -> str:
    """The TOML name of a parsed value's type, for messages."""
    names = {bool: "boolean", int: "integer", float: "float", str: "string", list: "array"}
    if isinstance(value, dict):
        return "table"
    return names.get(type(value), type(value).__name__)


def parse_toml(raw: bytes) -> dict[str, Any]:
    """Parse TOML ``raw`` (UTF-8); raises :class:`TomlValueError` (key "")."""
    try:
        return tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError as exc:
        raise TomlValueError(
            "", f"invalid TOML: not UTF-8 ({exc.reason} at byte {exc.start})") from exc
    except tomllib.TOMLDecodeError as exc:
        raise TomlValueError("", f"invalid TOML: {exc}") from exc


def read_toml(path: str | pathlib.Path, *, not_found_hint: str = "") -> dict[str, Any]:
    """Read and parse the TOML file ``path``; raises :class:`TomlValueError` (key "") if it
    is missing (message ``file not found`` + ``not_found_hint``), not a file, unreadable,
    not UTF-8 or not valid TOML."""
    p = pathlib.Path(path)
    if not p.exists():
        raise TomlValueError("", f"file not found{not_found_hint}")
    if not p.is_file():
        raise TomlValueError("", "not a file")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise TomlValueError("", f"cannot read: {exc.strerror or exc}") from exc
    return parse_toml(raw)


def convert(value: object, tp: Any, key: str) -> Any:
    """Check ``value`` (as parsed by tomllib) against the field type ``tp``; return it
    converted (int → float where a float is expected, arrays → tuples). Raises
    :class:`TomlValueError` naming ``key``."""
    kind = get_origin(tp)
    args = get_args(tp)
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise TomlValueError(key, f"must be a number, got {toml_type(value)}")
        if not math.isfinite(value):
            raise TomlValueError(key, f"must be finite, got {value!r}")
        return float(value)
    if tp is bool:
        if not isinstance(value, bool):
            raise TomlValueError(key, f"must be a boolean, got {toml_type(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise TomlValueError(key, f"must be an integer, got {toml_type(value)}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise TomlValueError(key, f"must be a string, got {toml_type(value)}")
        return value
    if kind is Literal:
        if not isinstance(value, str) or value not in args:
            allowed = "|".join(str(a) for a in args)
            raise TomlValueError(key, f"must be one of {allowed}, got {value!r}")
        return value
    if kind in (Union, types.UnionType):
        # ``X | None``: TOML has no null, so a present value must be an X.
        (inner,) = [a for a in args if a is not type(None)]
        return convert(value, inner, key)
    if kind is tuple:
        if not isinstance(value, list):
            raise TomlValueError(key, f"must be an array, got {toml_type(value)}")
        if len(args) == 2 and args[1] is Ellipsis:
            element_types = [args[0]] * len(value)
        elif len(value) != len(args):
            raise TomlValueError(key, f"must be an array of {len(args)}, got {len(value)} items")
        else:
            element_types = list(args)
        return tuple(
            convert(v, t, f"{key}[{i}]")
            for i, (v, t) in enumerate(zip(value, element_types, strict=True))
        )
    raise TypeError(f"unsupported field type {tp!r} for {key}")  # a programming error


def build(cls: type[Any], data: dict[str, Any], prefix: str = "",
          skip: frozenset[str] | set[str] = frozenset()) -> dict[str, Any]:
    """Type-check the keys of one table against ``cls``'s fields; return constructor kwargs.

    ``prefix`` is the dotted table name with its dot ("" for the top level); keys in
    ``skip`` (sub-tables the caller handles) are left out. Raises :class:`TomlValueError`
    for an unknown key or table and a value of the wrong type.
    """
    hints = get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        dotted = f"{prefix}{key}"
        if key in skip:
            continue
        if key not in names:
            what = "table" if isinstance(value, dict) else "key"
            raise TomlValueError("", f"unknown {what} {dotted!r}")
        kwargs[key] = convert(value, hints[key], dotted)
    return kwargs


def sub_table(data: dict[str, Any], name: str) -> dict[str, Any]:
    """The sub-table ``name`` of ``data`` ({} if absent); raises :class:`TomlValueError` if
    it is not a table."""
    value = data.get(name, {})
    if not isinstance(value, dict):
        raise TomlValueError("", f"{name} must be a table, got {toml_type(value)}")
    return value
