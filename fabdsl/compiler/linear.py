"""Linear-Gaussian feature policies with an l0-selected feature subset per state (eq. 14).

x ~ N(b_k + beta_k . phi_S, sigma_k^2), where phi are the declared candidate features of
the current step and S_k the state's subset. For a subset the weighted MLE is weighted least
squares; the M-step maximises sum w q log N - (D_k / 2) log W_k over the subset as well,
with D_k = |S_k| + intercept + 1, which is the criterion itself at fixed q, so the FAB
iteration stays a minorise-maximise algorithm. The subset search is exhaustive up to
`max_exhaustive` candidates, otherwise a stepwise forward-backward search that toggles the
feature that raises the score most until none does.
"""

from __future__ import annotations

import itertools

import numpy as np
import sympy as sp

from ..engine.problem import Emission
from ..errors import FabdslError, ModelError
from ..language.structured import LinearGaussian
from .mixture import LocalSums
from .symbolic import broadcast, lambdify

S_SYMBOL = sp.Symbol("S_k", integer=True, nonnegative=True)
LOG_2PI = float(np.log(2 * np.pi))


class CompiledLinearGaussian:
    """A `LinearGaussian` declaration: feature functions, counts and JSON parameters."""

    kind = "linear-gaussian"

    def __init__(self, decl: LinearGaussian, variable, model, where: str):
        self.family = decl
        self.variable = variable
        self.role = variable.role
        self.where = where
        if variable.space.discrete or variable.space.dim is not None:
            raise ModelError(
                f"{where}: LinearGaussian needs a scalar real space fd.Real(), but the "
                f"{self.role} space is {variable.space.describe()}"
            )
        obs = model.variables["observation"]
        feats = model.variables.get("features")
        self.obs_symbols = tuple(obs.symbols) if self.role != "observation" else ()
        self.feature_symbols = tuple(feats.symbols) if feats is not None else ()
        allowed = set(self.obs_symbols) | set(self.feature_symbols)
        for f in decl.features:
            extra = f.free_symbols - allowed
            if extra:
                where_from = ("the observation and the declared feature columns"
                              if self.role != "observation" else "the declared feature columns")
                raise ModelError(
                    f"{where}: LinearGaussian feature {f} uses {sorted(map(str, extra))}; "
                    f"features may use {where_from} (model.features(fd.Real(dim)))"
                )
        args = [*self.obs_symbols, *self.feature_symbols]
        self._fns = [lambdify(args, f) for f in decl.features]
        self.names = [str(f) for f in decl.features]
        self.uses_columns = any(f.free_symbols & set(self.feature_symbols)
                                for f in decl.features)
        self.intercept = decl.intercept
        self.P = len(decl.features)
        self.count = S_SYMBOL + int(self.intercept) + 1
        if decl.select == "none":
            self.search = "none"
        elif decl.select == "auto":
            self.search = "exhaustive" if self.P <= decl.max_exhaustive else "greedy"
        else:
            self.search = decl.select

    @property
    def mstep_kind(self) -> str:
        return (f"weighted least squares per feature subset; subsets: {self.search}"
                + (" (all features)" if self.search == "none" else " l0 search"))

    def describe_count(self) -> str:
        parts = "S_k selected coefficients" + (", the intercept" if self.intercept else "")
        return f"{self.count} ({parts} and the scale)"

    def describe_lines(self) -> list[str]:
        return [f"  candidate features: {', '.join(self.names)}"
                + ("; intercept always included" if self.intercept else ""),
                f"  free parameters per state: {self.describe_count()}",
                f"  M-step: {self.mstep_kind}"]

    def check_fixed(self, values: np.ndarray) -> None:
        return None

    def features(self, observations: np.ndarray, columns: np.ndarray | None) -> np.ndarray:
        """(..., P) candidate features from observations (..., width) and columns (..., F)."""
        args = [observations[..., j] for j in range(len(self.obs_symbols))]
        if self.feature_symbols:
            args += [columns[..., j] for j in range(len(self.feature_symbols))]
        shape = observations.shape[:-1]
        return np.stack([broadcast(fn(*args), shape) for fn in self._fns], axis=-1)

    def bind(self, x: np.ndarray, mask: np.ndarray, weighted: bool, data) -> LinearEmission:
        obs = data.observations
        cols = data.features
        if self.feature_symbols and cols is None:
            raise FabdslError(f"{data.source}: the model's features need key 'features'")
        with np.errstate(all="ignore"):
            phi = self.features(obs, cols)
        return LinearEmission(self, x, mask, weighted, phi)

    # ---- parameters as JSON ------------------------------------------------------------
    def state_to_json(self, params: dict, k: int) -> dict:
        out = {}
        if self.intercept:
            out["intercept"] = float(params["intercept"][k, 0])
        out["scale"] = float(params["scale"][k, 0])
        out["coef"] = {name: float(params["coef"][k, i])
                       for i, name in enumerate(self.names) if params["selected"][k, i] > 0}
        return out

    def complexity(self, params: dict, k: int) -> dict:
        """What the search chose for state k: its features."""
        return {"features": [n for i, n in enumerate(self.names)
                             if params["selected"][k, i] > 0]}

    def state_from_json(self, entries: list[dict], role: str, values, source: str) -> dict:
        K = len(entries)
        coef = np.zeros((K, self.P))
        selected = np.zeros((K, self.P))
        intercept = np.zeros((K, 1))
        scale = np.ones((K, 1))
        for k, e in enumerate(entries):
            at = f"{source}: state {k} (value {values[k]:g}) {role}"
            if "scale" not in e or not float(e["scale"]) > 0:
                raise FabdslError(f"{at} needs a positive 'scale'")
            scale[k, 0] = float(e["scale"])
            if self.intercept:
                intercept[k, 0] = float(e.get("intercept", 0.0))
            given = e.get("coef", {})
            if not isinstance(given, dict):
                raise FabdslError(f"{at} 'coef' must map feature names to numbers")
            unknown = sorted(set(given) - set(self.names))
            if unknown:
                raise FabdslError(f"{at} 'coef' names unknown features {unknown}; the "
                                  f"candidates are {self.names}")
            for i, name in enumerate(self.names):
                if name in given:
                    coef[k, i] = float(given[name])
                    selected[k, i] = 1.0
        return {"coef": coef, "intercept": intercept, "scale": scale, "selected": selected}

    def sample(self, rng: np.random.Generator, values: np.ndarray, rows: dict,
               context=None) -> np.ndarray:
        """Draws given this step's observation (`context["observation"]`, (n, width))."""
        if self.uses_columns:
            raise FabdslError(
                f"{self.where}: simulate cannot draw the data's feature columns; simulate "
                f"with features of the observation only, or generate the data yourself"
            )
        phi = self.features(context["observation"], None)
        mean = np.sum(rows["coef"] * rows["selected"] * phi, axis=1)
        if self.intercept:
            mean = mean + rows["intercept"][:, 0]
        return rng.normal(mean, rows["scale"][:, 0])[:, None]


class LinearEmission(Emission):
    """The linear-Gaussian family on its data column and the step features.

    Its M-step is `solve` on the weighted least-squares sums of `partial` over the rows,
    so the same code fits data in one piece (`mstep`) and data in shards."""

    distributable = True

    def __init__(self, compiled: CompiledLinearGaussian, x, mask, weighted, phi):
        self.compiled = compiled
        self.role = compiled.role
        self.weighted = weighted
        self.observed = mask & ~np.isnan(x).any(axis=-1) & ~np.isnan(phi).any(axis=-1)
        self.y = x[self.observed][:, 0]
        self.phi = phi[self.observed]
        ones = np.ones((len(self.y), 1))
        self.Z = np.concatenate([ones, self.phi], axis=1) if compiled.intercept else self.phi
        self.offset = int(compiled.intercept)
        spread = float(np.std(self.y)) if self.y.size else 1.0
        self.floor = 1e-3 * (spread if spread > 0 else 1.0)
        self.subsets = _all_subsets(compiled.P) if compiled.search == "exhaustive" else None

    def n_free(self) -> int:
        return self.compiled.P + self.offset + 1

    def state_dims(self, params, K) -> np.ndarray:
        return params["selected"].sum(axis=1) + self.offset + 1.0

    def log_density(self, params, values) -> np.ndarray:
        beta = params["coef"] * params["selected"]
        mean = self.phi @ beta.T + (params["intercept"][:, 0] if self.offset else 0.0)
        sd = params["scale"][:, 0]
        n, T = self.observed.shape
        out = np.zeros((n, T, len(values)))
        out[self.observed] = (-0.5 * ((self.y[:, None] - mean) / sd) ** 2 - np.log(sd)
                              - 0.5 * LOG_2PI)
        return out

    def rows(self, weights: np.ndarray) -> np.ndarray:
        """(N, K) weights of the observed rows of an (n, T, K) array."""
        return weights[self.observed]

    def mstep(self, weights, values, previous, penalise: bool = True,
              shrink: float = 0.0) -> dict:
        return self.solve(LocalSums(self, weights, values), values, previous, self.floor,
                          penalise=penalise)

    def partial(self, weights, values, name: str, *args):
        """This part's weighted least-squares sums: ``statistics`` is (G, b, yy, W), per
        state the Gram matrix of [1, phi], its product with y, sum w y^2 and sum w."""
        if name != "statistics":
            raise ValueError(f"linear-Gaussian M-step: unknown sum {name!r}")
        w = self.rows(weights)  # (N, K)
        G = np.einsum("nk,ni,nj->kij", w, self.Z, self.Z)
        b = np.einsum("nk,ni->ki", w, self.Z * self.y[:, None])
        return G, b, w.T @ self.y**2, w.sum(axis=0)

    def first_partial(self, K: int) -> tuple | None:
        return ("statistics",)

    def solve(self, reduce, values, previous, floor, penalise: bool = True,
              shrink: float = 0.0) -> dict:
        """Per state the best feature subset (under FAB) and its weighted least squares,
        from the sums ``reduce("statistics")`` over all parts of the data."""
        stats = tuple(reduce("statistics"))
        floor = float(np.max(floor))
        W = stats[3]
        K = len(W)
        P = self.compiled.P
        if not penalise or self.compiled.search == "none":
            chosen = np.ones((K, P), dtype=bool)
        elif self.subsets is not None:
            chosen = self._best_exhaustive(stats, floor)
        else:
            start = (previous["selected"] > 0 if previous is not None
                     else np.zeros((K, P), dtype=bool))
            chosen = self._best_greedy(stats, start, floor)
        coef = np.zeros((K, P))
        intercept = np.zeros((K, 1))
        scale = np.ones((K, 1))
        for k in range(K):  # K solves of at most (P + 1) x (P + 1)
            beta, sd, _ = self._fit(stats, k, chosen[k], floor)
            cols = np.flatnonzero(chosen[k])
            coef[k, cols] = beta[self.offset:]
            if self.offset:
                intercept[k, 0] = beta[0]
            scale[k, 0] = sd
        if previous is not None:  # an empty state keeps what it had
            empty = W <= 1e-300
            for name, arr in (("coef", coef), ("intercept", intercept), ("scale", scale)):
                arr[empty] = previous[name][empty]
            chosen[empty] = previous["selected"][empty] > 0
        return {"coef": coef, "intercept": intercept, "scale": scale,
                "selected": chosen.astype(float)}

    def scale_floor(self, spread: np.ndarray) -> np.ndarray:
        return 1e-3 * np.where(spread > 0, spread, 1.0)

    def column_sums(self) -> tuple[int, np.ndarray]:
        return len(self.y), self.y[:, None].sum(axis=0)

    def column_spread(self, mean: np.ndarray) -> np.ndarray:
        return ((self.y[:, None] - mean) ** 2).sum(axis=0)

    # ---- subset search -------------------------------------------------------------------
    def _fit(self, stats, k: int, subset: np.ndarray, floor: float):
        """(coefficients on [intercept, subset], sd, score) for state k."""
        G, b, yy, W = stats
        idx = np.concatenate([[0] if self.offset else [],
                              self.offset + np.flatnonzero(subset)]).astype(int)
        D = len(idx) + 1.0
        if W[k] <= 1e-300:
            return np.zeros(len(idx)), 1.0, -np.inf
        Gs = G[k][np.ix_(idx, idx)]
        bs = b[k][idx]
        if len(idx):
            ridge = 1e-12 * (np.trace(Gs) / len(idx) + 1e-300)
            beta = np.linalg.solve(Gs + ridge * np.eye(len(idx)), bs)
            rss = max(yy[k] - beta @ bs, 0.0)
        else:
            beta, rss = np.zeros(0), yy[k]
        var = max(rss / W[k], floor**2)
        loglik = -0.5 * W[k] * (LOG_2PI + np.log(var)) - 0.5 * rss / var
        return beta, float(np.sqrt(var)), float(loglik - 0.5 * D * np.log(max(W[k], 1e-300)))

    def _best_exhaustive(self, stats, floor: float) -> np.ndarray:
        K = stats[0].shape[0]
        out = np.zeros((K, self.compiled.P), dtype=bool)
        for k in range(K):
            scores = [self._fit(stats, k, s, floor)[2] for s in self.subsets]
            out[k] = self.subsets[int(np.argmax(scores))]
        return out

    def _best_greedy(self, stats, start: np.ndarray, floor: float) -> np.ndarray:
        """Stepwise: toggle the single feature that raises the score most, until none does."""
        out = start.copy()
        for k in range(out.shape[0]):
            current = self._fit(stats, k, out[k], floor)[2]
            while True:
                trials = []
                for i in range(self.compiled.P):
                    s = out[k].copy()
                    s[i] = ~s[i]
                    trials.append((self._fit(stats, k, s, floor)[2], i))
                score, i = max(trials)
                if not score > current + 1e-12 * abs(current):
                    break
                out[k, i] = ~out[k, i]
                current = score
        return out


def _all_subsets(P: int) -> list[np.ndarray]:
    return [np.array(bits, dtype=bool) for bits in itertools.product([False, True], repeat=P)]
