"""Numeric transition families and initial distributions, bound to a data set.

Each exposes what the engine needs and nothing family-specific leaks out:
``matrices`` (transition probabilities for a block of steps), ``accumulate`` (expected
counts from pairwise posteriors), ``mstep``, ``expected_loglik``, the free-parameter
counts (per from-state and global) and ``restrict`` (pruning states). For the compiled
forward-backward kernel they also give ``indexed``: a stack of the distinct transition
matrices and, per step, which one applies, with ``accumulate_counts`` taking the
expected pairwise counts summed per matrix.
"""

from __future__ import annotations

import numpy as np
import sympy as sp

from ..errors import ModelError
from ..language.dynamics import FixedInitial, Learned, NearestRank, Stationary, Tabular, Uniform
from .symbolic import broadcast, lambdify

TINY = 1e-300


PATTERN_CACHE_BYTES = 2**25  # rank-pattern indices kept for reuse across state sets


def _normalise_rows(counts: np.ndarray) -> np.ndarray:
    """Closed-form simplex MLE: argmax_p sum_j c_j log p_j is c / sum c (uniform if empty)."""
    total = counts.sum(axis=-1, keepdims=True)
    K = counts.shape[-1]
    with np.errstate(invalid="ignore", divide="ignore"):
        probs = np.where(total > 0, counts / np.where(total > 0, total, 1), 1.0 / K)
    return probs


def _checked_probs(probs, shape, what: str) -> np.ndarray:
    """Probability vectors along the last axis, or a ValueError saying what is wrong."""
    probs = np.asarray(probs, dtype=float)
    if probs.shape != shape:
        raise ValueError(f"{what} need shape {shape}, got {probs.shape}")
    if np.any(~np.isfinite(probs)) or np.any(probs < 0):
        raise ValueError(f"{what} must be finite and non-negative")
    if not np.allclose(probs.sum(axis=-1), 1.0, atol=1e-6):
        raise ValueError(f"{what} must sum to 1 along the last axis")
    return probs


def _xlogy_sum(counts: np.ndarray, probs: np.ndarray) -> float:
    return float(np.sum(np.where(counts > 0, counts * np.log(np.maximum(probs, TINY)), 0.0)))


def _rows(matrices: np.ndarray, states: np.ndarray) -> np.ndarray:
    """Row `states[i]` of each matrix i: (n, K', K) -> (n, K)."""
    return matrices[np.arange(len(states)), states]


def nearest_ranks(values: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Rank of each state value by distance to `target` (..., K'): (..., K', K).

    Ties go to the smaller value, whatever order the states are stored in.
    """
    K = len(values)
    order = np.argsort(values, kind="stable")
    dist = np.abs(values[order] - target[..., None])
    idx = np.argsort(dist, axis=-1, kind="stable")
    ranks_sorted = np.empty_like(idx)
    np.put_along_axis(ranks_sorted, idx, np.broadcast_to(np.arange(K), idx.shape), axis=-1)
    ranks = np.empty_like(ranks_sorted)
    ranks[..., order] = ranks_sorted
    return ranks.astype(np.int8 if K < 127 else np.int32)


def _canonical(ranks: np.ndarray, index: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct rank matrices in sorted order, and the index remapped to them.

    One state set then has one stack and one index, whether found from the data or from
    a superset's, so sums over the patterns run in one order (what ``--jobs`` relies on).
    Column 0 (no transition into a first step) points at pattern 0.
    """
    M, K = ranks.shape[0], ranks.shape[-1]
    rows = np.ascontiguousarray(ranks.reshape(M, K * K))
    distinct, inverse = np.unique(rows, axis=0, return_inverse=True)
    out = inverse.reshape(-1)[index]
    out[:, 0] = 0
    return distinct.reshape(-1, K, K).astype(np.int64), out


class SteppedTransition:
    """A transition that can take one simulated step: the next state's distribution from
    `step_matrices` (n, K', K), with each row's state, previous action and (for a
    transition on inputs) the step's input values."""

    def step_probs(self, params, values, prev_state, prev_action, inputs=None) -> np.ndarray:
        """(n, K): distribution of the next state given each row's state index, action and
        inputs (a dict of (n, width) arrays; unused by a transition without inputs)."""
        return _rows(self.step_matrices(params, values, prev_action, inputs), prev_state)


class InputDrivenTransition(SteppedTransition):
    """What transitions whose matrix changes with each step's inputs and previous action
    share (`SoftmaxTransition`, `LogScoreTransition`): expected counts kept per step,
    (n T, K, K), which their M-steps weigh by each step's covariates, and the covariate
    columns of a simulated step. ``shape`` is the data's (n, T); ``action_symbols``,
    ``inputs`` (declared input variables) and ``where`` are set by `declare_covariates`,
    which a subclass calls when it is made."""

    shape: tuple[int, int]

    def declare_covariates(self, model, where: str) -> list[sp.Symbol]:
        """Set `where`, `action_symbols` (the action's, () without one) and `inputs` (the
        declared input variables) from `model`; returns the inputs' symbols, which follow
        the action's in `data_columns` and `step_columns`."""
        self.where = where
        act = model.variables.get("action")
        self.action_symbols = tuple(act.symbols) if act is not None else ()
        self.inputs = list(getattr(model, "inputs", []))
        return [sym for var in self.inputs for sym in var.symbols]

    def data_columns(self, data) -> list[np.ndarray]:
        """The covariates of every step of `data`, one (n, T) column per symbol: the
        previous action's (0 at a sequence's first step), then each input's at the step
        entered. Also sets the step bookkeeping (`shape`, `valid`, `index`,
        `departures`)."""
        n, T = data.lengths.shape[0], data.max_length
        prev = np.zeros((n, T, len(self.action_symbols)))
        if self.action_symbols:
            prev[:, 1:] = data.actions[:, :-1]
        cols = [prev[..., j] for j in range(prev.shape[-1])]
        for var in self.inputs:
            if var.key not in data.inputs:
                raise ModelError(f"{self.where}: the transition needs the input {var.key!r}")
            cols += [data.inputs[var.key][..., j] for j in range(var.space.width)]
        t = np.arange(T)
        self.valid = ((t[None, :] >= 1) & (t[None, :] < data.lengths[:, None])).reshape(-1)
        self.index = np.arange(n * T, dtype=np.int64).reshape(n, T)
        self.shape = (n, T)
        self.departures = float(self.valid.sum())
        return cols

    def step_columns(self, prev_action, inputs=None) -> list[np.ndarray]:
        """The covariates of n simulated rows, one (n,) column per symbol: the previous
        action's, then each input's at the step entered (`inputs`: key -> (n, width))."""
        n = len(prev_action)
        cols = [prev_action[:, j] for j in range(len(self.action_symbols))]
        for var in self.inputs:
            if inputs is None or var.key not in inputs:
                raise ModelError(f"{self.where}: the transition needs the input {var.key!r}")
            got = np.asarray(inputs[var.key], dtype=float).reshape(n, -1)
            cols += [got[:, j] for j in range(var.space.width)]
        return cols

    def new_stats(self, K: int) -> np.ndarray:
        n, T = self.shape
        return np.zeros((n * T, K, K))

    def accumulate_counts(self, stats, counts) -> None:
        stats += counts

    def accumulate(self, stats, t0, t1, xi) -> None:
        n, T = self.shape
        stats.reshape(n, T, *stats.shape[1:])[:, t0:t1] += xi


class TabularTransition(SteppedTransition):
    """One row per from-state (and per discrete previous action with ``by_action``)."""

    def __init__(self, spec: Tabular, prev_actions: np.ndarray | None, n_actions: int | None,
                 departures: float):
        self.spec = spec
        self.by_action = spec.by_action
        self.prev_actions = prev_actions  # (n, T) int, action at t-1 for step t (col 0 unused)
        self.n_actions = n_actions if spec.by_action else 1
        self.departures = departures

    def describe(self) -> str:
        return self.spec.describe()

    def count_expr(self, K: sp.Symbol) -> tuple[sp.Expr, sp.Expr]:
        """(per from-state, global) free-parameter counts."""
        return self.n_actions * (K - 1), sp.Integer(0)

    def n_free_per_state(self, K: int) -> int:
        return self.n_actions * (K - 1)

    def global_groups(self, K: int) -> list[tuple[int, float]]:
        return []

    def init_params(self, K: int, values: np.ndarray) -> dict:
        probs = np.full((self.n_actions, K, K), 1.0 / K)
        return {"probs": probs}

    def matrices(self, params, values, t0: int, t1: int) -> np.ndarray:
        """p(s_t = j | s_{t-1} = i) for t in [t0, t1): (n or 1, t1 - t0 or 1, K, K)."""
        probs = params["probs"]
        if not self.by_action:
            return probs[0][None, None]
        return probs[self.prev_actions[:, t0:t1]]

    def new_stats(self, K: int) -> np.ndarray:
        return np.zeros((self.n_actions, K, K))

    def indexed(self, params, values) -> tuple[np.ndarray, np.ndarray | None]:
        """(M, K, K) matrices, one per previous action, and the (n, T) previous actions."""
        return params["probs"], (self.prev_actions if self.by_action else None)

    def accumulate_counts(self, stats, counts) -> None:
        stats += counts

    def accumulate(self, stats, t0, t1, xi) -> None:
        """Add expected transition counts; xi is (n, t1 - t0, K, K)."""
        if not self.by_action:
            stats[0] += xi.sum(axis=(0, 1))
            return
        onehot = self.prev_actions[:, t0:t1, None] == np.arange(self.n_actions)
        stats += np.einsum("nla,nlij->aij", onehot, xi)

    def mstep(self, stats, values, previous=None) -> dict:
        return {"probs": _normalise_rows(stats)}

    def expected_loglik(self, stats, params) -> float:
        return _xlogy_sum(stats, params["probs"])

    def step_matrices(self, params, values, prev_action, inputs=None) -> np.ndarray:
        """(n, K', K): p(k | k', a) for each row's previous action (n, width)."""
        table = params["probs"]
        a = prev_action[:, 0].astype(np.int64) if self.by_action else np.zeros(len(prev_action),
                                                                                 int)
        return table[a]

    def restrict(self, params, keep) -> dict:
        probs = params["probs"][:, keep][:, :, keep]
        return {"probs": _normalise_rows(probs)}

    def to_json(self, params) -> dict:
        probs = params["probs"]
        return {"family": "tabular", "by_action": self.by_action,
                "probs": (probs if self.by_action else probs[0]).tolist()}

    def from_json(self, obj, K) -> dict:
        shape = (self.n_actions, K, K) if self.by_action else (K, K)
        probs = _checked_probs(obj["probs"], shape, "tabular transition probs")
        return {"probs": probs if self.by_action else probs[None]}


class NearestRankTransition(SteppedTransition):
    """p(s | s', a') = lambda_j, s the j-th nearest state value to target(v_{s'}, a')."""

    def __init__(self, spec: NearestRank, state: sp.Symbol, action_symbols, prev_actions,
                 lengths: np.ndarray, where: str):
        self.spec = spec
        target = sp.sympify(spec.target)
        allowed = {state, *action_symbols}
        extra = target.free_symbols - allowed
        if extra:
            raise ModelError(
                f"{where}: NearestRank(target={target}) may use only the state value {state} "
                f"and the action {', '.join(map(str, action_symbols))}; it uses "
                f"{sorted(map(str, extra))}"
            )
        self._target = lambdify([state, *action_symbols], target)
        self.prev_actions = prev_actions  # (n, T, width): action at t-1 stored at column t
        self.departures = float(np.sum(np.maximum(lengths - 1, 0)))
        self._patterns_seen: dict = {}  # state values -> (ranks, index), oldest first
        self._patterns = None

    def describe(self) -> str:
        return self.spec.describe()

    def count_expr(self, K):
        return sp.Integer(0), K - 1

    def n_free_per_state(self, K: int) -> int:
        return 0

    def global_groups(self, K: int) -> list[tuple[int, float]]:
        return [(K - 1, self.departures)]

    def init_params(self, K, values) -> dict:
        return {"probs": np.full(K, 1.0 / K)}

    def patterns(self, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The distinct rank matrices (M, K', K) and, per step, which one applies (n, T).

        rank[k', k] says how near state k is to the target from k' (0 = nearest). Ranks
        depend only on the state values and the actions, so they are found once per state
        set; there are at most about K^3 distinct ones (the target crosses a midpoint of
        two values), whatever the number of steps. Found block by block, so no
        (n, T, K, K) array is held.
        """
        key = tuple(values.tolist())
        found = self._patterns_seen.get(key)
        if found is None:
            found = self._from_superset(values) or self._find_patterns(values)
            # on small data keep several state sets: the move candidates of a search round
            # come back to theirs; on long data the (n, T) index is kept for one set only
            room = PATTERN_CACHE_BYTES // max(1, found[1].nbytes)
            while self._patterns_seen and len(self._patterns_seen) >= max(1, room):
                self._patterns_seen.pop(next(iter(self._patterns_seen)))
            self._patterns_seen[key] = found
        self._patterns = found
        return found

    def _find_patterns(self, values):
        n, T = self.prev_actions.shape[:2]
        K = len(values)
        index = np.zeros((n, T), dtype=np.int64)
        seen: dict[bytes, int] = {}
        stack = []

        def number(ranks: np.ndarray) -> np.ndarray:
            """The global number of each (K', K) rank matrix of `ranks` (m, K', K)."""
            rows = np.ascontiguousarray(ranks.astype(np.uint8).reshape(-1, K * K))
            codes, first, inverse = np.unique(rows.view(np.dtype((np.void, K * K))),
                                              return_index=True, return_inverse=True)
            local = np.empty(len(codes), dtype=np.int64)
            for u, (code, at) in enumerate(zip(codes, first, strict=True)):
                b = code.tobytes()
                if b not in seen:
                    seen[b] = len(stack)
                    stack.append(rows[at].reshape(K, K))
                local[u] = seen[b]
            return local[inverse.reshape(-1)]

        step = max(1, 2**22 // max(1, n * K * K))
        for t0 in range(1, T, step):
            t1 = min(T, t0 + step)
            target = self._targets(values, self.prev_actions[:, t0:t1]).reshape(-1, K)
            index[:, t0:t1] = self._block_patterns(values, target, number).reshape(n, -1)
        ranks = np.array(stack, dtype=np.int64) if stack else np.zeros((1, K, K), np.int64)
        return _canonical(ranks, index)

    @staticmethod
    def _block_patterns(values, target, number) -> np.ndarray:
        """`number` of each step's rank matrix, the steps' targets (N, K') given.

        A target's ranks change only where it crosses the midpoint of two state values, so
        each step's row k' is its interval among the sorted midpoints, and one step of each
        distinct tuple of intervals stands for all of them: `nearest_ranks` runs on those
        steps only. A target within rounding of a midpoint (a tie, which `nearest_ranks`
        breaks towards the smaller value) or not finite is ranked directly, so every step
        gets exactly its `nearest_ranks`.
        """
        K = len(values)
        ordered = np.sort(values)
        mids = np.unique(((ordered[:, None] + ordered[None, :]) / 2)[np.triu_indices(K, 1)])
        if len(mids) >= 255:  # the intervals would not fit a byte: rank every step
            return number(nearest_ranks(values, target))
        pos = np.searchsorted(mids, target, side="left")
        near = ~np.isfinite(target)
        if len(mids):  # (one state: one interval, no midpoint)
            tol = 1e-12 * (np.max(np.abs(values)) + np.abs(target))
            below = mids[np.maximum(pos - 1, 0)]
            above = mids[np.minimum(pos, len(mids) - 1)]
            near |= (np.abs(target - below) <= tol) | (np.abs(target - above) <= tol)
        direct = near.any(axis=1)
        out = np.empty(len(target), dtype=np.int64)
        if direct.any():
            out[direct] = number(nearest_ranks(values, target[direct]))
        plain = np.flatnonzero(~direct)
        if len(plain):
            codes = np.ascontiguousarray(pos[plain].astype(np.uint8))
            _, first, inverse = np.unique(codes.view(np.dtype((np.void, K))),
                                          return_index=True, return_inverse=True)
            found = number(nearest_ranks(values, target[plain[first]]))
            out[plain] = found[inverse.reshape(-1)]
        return out

    def _from_superset(self, values) -> tuple[np.ndarray, np.ndarray] | None:
        """The patterns of `values` from those of a kept superset, without the data.

        The states of a subset are ordered by distance as they were in the superset (the
        order is total: ties go to the smaller value), so a sub-rank is the number of kept
        states ranked before: exact, no distance recomputed. Every state set of a search
        after the first (shrinkage, deletions, merges) is a subset of one before it.
        """
        wanted = set(values.tolist())
        for key, (ranks, index) in reversed(self._patterns_seen.items()):
            if not wanted <= set(key):
                continue
            pos = {v: i for i, v in enumerate(key)}
            keep = np.array([pos[v] for v in values.tolist()])
            sub = ranks[:, keep][:, :, keep]  # (M, K, K): superset ranks of the kept states
            sub_ranks = np.argsort(np.argsort(sub, axis=-1, kind="stable"), axis=-1,
                                   kind="stable")
            return _canonical(sub_ranks, index)
        return None

    def indexed(self, params, values) -> tuple[np.ndarray, np.ndarray]:
        ranks, index = self.patterns(values)
        return params["probs"][ranks], index

    def accumulate_counts(self, stats, counts) -> None:
        ranks, _ = self._patterns
        stats += np.bincount(ranks.ravel(), weights=counts.ravel(), minlength=len(stats))

    def _targets(self, values, actions):
        """The target from each state for actions of shape (..., width): (..., K')."""
        acts = [actions[..., j, None] for j in range(actions.shape[-1])]
        shape = actions.shape[:-1] + (len(values),)
        return broadcast(self._target(values, *acts), shape)

    def _ranks_from(self, values, actions):
        """Ranks for actions of shape (..., width): (..., K', K)."""
        return nearest_ranks(values, self._targets(values, actions))

    def step_matrices(self, params, values, prev_action, inputs=None) -> np.ndarray:
        """(n, K', K): p(k | k', a) for each row's previous action (n, width)."""
        return params["probs"][self._ranks_from(values, prev_action)]

    def matrices(self, params, values, t0, t1):
        ranks, index = self.patterns(values)
        return params["probs"][ranks[index[:, t0:t1]]]

    def new_stats(self, K):
        return np.zeros(K)

    def accumulate(self, stats, t0, t1, xi):
        """Expected counts per rank; the ranks are those of the last `matrices` call."""
        ranks, index = self._patterns
        stats += np.bincount(ranks[index[:, t0:t1]].ravel(), weights=xi.ravel(),
                             minlength=len(stats))

    def mstep(self, stats, values, previous=None):
        return {"probs": _normalise_rows(stats)}

    def expected_loglik(self, stats, params):
        return _xlogy_sum(stats, params["probs"])

    def restrict(self, params, keep):
        probs = params["probs"][: len(keep)]
        return {"probs": _normalise_rows(probs)}

    def to_json(self, params):
        return {"family": "nearest-rank", "target": str(self.spec.target),
                "probs": params["probs"].tolist()}

    def from_json(self, obj, K):
        return {"probs": _checked_probs(obj["probs"], (K,), "nearest-rank transition probs")}


class InitialDistribution:
    """p0 over the surviving states: uniform, fixed (renormalised) or learned."""

    def __init__(self, spec, n_max: int, n_sequences: int, where: str):
        self.spec = spec
        self.learned = isinstance(spec, Learned)
        self.n_sequences = n_sequences
        if isinstance(spec, FixedInitial):
            probs = np.asarray(spec.probs, dtype=float)
            if probs.shape != (n_max,) or np.any(probs < 0) or not probs.sum() > 0:
                raise ModelError(
                    f"{where}: FixedInitial needs {n_max} non-negative probabilities, one per "
                    f"state, got {spec.probs}"
                )
            self.fixed = probs / probs.sum()
        elif not isinstance(spec, (Uniform, Learned, Stationary)):
            raise ModelError(f"{where}: unknown initial distribution {spec!r}")
        self.stationary = isinstance(spec, Stationary)

    def describe(self) -> str:
        return self.spec.describe()

    def count_expr(self, K):
        return K - 1 if self.learned else sp.Integer(0)

    def global_groups(self, K):
        return [(K - 1, float(self.n_sequences))] if self.learned else []

    def init_params(self, K, states):
        if isinstance(self.spec, FixedInitial):
            return {"probs": _normalise_rows(self.fixed[states])}
        return {"probs": np.full(K, 1.0 / K)}

    def mstep(self, first: np.ndarray, params):
        """From the posterior of the first steps summed over sequences, (K,)."""
        if not self.learned:
            return params
        return {"probs": _normalise_rows(first)}

    def log_probs(self, params):
        return np.log(np.maximum(params["probs"], TINY))

    def restrict(self, params, keep):
        return {"probs": _normalise_rows(params["probs"][keep])}

    def to_json(self, params):
        return {"family": self.describe(), "probs": params["probs"].tolist()}

    def from_json(self, obj, K, states):
        """Learned: the file's probabilities; uniform or fixed: the declaration's, always."""
        if not self.learned:
            return self.init_params(K, states)
        return {"probs": _checked_probs(obj["probs"], (K,), "initial probs")}


def stationary_vector(A: np.ndarray) -> np.ndarray:
    """pi with pi A = pi and sum pi = 1 for a row-stochastic (K, K) matrix A: the least
    squares solution of the stacked system [A' - I; 1'] pi = [0; 1] (exact for an
    irreducible chain; for a reducible one, a solution), clipped at 0 and normalised."""
    K = A.shape[0]
    system = np.vstack([A.T - np.eye(K), np.ones((1, K))])
    rhs = np.concatenate([np.zeros(K), [1.0]])
    pi = np.linalg.lstsq(system, rhs, rcond=None)[0]
    pi = np.maximum(pi, 0.0)
    return pi / pi.sum() if pi.sum() > 0 else np.full(K, 1.0 / K)


class StationaryCoupling:
    """The M-step hook of `fd.Stationary()`: p0 = stationary vector of the transition.

    p0 then depends on the transition's parameters, so the two maximise one objective,
    sum_k first_k log p0_k + E[log transitions]; it has no closed form. The transition's
    own M-step (which ignores the first steps) gives a direction: the rows move from the
    previous ones towards it by the largest of 1, 1/2, 1/4, ... that does not lower the
    joint objective (a generalised EM step, so the criterion still never decreases);
    if none does, the previous parameters stay."""

    def __init__(self, transition):
        self.transition = transition

    def matrix(self, params) -> np.ndarray:
        return np.asarray(params["probs"], dtype=float)[0]

    def initial(self, params) -> dict:
        return {"probs": stationary_vector(self.matrix(params))}

    def __call__(self, stats, first, previous, candidate) -> tuple[dict, dict]:
        """(transition, initial) parameters; previous is None or {"transition", "initial"}."""
        if previous is None:
            return candidate, self.initial(candidate)

        def objective(tp, p0):
            return (float(first @ np.log(np.maximum(p0["probs"], TINY)))
                    + self.transition.expected_loglik(stats, tp))

        before = objective(previous["transition"], previous["initial"])
        old, new = previous["transition"]["probs"], candidate["probs"]
        step = 1.0
        while step > 2.0**-30:
            tp = {"probs": (1 - step) * old + step * new}
            p0 = self.initial(tp)
            if objective(tp, p0) >= before:
                return tp, p0
            step /= 2
        return previous["transition"], previous["initial"]
