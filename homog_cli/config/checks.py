"""Value checks of the config's sections: each raises InvalidInputError naming the key and what
was expected."""

from __future__ import annotations

import math

from ..errors import InvalidInputError

__all__ = ["check_int", "check_number", "check_bool", "check_choice"]


def check_int(obj, name: str, lo: int | None = None, hi: int | None = None) -> None:
    v = getattr(obj, name)
    if isinstance(v, bool) or not isinstance(v, int) or (lo is not None and v < lo) or (hi is not None and v > hi):
        rng = f" from {lo} to {hi}" if lo is not None and hi is not None else (f" >= {lo}" if lo is not None else "")
        raise InvalidInputError(f"{name}: expected an integer{rng}, got {v!r}")


def check_number(obj, name: str, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> None:
    v = getattr(obj, name)
    ok = (not isinstance(v, bool) and isinstance(v, (int, float)) and math.isfinite(v)
          and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi))
    if not ok:
        interval = f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
        raise InvalidInputError(f"{name}: expected a number in {interval}, got {v!r}")


def check_bool(obj, *names: str) -> None:
    for name in names:
        v = getattr(obj, name)
        if not isinstance(v, bool):
            raise InvalidInputError(f"{name}: expected true or false, got {v!r}")


def check_choice(obj, name: str, choices: tuple) -> None:
    v = getattr(obj, name)
    if v not in choices:
        raise InvalidInputError(f"{name}: expected one of {', '.join(choices)}, got {v!r}")
