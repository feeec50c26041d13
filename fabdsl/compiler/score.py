"""A user-declared transition, `fd.LogScore(score)`, bound to a data set.

p(s_t = j | s_{t-1} = i, z_t) = exp(g_tij) / sum_l exp(g_til), g_tij = score(v_i, v_j, z_t,
theta): the user writes the log-probability up to its normaliser over the next state, in
the states' values, the inputs of step t, the previous action and `fd.coef` coefficients
theta. The compiler lambdifies the score and its sympy gradient in theta; the M-step is
L-BFGS on the expected transition log-likelihood sum_tij c_tij (g_tij - logsumexp_l g_til),
whose gradient is sum_tij c_tij (dg_tij - sum_l p_til dg_til). The coefficients are global
(the state values carry the dependence on the states): one penalty group, with the number
of transitions. Every step has its own matrix when the score uses inputs or actions; the
engine receives them through `indexed`, as for the softmax transition.
"""

from __future__ import annotations

import numpy as np
import sympy as sp

from ..errors import ModelError
from ..language.dynamics import LogScore, s_next, s_prev
from ..language.families import Coefficient
from .dynamics import TINY, InputDrivenTransition
from .symbolic import broadcast, lambdify


class LogScoreTransition(InputDrivenTransition):
    """The hooks of a user-declared transition (see `fabdsl.compiler.dynamics`)."""

    distributable = False  # per-step statistics: parts of the data cannot be summed

    def __init__(self, spec: LogScore, model, data=None, where: str = "model"):
        self.spec = spec
        score = spec.score
        input_symbols = self.declare_covariates(model, where)
        self.coefs = sorted(score.atoms(Coefficient), key=str)
        allowed = {s_prev, s_next, *self.action_symbols, *input_symbols, *self.coefs}
        extra = score.free_symbols - allowed
        if extra:
            raise ModelError(
                f"{where}: transition LogScore({score}) uses {sorted(map(str, extra))}; a "
                f"score may use fd.s_prev and fd.s_next (the states' values), declared "
                f"inputs ({', '.join(map(str, input_symbols)) or 'none declared'}), the "
                f"action ({', '.join(map(str, self.action_symbols)) or 'none declared'}) "
                f"and fd.coef coefficients")
        if s_next not in score.free_symbols:
            raise ModelError(f"{where}: transition LogScore({score}) does not depend on "
                             f"fd.s_next: every next state would be equally likely")
        if not self.coefs:
            raise ModelError(f"{where}: transition LogScore({score}) has no fd.coef "
                             f"coefficient to fit; a fixed transition is not supported")
        self._cov = [*self.action_symbols, *input_symbols]
        args = [s_prev, s_next, *self._cov, *self.coefs]
        self._score = lambdify(args, score)
        self._grads = lambdify(args, [sp.diff(score, c) for c in self.coefs])
        self.P = len(self.coefs)
        self.cols = None
        if data is not None:
            self._bind(data)

    def _bind(self, data):
        """The covariate columns of every step, flattened (row i T + t: the step entered)."""
        self.cols = [c.reshape(-1) for c in self.data_columns(data)]

    def describe(self) -> str:
        return self.spec.describe()

    # ---- counts --------------------------------------------------------------------------
    def count_expr(self, K):
        return sp.Integer(0), sp.Integer(self.P)

    def n_free_per_state(self, K: int) -> int:
        return 0

    def global_groups(self, K: int) -> list[tuple[int, float]]:
        return [(self.P, self.departures)]

    # ---- probabilities ---------------------------------------------------------------------
    def init_params(self, K: int, values) -> dict:
        # the state values travel with the coefficients: `expected_loglik` and `restrict`
        # are not given them, and the score is written in them
        return {"coef": np.zeros(self.P), "values": np.asarray(values, dtype=float)}

    def _log_matrices(self, theta, values, cols, M) -> np.ndarray:
        """log p (M, K, K) at steps with covariate columns `cols` (each (M,))."""
        K = len(values)
        args = [values[None, :, None], values[None, None, :],
                *(c[:, None, None] for c in cols), *theta]
        with np.errstate(all="ignore"):
            g = broadcast(self._score(*args), (M, K, K)).astype(float)
        g = g - g.max(axis=-1, keepdims=True)
        return g - np.log(np.exp(g).sum(axis=-1, keepdims=True))

    def _all(self, params, values, rows=None):
        cols = self.cols if rows is None else [c[rows] for c in self.cols]
        M = len(self.valid) if rows is None else int(np.sum(rows))
        return self._log_matrices(params["coef"], values, cols, M)

    def indexed(self, params, values):
        self._last_values = np.asarray(values, dtype=float)
        return np.exp(self._all(params, values)), self.index

    def matrices(self, params, values, t0, t1):
        n, T = self.shape
        rows = np.zeros((n, T), dtype=bool)
        rows[:, t0:t1] = True
        K = len(values)
        return np.exp(self._all(params, values, rows.reshape(-1))).reshape(n, t1 - t0, K, K)

    # ---- the M-step ----------------------------------------------------------------------
    def mstep(self, stats, values, previous=None) -> dict:
        """L-BFGS on sum_tij c_tij log p_tij in theta, with the sympy gradient, from the
        path's previous coefficients (0 at a start)."""
        c = stats[self.valid]
        cols = [col[self.valid] for col in self.cols]
        M, K = len(c), len(values)
        total = float(c.sum())
        values = np.asarray(values, dtype=float)
        start = np.zeros(self.P)
        if previous is not None and np.shape(previous.get("coef")) == (self.P,):
            start = np.array(previous["coef"], dtype=float)
        if total <= 0:
            return {"coef": start, "values": values}
        n_i = c.sum(axis=2)  # (M, K) departures from each state at each step
        args_base = [values[None, :, None], values[None, None, :],
                     *(col[:, None, None] for col in cols)]

        def objective(theta):
            log_p = self._log_matrices(theta, values, cols, M)
            f = -float(np.sum(c * np.maximum(log_p, np.log(TINY)))) / total
            if not np.isfinite(f):
                return 1e300, np.zeros_like(theta)
            p = np.exp(log_p)
            with np.errstate(all="ignore"):
                grads = self._grads(*args_base, *theta)
            out = np.empty(self.P)
            for a, dg in enumerate(grads):
                dg = broadcast(dg, (M, K, K))
                expected = np.sum(p * dg, axis=2)  # (M, K): sum_l p_il dg_il
                out[a] = -(np.sum(c * dg) - np.sum(n_i * expected)) / total
            return f, np.nan_to_num(out)

        from scipy.optimize import minimize  # 0.3 s to import: only where it is used

        res = minimize(objective, start, jac=True, method="L-BFGS-B",
                       options={"maxiter": 1000, "ftol": 1e-15, "gtol": 1e-10})
        return {"coef": res.x, "values": values}

    def expected_loglik(self, stats, params) -> float:
        values = params.get("values")
        values = self._values_for(stats) if values is None else values
        log_A = self._all(params, values, self.valid)
        c = stats[self.valid]
        return float(np.sum(np.where(c > 0, c * np.maximum(log_A, np.log(TINY)), 0.0)))

    def _values_for(self, stats):
        if self._last_values is None or len(self._last_values) != stats.shape[1]:
            raise ModelError(f"{self.where}: the transition's state values are unknown")
        return self._last_values

    _last_values = None

    def restrict(self, params, keep) -> dict:
        out = {"coef": np.array(params["coef"], dtype=float)}
        if params.get("values") is not None:
            out["values"] = np.asarray(params["values"])[keep]
        return out

    # ---- simulation ------------------------------------------------------------------------
    def step_matrices(self, params, values, prev_action, inputs=None) -> np.ndarray:
        n = len(prev_action)
        cols = self.step_columns(prev_action, inputs)
        return np.exp(self._log_matrices(params["coef"], values, cols, n))

    # ---- JSON --------------------------------------------------------------------------------
    def to_json(self, params) -> dict:
        return {"family": "log-score", "score": str(self.spec.score),
                "coef": {str(c): float(v) for c, v in zip(self.coefs, params["coef"],
                                                          strict=True)}}

    def from_json(self, obj, K) -> dict:
        given = obj["coef"]
        names = [str(c) for c in self.coefs]
        if not isinstance(given, dict) or sorted(given) != sorted(names):
            raise ValueError(f"log-score transition 'coef' must map each coefficient "
                             f"({', '.join(names)}) to a number, got {given!r}")
        coef = np.array([float(given[n]) for n in names])
        if not np.all(np.isfinite(coef)):
            raise ValueError("log-score transition 'coef' must be finite")
        return {"coef": coef}
