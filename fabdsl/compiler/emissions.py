"""Emissions of plain families: the engine's hooks on one data column."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from ..engine.fb_fused import FusedPass
from ..engine.problem import Emission

if TYPE_CHECKING:
    from .family import CompiledFamily

CHUNK = 2**16  # rows of data per vectorised log-density evaluation


def floor_of(spread: np.ndarray) -> np.ndarray:
    """The smallest scale an M-step may return: 1e-3 of the data's spread (1 if none)."""
    return 1e-3 * np.where(spread > 0, spread, 1.0)


class ObservedRows:
    """The hooks every emission holding its observed rows as ``self.x`` shares: the
    column's sums and spread over this part's rows, and the scale floor from the spread
    of all parts (`floor_of`)."""

    def scale_floor(self, spread: np.ndarray) -> np.ndarray:
        """The smallest scale the M-step may return, from the data's spread (all parts)."""
        return floor_of(spread)

    @property
    def values_x(self) -> np.ndarray:
        """The rows' data values (`x` without any trailing input columns)."""
        return self.x

    def column_sums(self) -> tuple[int, np.ndarray]:
        return len(self.x), self.values_x.sum(axis=0)

    def column_spread(self, mean: np.ndarray) -> np.ndarray:
        return ((self.values_x - mean) ** 2).sum(axis=0)


class FamilyEmission(ObservedRows, Emission):
    """One plain family's term of the per-step emission, on its data column.

    Its M-step is a family's `solve` on sums over the rows (`partial`), so the same code
    fits data held in one piece (`mstep`) and data in shards (`fabdsl.engine.backend`).
    """

    distributable = True

    def __init__(self, fam: CompiledFamily, x: np.ndarray, mask: np.ndarray, weighted: bool):
        self.fam = fam
        self.role = fam.role
        self.weighted = weighted
        self.observed = mask & ~np.isnan(x).any(axis=-1)
        self.column = x  # (n, T, width), for the fused E-step (no copy)
        self.x = x[self.observed]  # with a family's inputs as trailing columns
        values = self.values_x
        spread = np.nanstd(values, axis=0) if values.size else np.ones(fam.width)
        self.floor = floor_of(spread)
        self._fixed_cache = (None, None)
        self._rows = np.flatnonzero(self.observed)  # flat (n * T) positions of self.x
        self._all = bool(self.observed.all())

    @property
    def values_x(self) -> np.ndarray:
        return self.x[:, : self.fam.width]

    def n_free(self) -> int:
        return int(self.fam.count)

    def global_groups(self, K: int) -> list[tuple[int, float]]:
        """Parameters tied across states (fd.shared): one group, penalised with the
        number of this part's observed steps (summed over parts by the engine)."""
        if not getattr(self.fam, "shared_count", 0):
            return []
        return [(self.fam.shared_count, float(len(self.x)))]

    def log_density(self, params, values) -> np.ndarray:
        """(n, T, K), zero where the step is padding or the value is missing."""
        key = tuple(values.tolist())
        if not self.fam.free and self._fixed_cache[0] == key:
            return self._fixed_cache[1]  # a known density changes only with the state set
        n, T = self.observed.shape
        # every row is written below where every step is observed: no zeros to write first
        out = (np.empty if self._all else np.zeros)((n, T, len(values)))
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

    def solve(self, reduce, values, previous, floor, penalise: bool = True,
              shrink: float = 0.0) -> dict:
        return self.fam.solve(reduce, values, previous, floor)  # no inner complexity

    def first_partial(self, K: int) -> tuple | None:
        mstep = self.fam.mstep
        if mstep is None:
            return None
        if mstep.kind == "numerical":
            return ("total",)
        if mstep.centred:
            return ("centres",)
        return ("statistics", np.zeros((K, self.fam.width)))


    # ---- the fused E-step (the `fused` kernel of fabdsl.engine.parts) -------------------
    def fusable(self) -> bool:
        from .fused import try_fused_functions

        mstep = self.fam.mstep
        return (mstep is None or mstep.kind == "closed-form") and \
            try_fused_functions(self.fam) is not None

    def fused_centres(self, previous: FusedPass | None, reduce, K: int) -> np.ndarray | None:
        """(K, width) where the next pass centres its statistics (None if it does not):
        the weighted means of the pass `previous` (that made the previous posterior), or
        from ``reduce("centres")`` over the previous posterior; zeros without either
        (`reduce` None). Any centre is exact; near the means, well conditioned."""
        from .fused import fused_functions, weighted_means

        if not fused_functions(self.fam).centred:
            return None
        if reduce is None:
            return np.zeros((K, self.fam.width))
        if previous is not None and len(previous.result.first) == K:
            return weighted_means(self.fam, previous.result, np.zeros((K, self.fam.width)))
        total, sums = reduce("centres")
        total = np.asarray(total)[:, None]
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(total > 0, sums / np.where(total > 0, total, 1.0), 0.0)

    def fused_kernel(self, params, values, centres) -> dict:
        """The fused pass's description at `params`: this column and its observed steps,
        and the family's generated functions and coefficients (`fused.fused_kernel`)."""
        from .fused import fused_kernel

        return {"x": self.column, "observed": self.observed,
                **fused_kernel(self.fam, values, params, centres)}

    def fused_partial(self, sums: FusedPass, name: str, *args):
        """The sum `solve` asks for by `name`, from the sums of a fused pass."""
        from .fused import FusedSums

        return FusedSums(self.fam, sums.result, sums.centres)(name, *args)

    def fused_expected(self, sums: FusedPass, values, params) -> float:
        """sum q log f at `params`, q the fused pass's posterior."""
        from .fused import expected_log_density

        return expected_log_density(self.fam, sums.result, values, sums.centres, params)
