"""Shared check of the recovery tests: fitted states against the true ones."""

from __future__ import annotations

import numpy as np


def assert_observations_recovered(result, truth: dict, order_by: str, names: list[str],
                                  atol: float) -> list[dict]:
    """Match fitted states to true ones by sorting both on the observation parameter
    `order_by` (an HMM's states are labels), then compare `names` within `atol`; returns
    the fitted observation parameters in that order."""
    rows = sorted((s["observation"] for s in result.parameters()["states"]),
                  key=lambda o: o[order_by])
    want = sorted((s["observation"] for s in truth["states"]), key=lambda o: o[order_by])
    for got, true in zip(rows, want, strict=True):
        np.testing.assert_allclose([got[n] for n in names], [true[n] for n in names],
                                   atol=atol)
    return rows
