"""Checks of user arguments at the API boundary, shared by every module: each raises
``ValueError`` naming the argument."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["check_int", "check_choice"]


def check_int(name: str, value: Any, lo: int = 1, hi: int | None = None) -> int:
    """``value`` as an ``int`` in ``[lo, hi]`` (``hi=None``: no upper bound), else
    ``ValueError`` naming ``name`` and the range. ``bool`` is not an integer here."""
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, (bool, np.bool_))
    if not ok or value < lo or (hi is not None and value > hi):
        if hi is None and lo == 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
        allowed = f"in [{lo}, {hi}]" if hi is not None else f">= {lo}"
        raise ValueError(f"{name} must be an integer {allowed}, got {value!r}")
    return int(value)


def check_choice(name: str, value: Any, choices: tuple) -> Any:
    """``value`` if it is one of ``choices``, else ``ValueError`` naming ``name``."""
    if not isinstance(value, str) or value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
    return value
