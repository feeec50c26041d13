"""Emissions of plain families: the engine's hooks on one data column."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..engine.problem import Emission

if TYPE_CHECKING:
    from .family import CompiledFamily

CHUNK = 2**16  # rows of data per vectorised log-density evaluation


class FamilyEmission(Emission):
    """One plain family's term of the per-step emission, on its data column."""

    def __init__(self, fam: CompiledFamily, x: np.ndarray, mask: np.ndarray, weighted: bool):
        self.fam = fam
        self.role = fam.role
        self.weighted = weighted
        self.observed = mask & ~np.isnan(x).any(axis=-1)
        self.x = x[self.observed]
        spread = np.nanstd(self.x, axis=0) if self.x.size else np.ones(x.shape[-1])
        spread = np.where(spread > 0, spread, 1.0)
        self.floor = 1e-3 * spread
        self._fixed_cache = (None, None)
        self._rows = np.flatnonzero(self.observed)  # flat (n * T) positions of self.x
        self._all = bool(self.observed.all())

    def n_free(self) -> int:
        return int(self.fam.count)

    def log_density(self, params, values) -> np.ndarray:
        """(n, T, K), zero where the step is padding or the value is missing."""
        key = tuple(values.tolist())
        if not self.fam.free and self._fixed_cache[0] == key:
            return self._fixed_cache[1]  # a known density changes only with the state set
        n, T = self.observed.shape
        out = np.zeros((n, T, len(values)))
        rows = out.reshape(n * T, len(values))
        for i in range(0, len(self.x), CHUNK):  # bounded temporaries on long data
            block = self.fam.log_density(self.x[i : i + CHUNK], values, params)
            if self._all:
                rows[i : i + CHUNK] = block
            else:
                rows[self._rows[i : i + CHUNK]] = block
        if not self.fam.free:
            self._fixed_cache = (key, out)
        return out

    def mstep(self, weights, values, previous, penalise: bool = True,
              shrink: float = 0.0) -> dict:
        # every step observed (the usual case): a view, not an (N, K) copy
        w = weights.reshape(-1, weights.shape[-1]) if self._all else weights[self.observed]
        if previous is None:
            previous = self.fam.initial_params(self.x, w, self.floor)
        return self.fam.fit(self.x, w, values, previous, self.floor)
