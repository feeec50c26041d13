"""What the families written in matrix form on `fd.Real(d)` share (`fd.Multinomial`,
`fd.MultivariateNormal`): not elementwise, so not sympy families, but declared, bound and
fitted the same way. A family's module adds its count, its JSON, its sampler, its
log-density of the observed rows and its M-step from sums."""

from __future__ import annotations

import numpy as np

from ..engine.problem import Emission
from ..errors import ModelError
from .emissions import ObservedRows
from .mixture import LocalSums


class CompiledVectorFamily:
    """A declaration of a matrix-form family on its vector space fd.Real(d), d >= 2.

    A subclass sets `kind`, `needs` (what the family needs of the space, for the message
    when the space is another) and `hint` (what to use on that space), and its `count`
    of free parameters per state from `d`.
    """

    kind: str
    needs: str
    hint: str
    count: int

    def __init__(self, decl, variable, where: str):
        self.family = decl
        self.variable = variable
        self.role = variable.role
        self.where = where
        space = variable.space
        if space.discrete or space.dim is None or space.dim < 2:
            raise ModelError(f"{where}: {self.needs}, but the {self.role} space is "
                             f"{space.describe()}; {self.hint}")
        self.d = space.dim

    def check_fixed(self, values: np.ndarray) -> None:
        return None  # nothing can be fixed: every parameter is fitted

    def complexity(self, params: dict, k: int) -> None:
        return None  # the count is fixed (no structure to choose)


class VectorEmission(ObservedRows, Emission):
    """A matrix-form family on its data column: the steps whose d values are all
    recorded, held as rows ``x`` (N, d); the M-step is the family's `solve` on sums of its
    `partial` over those rows (or over shards of them).

    A subclass gives `row_log_density` and `solve`, `partial` and `first_partial`; its
    `floor` is what `mstep` passes to `solve` (None for a family without a scale).
    """

    distributable = True
    floor: np.ndarray | None = None

    def __init__(self, compiled: CompiledVectorFamily, x: np.ndarray, mask: np.ndarray,
                 weighted: bool):
        self.compiled = compiled
        self.role = compiled.role
        self.weighted = weighted
        self.observed = mask & ~np.isnan(x).any(axis=-1)
        self.x = x[self.observed]

    def n_free(self) -> int:
        return self.compiled.count

    def row_log_density(self, params: dict) -> np.ndarray:
        """(N, K) log-density of each observed row under each state."""
        raise NotImplementedError

    def log_density(self, params, values) -> np.ndarray:
        n, T = self.observed.shape
        out = np.zeros((n, T, len(values)))
        out[self.observed] = self.row_log_density(params)
        return out

    def mstep(self, weights, values, previous, penalise: bool = True,
              shrink: float = 0.0) -> dict:
        return self.solve(LocalSums(self, weights, values), values, previous, self.floor)
