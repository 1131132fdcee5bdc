"""Bad input: the error classes and the two checks whose messages name the allowed values.

Every layer above uses these, so that a bad value reads the same wherever it is caught:
``<field>=<value> is not allowed: choose one of <a>, <b>`` for a name from a fixed set and
``<field>=<value> is out of range: allowed <range>`` for everything else. A
:class:`UserError` is an input the user can fix; the command lines print its message on one
line and exit with status 2 (docs/runs.md, "Errors"); any other exception is a bug and keeps
its traceback.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any


class UserError(ValueError):
    """An input the user can fix; the message says what is wrong and what is allowed."""


class ParamError(UserError):
    """A parameter out of its range; the message names the field and the allowed values."""


class ParamTypeError(ParamError, TypeError):
    """A parameter of the wrong type; the message names the field and the type."""


class MissingFileError(UserError, FileNotFoundError):
    """A file or folder named by the user that does not exist; the message names it."""


def check_choice(name: str, value: Any, allowed: Iterable[Any]) -> None:
    """Raise :class:`ParamError` unless ``value`` is one of ``allowed``.

    Args:
        name: the field as the user writes it, e.g. ``"env"`` or ``"train.precision"``.
        value: the value given.
        allowed: the allowed values, in the order the message lists them.
    """
    options = tuple(allowed)
    # A bool equals 0/1 and a float equals an int: only a value of an allowed type counts.
    if not any(value == o and type(value) is type(o) for o in options):
        listed = ", ".join(str(o) for o in options)
        raise ParamError(f"{name}={value!r} is not allowed: choose one of {listed}")


def check_range(cond: bool, name: str, allowed: str, value: Any) -> None:
    """Raise :class:`ParamError` naming ``name``, ``value`` and ``allowed`` unless ``cond``.

    Args:
        cond: whether ``value`` is allowed.
        name: the field as the user writes it.
        allowed: the allowed values in words, e.g. ``">= 1"`` or ``"(0, 1]"``.
        value: the value given.
    """
    if not cond:
        raise ParamError(f"{name}={value!r} is out of range: allowed {allowed}")
