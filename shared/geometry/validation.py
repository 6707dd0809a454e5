"""Argument checks shared by the math modules.

Every public function of the geometry core checks its inputs here, so a NaN or an infinity
coming from a corrupted MAVLink field fails loudly with the argument's name instead of
propagating into a published position.
"""

from __future__ import annotations

import math

import numpy as np


def require_finite(**arrays) -> None:
    """Raise ``ValueError`` naming the first argument that holds NaN or +/-inf.

    Each keyword is an argument name and its value (scalar or array-like of numbers).
    """
    for name, value in arrays.items():
        if type(value) is float or type(value) is int:  # the common case, without numpy's overhead
            if not math.isfinite(value):
                raise ValueError(f"{name} must be finite, got {value!r}")
            continue
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"{name} must be numeric, got {value!r}") from exc
        if arr.size <= _SMALL:  # a vector or a 3x3: Python's test of each element, a quarter of numpy's cost
            if not all(map(math.isfinite, arr.ravel().tolist())):
                raise ValueError(f"{name} must be finite, got {value!r}")
        elif not np.isfinite(arr).all():  # the method: np.all's dispatch wrapper cost more than the test
            raise ValueError(f"{name} must be finite, got {value!r}")


_SMALL = 16
"""Up to this many elements :func:`require_finite` tests each on Python floats (0.7 us for 3 or 4,
1.2 us for 16, against 2.7 us for ``np.isfinite(arr).all()``, measured); more go to numpy."""


def require_positive(**arrays) -> None:
    """Raise ``ValueError`` naming the first argument that is not finite and > 0."""
    require_finite(**arrays)
    for name, value in arrays.items():
        if type(value) is float or type(value) is int:  # the common case, without numpy's overhead
            if not value > 0.0:
                raise ValueError(f"{name} must be > 0, got {value!r}")
        elif not (np.asarray(value, dtype=float) > 0.0).all():
            raise ValueError(f"{name} must be > 0, got {value!r}")


def as_vector(name: str, value, length: int) -> np.ndarray:
    """Return ``value`` as a finite float vector of ``length`` elements (last axis)."""
    arr = np.asarray(value, dtype=float)
    if arr.shape[-1:] != (length,):
        raise ValueError(f"{name} must have a last dimension of {length}, got shape {arr.shape}")
    require_finite(**{name: arr})
    return arr
