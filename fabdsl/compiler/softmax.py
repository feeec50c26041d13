"""The multinomial-logit (softmax) transition of an IOHMM, bound to a data set.

p(s_t = j | s_{t-1} = i, z_t) = softmax_j(eta_t)_i, eta_tij = w_ij . z_t, with w_ii = 0:
staying is each from-state's reference category, so pruning states keeps the remaining
rows exact (a row restricted to the kept states is the softmax over the kept logits).
z_t = (1, features at step t). Every step has its own matrix, so the engine sees a stack
of M = n T matrices and the index of each step's own (`indexed`); its statistics are the
expected pair counts of each step, and the M-step is, per from-state, the weighted
multinomial logistic regression of the to-state on z_t: concave, solved by Newton's
method with its gradient sum_t (c_tij - n_ti p_tij) z_t and Hessian (`fit_row`).
"""

from __future__ import annotations

import numpy as np
import sympy as sp

from ..errors import ModelError
from ..language.dynamics import Softmax
from .dynamics import TINY, InputDrivenTransition
from .symbolic import broadcast, lambdify

BOUND = 50.0  # |w| at most: a separable from-state would otherwise run its logits to inf


class SoftmaxTransition(InputDrivenTransition):
    """The softmax transition's hooks for the engine (see `fabdsl.compiler.dynamics`)."""

    distributable = False  # per-step statistics: parts of the data cannot be summed

    def __init__(self, spec: Softmax, model, data=None, where: str = "model"):
        self.spec = spec
        input_symbols = self.declare_covariates(model, where)
        allowed = set(self.action_symbols) | set(input_symbols)
        for f in spec.features:
            extra = f.free_symbols - allowed
            if extra:
                raise ModelError(
                    f"{where}: transition Softmax feature {f} uses {sorted(map(str, extra))}; "
                    f"features may use declared inputs (model.input; "
                    f"{', '.join(map(str, input_symbols)) or 'none declared'}) and the "
                    f"action ({', '.join(map(str, self.action_symbols)) or 'none declared'})"
                )
        self._symbols = [*self.action_symbols, *input_symbols]
        self._fns = [lambdify(self._symbols, f) for f in spec.features]
        self.P = 1 + len(spec.features)
        self.Z = None
        if data is not None:
            self._bind(data)

    def _bind(self, data):
        """Z (n T, P) of every step (row i T + t: the step entered), the valid steps."""
        cols = self.data_columns(data)
        n, T = self.shape
        self.Z = self._features(cols, (n, T)).reshape(n * T, self.P)

    def _features(self, cols, shape) -> np.ndarray:
        with np.errstate(all="ignore"):
            feats = [np.ones(shape)] + [broadcast(fn(*cols), shape) for fn in self._fns]
        return np.stack(feats, axis=-1)

    def describe(self) -> str:
        return self.spec.describe()

    # ---- counts ------------------------------------------------------------------------
    def count_expr(self, K: sp.Symbol) -> tuple[sp.Expr, sp.Expr]:
        return self.P * (K - 1), sp.Integer(0)

    def n_free_per_state(self, K: int) -> int:
        return self.P * (K - 1)

    def global_groups(self, K: int) -> list:
        return []

    # ---- probabilities -------------------------------------------------------------------
    def init_params(self, K: int, values) -> dict:
        return {"coef": np.zeros((K, K, self.P))}

    @staticmethod
    def _log_matrices(coef: np.ndarray, Z: np.ndarray) -> np.ndarray:
        """log p (M, K, K) for features Z (M, P); the diagonal logits are 0 by `coef`."""
        eta = np.einsum("ijp,mp->mij", coef, Z)
        eta -= eta.max(axis=-1, keepdims=True)
        return eta - np.log(np.exp(eta).sum(axis=-1, keepdims=True))

    def indexed(self, params, values):
        return np.exp(self._log_matrices(params["coef"], self.Z)), self.index

    def matrices(self, params, values, t0, t1):
        n, T = self.shape
        Z = self.Z.reshape(n, T, self.P)[:, t0:t1].reshape(-1, self.P)
        K = params["coef"].shape[0]
        return np.exp(self._log_matrices(params["coef"], Z)).reshape(n, t1 - t0, K, K)

    # ---- the M-step ------------------------------------------------------------------------
    def mstep(self, stats, values, previous=None) -> dict:
        """Per from-state the weighted multinomial-logit MLE.

        Newton starts from the path's previous coefficients when they are for these K
        states, else from 0: the optimum of a concave objective does not depend on the
        start, only the number of steps to it."""
        K = stats.shape[1]
        c = stats[self.valid]  # (M', K, K) expected pair counts of the real transitions
        Z = self.Z[self.valid]
        warm = None if previous is None else previous.get("coef")
        if np.shape(warm) != (K, K, self.P):
            warm = None
        coef = np.zeros((K, K, self.P))
        for i in range(K):
            coef[i] = self.fit_row(c[:, i, :], Z, i, None if warm is None else warm[i])
        return {"coef": coef}

    def fit_row(self, counts: np.ndarray, Z: np.ndarray, i: int,
                start: np.ndarray | None = None) -> np.ndarray:
        """argmax_w sum_t sum_j counts_tj log softmax_j(w_j . z_t), w_i = 0: (K, P).

        Newton's method from w = 0 with a backtracking line search: the objective is
        concave, its gradient is sum_t (c_tj - n_t p_tj) z_t and its Hessian
        -sum_t n_t (diag p_t - p_t p_t') (x) z_t z_t' over the other states; every step
        raises the objective, and a tiny ridge keeps the solve defined where a from-state's
        data separate (the logits then grow until |w| = BOUND or the gain vanishes)."""
        K, P = counts.shape[1], self.P
        others = np.array([j for j in range(K) if j != i], dtype=int)
        out = np.zeros((K, P))
        total = float(counts.sum())
        if total <= 0 or not len(others):
            return out
        n_t = counts.sum(axis=1)
        c_o = counts[:, others]

        def value(w):
            eta = np.concatenate([np.zeros((len(Z), 1)), Z @ w.T], axis=1)  # state i first
            m = eta.max(axis=1, keepdims=True)
            log_norm = (m + np.log(np.exp(eta - m).sum(axis=1, keepdims=True)))[:, 0]
            f = float(np.sum(c_o * eta[:, 1:]) - np.sum(n_t * log_norm))
            return f, np.exp(eta[:, 1:] - log_norm[:, None])

        w = np.zeros((len(others), P)) if start is None else start[others].copy()
        f, p = value(w)
        L, M = len(others), len(Z)
        ZZ = (Z[:, :, None] * Z[:, None, :]).reshape(M, P * P)
        diag = np.arange(L)
        for _ in range(100):
            grad = (c_o - n_t[:, None] * p).T @ Z  # (K-1, P)
            cov = -n_t[:, None, None] * p[:, :, None] * p[:, None, :]
            cov[:, diag, diag] += n_t[:, None] * p
            # sum_t cov_t (x) z_t z_t' as one matrix product, (a, b, p, q) -> (a p, b q)
            H = (cov.reshape(M, L * L).T @ ZZ).reshape(L, L, P, P).transpose(0, 2, 1, 3)
            H = H.reshape(grad.size, grad.size)
            H += (1e-10 * np.trace(H) / grad.size + 1e-300) * np.eye(grad.size)
            step = np.linalg.solve(H, grad.ravel()).reshape(grad.shape)
            gain = float(grad.ravel() @ step.ravel())
            if not gain > 1e-13 * max(total, 1.0):
                break
            t = 1.0
            while t > 1e-10:
                trial = np.clip(w + t * step, -BOUND, BOUND)
                f_new, p_new = value(trial)
                if f_new >= f:
                    break
                t *= 0.5
            else:
                break
            moved = np.max(np.abs(trial - w))
            w, f, p = trial, f_new, p_new
            if moved < 1e-12:
                break
        out[others] = w
        return out

    def expected_loglik(self, stats, params) -> float:
        log_A = self._log_matrices(params["coef"], self.Z[self.valid])
        c = stats[self.valid]
        return float(np.sum(np.where(c > 0, c * np.maximum(log_A, np.log(TINY)), 0.0)))

    def restrict(self, params, keep) -> dict:
        return {"coef": params["coef"][keep][:, keep]}

    # ---- simulation --------------------------------------------------------------------------
    def step_matrices(self, params, values, prev_action, inputs=None) -> np.ndarray:
        """(n, K', K) for each row's previous action (n, width) and inputs at the step
        entered (`inputs`: key -> (n, width))."""
        n = len(prev_action)
        cols = self.step_columns(prev_action, inputs)
        Z = self._features(cols, (n,))
        return np.exp(self._log_matrices(params["coef"], Z))

    # ---- JSON ----------------------------------------------------------------------------------
    def to_json(self, params) -> dict:
        return {"family": "softmax", "features": ["1", *map(str, self.spec.features)],
                "coef": params["coef"].tolist()}

    def from_json(self, obj, K) -> dict:
        coef = np.asarray(obj["coef"], dtype=float)
        if coef.shape != (K, K, self.P) or not np.all(np.isfinite(coef)):
            raise ValueError(f"softmax transition 'coef' needs {K} x {K} x {self.P} finite "
                             f"numbers (from-state, to-state, feature: 1, "
                             f"{', '.join(map(str, self.spec.features))}), got shape "
                             f"{coef.shape}")
        if np.any(coef[np.arange(K), np.arange(K)] != 0):
            raise ValueError("softmax transition 'coef': the entries from a state to itself "
                             "must be 0 (staying is the reference category)")
        return {"coef": coef}
