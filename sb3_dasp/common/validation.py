"""Checks of constructor arguments: a bad value is refused at construction, with its name and the allowed range."""

from __future__ import annotations

import difflib
import math
import numbers
from collections.abc import Collection
from typing import Any


def check_number(
    name: str,
    value: Any,
    low: float | None = None,
    high: float | None = None,
    *,
    low_open: bool = False,
    integer: bool = False,
) -> None:
    """Refuse a value that is not a finite number in ``[low, high]`` (``(low, high]`` with ``low_open``).

    :param name: the argument's name, for the message
    :param value: its value
    :param low: the smallest allowed value (None: no bound)
    :param high: the largest allowed value (None: no bound)
    :param low_open: exclude ``low`` itself
    :param integer: require an integer
    :raises ValueError: naming the argument, its value and the allowed range
    """
    kind = "an integer" if integer else "a number"
    numeric = isinstance(value, numbers.Integral) if integer else isinstance(value, numbers.Real)
    if isinstance(value, bool) or not numeric or not math.isfinite(value):
        raise ValueError(f"{name}={value!r} must be {kind}{_range(low, high, low_open)}")
    if (low is not None and (value < low or (low_open and value == low))) or (high is not None and value > high):
        raise ValueError(f"{name}={value!r} must be {kind}{_range(low, high, low_open)}")


def check_choice(name: str, value: Any, choices: Collection[str]) -> None:
    """Refuse a value that is not one of ``choices``.

    :param name: the argument's name, for the message
    :param value: its value
    :param choices: the values allowed
    :raises ValueError: naming the argument, its value, the closest choice (for a string) and every choice
    """
    if isinstance(value, str) and value in choices:
        return
    close = difflib.get_close_matches(value, choices, n=1) if isinstance(value, str) else []
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise ValueError(f"{name}={value!r} is not one of {', '.join(map(repr, choices))}.{hint}")


def check_bool(name: str, value: Any, allow_none: bool = False) -> None:
    """Refuse a value that is not True or False (a string such as ``"false"`` would count as true).

    :param name: the argument's name, for the message
    :param value: its value
    :param allow_none: accept None too (the argument's "use the default" value)
    :raises ValueError: naming the argument and its value
    """
    if not (isinstance(value, bool) or (allow_none and value is None)):
        raise ValueError(f"{name}={value!r} must be True or False{' (or None)' if allow_none else ''}")


def check_kwargs(name: str, value: Any) -> None:
    """Refuse a value that is neither None nor a dict of keyword arguments (such as ``policy_kwargs``).

    :param name: the argument's name, for the message
    :param value: its value
    :raises ValueError: naming the argument and its value
    """
    if value is not None and not isinstance(value, dict):
        raise ValueError(f"{name}={value!r} must be a dict of keyword arguments or None, e.g. dict(net_arch=[256])")


def _range(low: float | None, high: float | None, low_open: bool) -> str:
    if low is None and high is None:
        return " (finite)"
    if high is None:
        return f" {'>' if low_open else '>='} {low}"
    if low is None:
        return f" <= {high}"
    return f" in {'(' if low_open else '['}{low}, {high}]"


def check_target_entropy(target_entropy: Any) -> None:
    """Refuse a target entropy that is neither a finite number nor ``"auto"`` (-dim(A), SB3's).

    :param target_entropy: the argument
    :raises ValueError: naming the value and the accepted forms
    """
    if target_entropy == "auto":
        return
    try:
        check_number("target_entropy", target_entropy)
    except ValueError:
        raise ValueError(f"target_entropy={target_entropy!r} must be a finite number or 'auto'") from None


def check_ent_coef(ent_coef: Any) -> None:
    """Refuse an entropy coefficient that is neither a number >= 0 (0: no entropy bonus) nor ``"auto"`` /
    ``"auto_<positive initial value>"``.

    :param ent_coef: the entropy coefficient argument
    :raises ValueError: naming the value and the accepted forms
    """
    message = f"ent_coef={ent_coef!r} must be a number >= 0, 'auto' or 'auto_<initial value>' (e.g. 'auto_0.1')"
    if isinstance(ent_coef, str):
        if ent_coef == "auto":
            return
        if not ent_coef.startswith("auto_"):
            raise ValueError(message)
        try:
            initial = float(ent_coef[len("auto_") :])
        except ValueError:
            raise ValueError(message) from None
        if not (math.isfinite(initial) and initial > 0):
            raise ValueError(message)
        return
    try:
        check_number("ent_coef", ent_coef, 0.0)
    except ValueError:
        raise ValueError(message) from None
