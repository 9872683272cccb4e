"""Checks of single values that every layer uses (the DMP, the tasks, the specs, the simulator):
numbers, integers, a table's keys, a run's length. They import nothing of bioimp but its
errors, so any module may use them.

Each check raises `BioimpError` naming the field and what is allowed.
"""

from __future__ import annotations

import math
import numbers

import numpy as np

from bioimp.errors import BioimpError

MAX_STEPS = 10**8  # control steps of one run: 14 hours at 2000 Hz


def known_keys(raw: dict, allowed, where: str = "spec") -> None:
    extra = sorted(set(raw) - set(allowed))
    if extra:
        raise BioimpError(
            f"{where}: unknown key(s) {', '.join(extra)}; allowed: {', '.join(sorted(allowed))}"
        )


def is_number(value) -> bool:
    """A real number (int, float or a numpy scalar), not a boolean."""
    return isinstance(value, numbers.Real) and not isinstance(value, bool | np.bool_)


def is_integer(value) -> bool:
    """An integer (int or a numpy integer), not a boolean."""
    return isinstance(value, numbers.Integral) and not isinstance(
        value, bool | np.bool_
    )


def number(value, where: str, integer: bool = False):
    """A finite number (not a string, not a boolean) as float or int."""
    if not is_number(value):
        raise BioimpError(f"{where}: must be a number, got {value!r}")
    if not math.isfinite(value):
        raise BioimpError(f"{where}: must be finite, got {value!r}")
    if integer and int(value) != value:
        raise BioimpError(f"{where}: must be an integer, got {value!r}")
    return int(value) if integer else float(value)


def check_steps(steps: int, before: str, after: str = "") -> None:
    """Raise if a run of ``steps`` control steps is longer than `MAX_STEPS`: the message is
    ``before`` (the field and what made the steps), the count, then ``after``."""
    if steps > MAX_STEPS:
        raise BioimpError(
            f"{before} {steps:,} control steps{after}, more than the {MAX_STEPS:,} one run "
            "may take"
        )


def choice(value, allowed, where: str, *, quoted: bool = False):
    """``value`` if it is one of ``allowed``, else a `BioimpError` naming ``where`` and every
    allowed value (their reprs where ``quoted``)."""
    try:
        ok = value in allowed
    except (TypeError, ValueError):  # unhashable against a set or a dict, or an array
        ok = False
    if not ok:
        raise not_one_of(value, allowed, where, quoted=quoted)
    return value


def not_one_of(value, allowed, where: str, *, quoted: bool = False) -> BioimpError:
    """The error `choice` raises, for the last branch of a dispatch on ``value``: it names
    ``where`` and every allowed value (their reprs where ``quoted``)."""
    shown = ", ".join(map(repr if quoted else str, allowed))
    return BioimpError(f"{where}: {value!r} is not one of {shown}")
