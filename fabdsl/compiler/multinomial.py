"""Multinomial counts on `fd.Real(d)` (`fd.Multinomial`): d category counts per step, the
total known from the data. Not elementwise (the probabilities share one simplex), so
written in matrix form: log-density, count d - 1, and the closed-form M-step
p_k = sum_n w_nk x_n / sum_n w_nk n_n."""

from __future__ import annotations

import numpy as np

from ..errors import FabdslError
from .vector import CompiledVectorFamily, VectorEmission


class CompiledMultinomial(CompiledVectorFamily):
    """A `Multinomial` declaration on its vector space: count and JSON parameters."""

    kind = "multinomial"
    needs = "Multinomial needs fd.Real(d) with d >= 2 columns of counts"
    hint = "for one category per step use fd.Categorical on fd.Discrete(d)"

    def __init__(self, decl, variable, where: str):
        super().__init__(decl, variable, where)
        self.count = self.d - 1

    def describe_lines(self) -> list[str]:
        return ["  log-density: log n! - sum_j log x_j! + sum_j x_j log probs_j, n = sum_j x_j",
                f"  free parameters per state: {self.count} (a simplex of {self.d})",
                "  M-step: closed-form (the weighted shares of the counts)"]

    def bind(self, x: np.ndarray, mask: np.ndarray, weighted: bool, data=None):
        return MultinomialEmission(self, x, mask, weighted)

    def state_to_json(self, params: dict, k: int) -> dict:
        return {"probs": params["probs"][k].tolist()}

    def state_from_json(self, entries: list[dict], role: str, values, source: str) -> dict:
        probs = np.zeros((len(entries), self.d))
        for k, e in enumerate(entries):
            p = np.asarray(e["probs"], dtype=float).reshape(-1)
            if p.shape != (self.d,) or np.any(p < 0) or abs(p.sum() - 1) > 1e-6:
                raise FabdslError(f"{source}: state {k} (value {values[k]:g}) {role} "
                                  f"'probs' must be {self.d} non-negative numbers summing to "
                                  f"1, got {p.tolist()}")
            probs[k] = p
        return {"probs": probs}

    def sample(self, rng: np.random.Generator, values, rows: dict, context=None) -> np.ndarray:
        """`trials` draws per step (the declaration's: totals are data, not modelled)."""
        if self.family.trials is None:
            raise FabdslError(f"{self.where}: simulate needs the total of each step: declare "
                              f"fd.Multinomial(trials=n)")
        return rng.multinomial(self.family.trials, rows["probs"]).astype(float)


class MultinomialEmission(VectorEmission):
    """Multinomial counts on their data columns; the M-step from summed weighted counts."""

    def __init__(self, compiled: CompiledMultinomial, x, mask, weighted):
        super().__init__(compiled, x, mask, weighted)
        # the part of the log-density without parameters: log n! - sum log x_j!
        from scipy.special import gammaln  # 0.3 s to import: only where it is used

        self.base = gammaln(self.x.sum(axis=1) + 1) - gammaln(self.x + 1).sum(axis=1)

    def row_log_density(self, params) -> np.ndarray:
        logp = np.log(np.maximum(params["probs"], 1e-300))  # (K, d)
        return self.base[:, None] + self.x @ logp.T

    def partial(self, weights, values, name: str, *args):
        """``counts``: per state the weighted counts of each category (K, d)."""
        if name != "counts":
            raise ValueError(f"multinomial M-step: unknown sum {name!r}")
        return weights[self.observed].T @ self.x

    def first_partial(self, K: int) -> tuple | None:
        return ("counts",)

    def solve(self, reduce, values, previous, floor, penalise: bool = True,
              shrink: float = 0.0) -> dict:
        counts = reduce("counts")
        total = counts.sum(axis=1, keepdims=True)
        d = self.compiled.d
        probs = np.where(total > 0, counts / np.where(total > 0, total, 1.0), 1.0 / d)
        probs = np.maximum(probs, 1e-12)  # a category never seen keeps a finite log
        probs = probs / probs.sum(axis=1, keepdims=True)
        if previous is not None:
            empty = total[:, 0] <= 1e-300
            probs[empty] = previous["probs"][empty]
        return {"probs": probs}

    def scale_floor(self, spread: np.ndarray) -> np.ndarray:
        return np.ones_like(spread)  # no scale parameter
