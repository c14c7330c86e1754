"""Small checks shared by the places that validate user input (configs, options)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def is_int(value: Any) -> bool:
    """An int (numpy's included), and not a bool: True is never a step count."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def check_int(value: Any, what: str, low: int, high: int) -> int:
    """``value`` as an int in ``low..high``; a ValueError that states the bound otherwise (True is no count)."""
    if not is_int(value) or not low <= value <= high:
        raise ValueError(f"{what} must be an int in {low}..{high}, got {value!r}")
    return int(value)


def check_number(
    value: Any, what: str, low: float, high: float | None = None, unit: str = "", *, open_low: bool = False
) -> float:
    """``value`` as a finite float in ``[low, high]`` (``(low, ...`` with ``open_low``; None: no upper bound); a
    ValueError that states the bound otherwise, inf and nan included."""
    try:
        number = float(value) if isinstance(value, (int, float)) and not isinstance(value, bool) else math.nan
    except OverflowError:  # an int too large for a float
        number = math.inf
    above = low < number if open_low else low <= number
    if not (math.isfinite(number) and above and (high is None or number <= high)):
        bound = f"{'>' if open_low else '>='} {low:g}" + ("" if high is None else f" and <= {high:g}")
        raise ValueError(f"{what} must be {bound}{f' {unit}' if unit else ''} (a finite number), got {value!r}")
    return number
