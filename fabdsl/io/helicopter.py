"""Turning recorded helicopter flights into the data contract (paper section 5.3).

The flights of Abbeel et al. (2010) are not redistributable; this module documents the
layout fabdsl expects and reduces it to the scalar observations and actions of
`models/helicopter.py`:

* ``angles``: (n, T, 3) angle readings in [-1, 1] (the observation),
* ``sticks``: (n, T, 4) control-stick inputs in [-1, 1] (the action),
* ``lengths``: optional (n,) steps per flight.
"""

from __future__ import annotations

import numpy as np

from ..errors import DataError


def from_flights(angles: np.ndarray, sticks: np.ndarray, lengths: np.ndarray | None = None,
                 source: str = "flights") -> dict[str, np.ndarray]:
    """Data-contract arrays: observations = |angles|, actions = |sticks| (Euclidean norms)."""
    angles = np.asarray(angles, dtype=float)
    sticks = np.asarray(sticks, dtype=float)
    if angles.ndim != 3 or angles.shape[2] != 3:
        raise DataError(f"{source}: 'angles' needs shape (n, T, 3), got {angles.shape}")
    if sticks.ndim != 3 or sticks.shape[2] != 4:
        raise DataError(f"{source}: 'sticks' needs shape (n, T, 4), got {sticks.shape}")
    if angles.shape[:2] != sticks.shape[:2]:
        raise DataError(
            f"{source}: 'angles' {angles.shape} and 'sticks' {sticks.shape} differ in (n, T)"
        )
    out = {"observations": np.linalg.norm(angles, axis=2),
           "actions": np.linalg.norm(sticks, axis=2)}
    if lengths is not None:
        out["lengths"] = np.asarray(lengths)
    return out
