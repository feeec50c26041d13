"""Emissions of plain families: the engine's hooks on one data column."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from ..engine.problem import Emission
from ..reductions import column_sums

if TYPE_CHECKING:
    from .family import CompiledFamily

CHUNK = 2**16  # rows of data per vectorised log-density evaluation


@dataclass
class FusedPass:
    """What a fused pass leaves for the M-step and the criterion: the kernel's sums (a
    `fabdsl.engine.fb_fused.FusedResult`, which the engine reads too) and the centres
    the statistics were taken at."""

    result: object
    centres: np.ndarray | None


def floor_of(spread: np.ndarray) -> np.ndarray:
    """The smallest scale an M-step may return: 1e-3 of the data's spread (1 if none)."""
    return 1e-3 * np.where(spread > 0, spread, 1.0)


class FamilyEmission(Emission):
    """One plain family's term of the per-step emission, on its data column.

    Its M-step is a family's `solve` on sums over the rows (`partial`), so the same code
    fits data held in one piece (`mstep`) and data in shards (`fabdsl.engine.sharded`).
    """

    distributable = True

    def __init__(self, fam: CompiledFamily, x: np.ndarray, mask: np.ndarray, weighted: bool):
        self.fam = fam
        self.role = fam.role
        self.weighted = weighted
        self.observed = mask & ~np.isnan(x).any(axis=-1)
        self.column = x  # (n, T, width), for the fused E-step (no copy)
        self.x = x[self.observed]
        spread = np.nanstd(self.x, axis=0) if self.x.size else np.ones(x.shape[-1])
        self.floor = floor_of(spread)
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

    def rows(self, weights: np.ndarray) -> np.ndarray:
        """(N, K) weights of the observed rows of an (n, T, K) array."""
        # every step observed (the usual case): a view, not an (N, K) copy
        return weights.reshape(-1, weights.shape[-1]) if self._all else weights[self.observed]

    def mstep(self, weights, values, previous, penalise: bool = True,
              shrink: float = 0.0) -> dict:
        return self.fam.fit(self.x, self.rows(weights), values, previous, self.floor)

    def partial(self, weights, values, name: str, *args):
        return self.fam.partial(name, self.x, self.rows(weights), values, *args)

    def solve(self, reduce, values, previous, floor) -> dict:
        return self.fam.solve(reduce, values, previous, floor)

    def first_partial(self, K: int) -> tuple | None:
        mstep = self.fam.mstep
        if mstep is None:
            return None
        if mstep.kind == "numerical":
            return ("total",)
        if mstep.centred:
            return ("centres",)
        return ("statistics", np.zeros((K, self.fam.width)))

    # ---- the fused E-step (fabdsl.engine.fused_engine) ----------------------------------
    def fusable(self) -> bool:
        from .fused import try_fused_functions

        return self.fam.mstep is not None and self.fam.mstep.kind == "closed-form" and \
            try_fused_functions(self.fam) is not None

    def fused_pass(self, params, values, q_prev, lengths, log_p0, A, index, log_term,
                   depart_term, previous_sums=None):
        """One fused forward-backward at `params`: (posterior, the pass's sums).

        `previous_sums`, of the pass that made `q_prev`, saves computing its means."""
        from .fused import fused_estep, fused_functions, weighted_means

        centres = None
        if fused_functions(self.fam).centred:  # at q_prev's weighted means: well conditioned
            if previous_sums is not None and len(previous_sums.result.first) == len(values):
                centres = weighted_means(self.fam, previous_sums.result,
                                         np.zeros((len(values), self.fam.width)))
            else:
                w = self.rows(q_prev)
                total = column_sums(w)[:, None]
                means = (w.T @ self.x) / np.where(total > 0, total, 1.0)
                centres = np.where(total > 0, means, 0.0)
        result = fused_estep(self.fam, self.column, lengths, values, params, log_p0, A, index,
                             centres=centres, log_term=log_term, depart_term=depart_term,
                             observed=self.observed, return_q=True)
        return result.q, FusedPass(result, centres)

    def fused_mstep(self, sums, values, previous) -> dict:
        from .fused import closed_form_params

        return closed_form_params(self.fam, sums.result, values, sums.centres, previous,
                                  self.floor)

    def fused_expected(self, sums, values, params) -> float:
        """sum q log f at `params`, q the fused pass's posterior."""
        from .fused import expected_log_density

        return expected_log_density(self.fam, sums.result, values, sums.centres, params)

    def column_sums(self) -> tuple[int, np.ndarray]:
        return len(self.x), self.x.sum(axis=0)

    def column_spread(self, mean: np.ndarray) -> np.ndarray:
        return ((self.x - mean) ** 2).sum(axis=0)
