"""Constructor kwargs checked where an env declares them, with reasons a person can act on.

Each built-in env checks its kwargs in its constructor with these helpers, so that a value it
cannot honour is refused with the kwarg, the value and what is allowed, instead of being
clamped, replaced, or failing later in a comparison deep inside MiniGrid. `not_honoured` then
checks a built env against the kwargs asked of it (the settings it kept), for every env, a
plugin's included: the study config refuses an env whose settings differ from its kwargs.
"""

from __future__ import annotations

import math
import numbers
import reprlib
from collections.abc import Mapping
from typing import Any

import numpy as np


class EnvKwargsError(ValueError):
    """Env kwargs that an env does not honour (the message names each kwarg and its value)."""


_REPR = reprlib.Repr()
_REPR.maxstring, _REPR.maxother, _REPR.maxlevel = 40, 40, 2
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = 4


def shown(value: Any) -> str:
    """`value` and its type, short (`'four' (str)`): what a refusal quotes of a kwarg."""
    return f"{_REPR.repr(value)} ({type(value).__name__})"


def _span(low: Any, high: Any) -> str:
    return f"{'-inf' if low is None else low}..{'inf' if high is None else high}"


def integer(
    name: str, value: Any, low: int | None = None, high: int | None = None, why: str = ""
) -> int:
    """`value` as an int in [low, high] (None: unbounded), or TypeError / ValueError naming
    the kwarg, the value and the range, with `why` (a bool is no integer: a YAML `true` is no
    1, and a float or a string is refused, not converted)."""
    span = "" if low is None and high is None else f" in {_span(low, high)}"
    why = f" ({why})" if why else ""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{name} must be an integer{span}{why}, got {shown(value)}")
    value = int(value)
    if (low is not None and value < low) or (high is not None and value > high):
        raise ValueError(f"{name} must be in {_span(low, high)}{why}, got {value}")
    return value


def real(name: str, value: Any, low: float, high: float) -> float:
    """`value` as a finite float in [low, high], or TypeError / ValueError naming the kwarg."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"{name} must be a number in [{low}, {high}], got {shown(value)}")
    value = float(value)
    if not (math.isfinite(value) and low <= value <= high):
        raise ValueError(f"{name} must be in [{low}, {high}], got {value}")
    return value


def odd_view(name: str, value: Any) -> int:
    """An egocentric view's side: an odd integer of at least 3 (MiniGrid centres the agent)."""
    value = integer(name, value, 3)
    if value % 2 == 0:
        raise ValueError(f"{name} must be odd (the agent sits in the middle column), got {value}")
    return value


def cell(name: str, value: Any) -> tuple[int, int]:
    """A grid cell: a pair of integers (x, y), or TypeError naming the kwarg."""
    if (
        isinstance(value, str | bytes)
        or not hasattr(value, "__len__")
        or len(value) != 2
        or not all(isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in value)
    ):
        raise TypeError(f"{name} must be a cell [x, y] of two integers, got {shown(value)}")
    return int(value[0]), int(value[1])


def _plain(value: Any) -> Any:
    """Lists, tuples and arrays as tuples, numpy scalars as Python's (for comparisons)."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    if isinstance(value, list | tuple):
        return tuple(_plain(v) for v in value)
    return value.item() if isinstance(value, np.generic) else value


def settings_of(env: Any, kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """What the built `env` holds of each kwarg in `kwargs`: its attribute of that name where
    it has one (the value it kept, or derived from None), else the value asked."""
    return {k: _plain(getattr(env, k, v)) for k, v in kwargs.items()}


def not_honoured(env: Any, asked: Mapping[str, Any]) -> list[str]:
    """The kwargs in `asked` that the built `env` did not keep as asked (`'n_obstacles: asked
    1000000, built 3'`): an attribute of the kwarg's name that holds another value. None asks
    for the env's own default, and a kwarg without an attribute of its name cannot be read."""
    wrong = []
    for key, value in asked.items():
        if value is None or not hasattr(env, key):
            continue
        built = _plain(getattr(env, key))
        try:
            same = bool(built == _plain(value))
        except Exception:  # an attribute that does not compare to a plain value
            same = False
        if not same:
            wrong.append(f"{key}: asked {_REPR.repr(value)}, built {_REPR.repr(built)}")
    return wrong
