"""The full-covariance Normal on `fd.Real(d)` (`fd.MultivariateNormal`).

Not elementwise, so not a sympy family: its log-density, its closed-form M-step (the
weighted mean and covariance from sums of `partial`, centred at the previous means for
accuracy) and its count D = d + d (d + 1) / 2 are written here once, in matrix form.
"""

from __future__ import annotations

import numpy as np

from ..errors import FabdslError
from .emissions import floor_of
from .vector import CompiledVectorFamily, VectorEmission

LOG_2PI = float(np.log(2 * np.pi))


class CompiledMultivariateNormal(CompiledVectorFamily):
    """A `MultivariateNormal` declaration on its vector space: count and JSON parameters."""

    kind = "multivariate-normal"
    needs = "MultivariateNormal needs a real vector space fd.Real(d) with d >= 2"
    hint = "use fd.Normal on a scalar"

    def __init__(self, decl, variable, where: str):
        super().__init__(decl, variable, where)
        self.count = self.d + self.d * (self.d + 1) // 2

    def describe_lines(self) -> list[str]:
        return ["  log-density: -(d log 2 pi + log det cov + (x - loc)' cov^-1 (x - loc)) / 2",
                f"  free parameters per state: {self.count} (d = {self.d} means and "
                f"{self.d * (self.d + 1) // 2} covariance entries)",
                "  M-step: closed-form (the weighted mean and covariance)"]

    def bind(self, x: np.ndarray, mask: np.ndarray, weighted: bool, data=None):
        return MultivariateNormalEmission(self, x, mask, weighted)

    def state_to_json(self, params: dict, k: int) -> dict:
        return {"loc": params["loc"][k].tolist(), "cov": params["cov"][k].tolist()}

    def state_from_json(self, entries: list[dict], role: str, values, source: str) -> dict:
        K, d = len(entries), self.d
        loc, cov = np.zeros((K, d)), np.zeros((K, d, d))
        for k, e in enumerate(entries):
            at = f"{source}: state {k} (value {values[k]:g}) {role}"
            loc[k] = np.asarray(e["loc"], dtype=float).reshape(d)
            c = np.asarray(e["cov"], dtype=float)
            if c.shape != (d, d) or not np.allclose(c, c.T) or \
                    np.linalg.eigvalsh(c).min() <= 0:
                raise FabdslError(f"{at} 'cov' must be a symmetric positive-definite "
                                  f"{d} x {d} matrix, got {c.tolist()}")
            cov[k] = c
        return {"loc": loc, "cov": cov}

    def sample(self, rng: np.random.Generator, values, rows: dict, context=None) -> np.ndarray:
        L = np.linalg.cholesky(rows["cov"])  # (n, d, d)
        z = rng.standard_normal(rows["loc"].shape)
        return rows["loc"] + np.einsum("nij,nj->ni", L, z)


def log_density_rows(x: np.ndarray, loc: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """(N, K) log N(x_n | loc_k, cov_k) for x (N, d), loc (K, d), cov (K, d, d)."""
    L = np.linalg.cholesky(cov)  # (K, d, d)
    diff = x[None, :, :] - loc[:, None, :]  # (K, N, d)
    z = np.linalg.solve(L, np.swapaxes(diff, 1, 2))  # (K, d, N): L z = diff
    logdet = 2 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(axis=1)  # (K,)
    d = x.shape[1]
    return (-0.5 * (d * LOG_2PI + logdet[:, None] + (z**2).sum(axis=1))).T


class MultivariateNormalEmission(VectorEmission):
    """The full-covariance Normal on its data column; the M-step from summed moments."""

    def __init__(self, compiled: CompiledMultivariateNormal, x, mask, weighted):
        super().__init__(compiled, x, mask, weighted)
        spread = self.x.std(axis=0) if len(self.x) else np.ones(compiled.d)
        self.floor = floor_of(spread)

    def row_log_density(self, params) -> np.ndarray:
        return log_density_rows(self.x, params["loc"], params["cov"])

    def rows(self, weights: np.ndarray) -> np.ndarray:
        return weights[self.observed]

    def partial(self, weights, values, name: str, *args):
        """``moments``: per state sum w, sum w (x - c) and sum w (x - c)(x - c)' about
        the centres c (K, d)."""
        if name != "moments":
            raise ValueError(f"multivariate-normal M-step: unknown sum {name!r}")
        (centres,) = args
        w = self.rows(weights)  # (N, K)
        diff = self.x[None, :, :] - centres[:, None, :]  # (K, N, d)
        return (w.sum(axis=0), np.einsum("nk,knd->kd", w, diff),
                np.einsum("nk,kni,knj->kij", w, diff, diff))

    def first_partial(self, K: int) -> tuple | None:
        return None  # its centres are the previous means, known only to `solve`

    def solve(self, reduce, values, previous, floor, penalise: bool = True,
              shrink: float = 0.0) -> dict:
        K, d = len(values), self.compiled.d
        centres = previous["loc"] if previous is not None else np.zeros((K, d))
        S0, S1, S2 = reduce("moments", centres)
        safe = np.maximum(S0, 1e-300)[:, None]
        mean = S1 / safe
        cov = S2 / safe[..., None] - np.einsum("ki,kj->kij", mean, mean)
        cov = _floored(0.5 * (cov + np.swapaxes(cov, 1, 2)), float(np.min(floor)) ** 2)
        loc = centres + mean
        if previous is not None:  # an empty state keeps what it had
            empty = S0 <= 1e-300
            loc[empty], cov[empty] = previous["loc"][empty], previous["cov"][empty]
        return {"loc": loc, "cov": cov}


def _floored(cov: np.ndarray, floor: float) -> np.ndarray:
    """Covariances with every eigenvalue at least `floor`: a state fitted to a few
    points, or to collinear ones, stays positive definite.

    The floor is also at least 1e-10 of each matrix's largest eigenvalue: on a constant
    column the data's spread is rounding noise (1e-17 for values near 1), so the floor
    from it (its 1e-3, squared: 1e-40) lies below the rounding of the rebuilt matrix,
    which Cholesky then found not positive definite."""
    vals, vecs = np.linalg.eigh(cov)
    relative = 1e-10 * np.max(vals, axis=-1, keepdims=True)
    return np.einsum("kij,kj,klj->kil", vecs, np.maximum(vals, np.maximum(relative, floor)),
                     vecs)
