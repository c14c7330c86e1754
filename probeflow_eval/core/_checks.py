"""Small checks shared by the places that validate user input (configs, options)."""

from __future__ import annotations

from typing import Any

import numpy as np


def is_int(value: Any) -> bool:
    """An int (numpy's included), and not a bool: True is never a step count."""
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)
