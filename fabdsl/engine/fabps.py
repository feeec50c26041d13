"""The FABPS iteration (spec §4): E-step with FAB factors, shrinkage, M-step, exact wFIC.

The engine knows no family. It sees a problem with emission components (each a
log-density over (sequence, step, state), an M-step from weights, a free-parameter count
per state, and whether the reward weight is its exponent), a transition family, an
initial distribution and step rewards.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from ..errors import FabdslWarning
from ..reductions import column_sums, total_dot, weighted_column_sums
from . import fb_compiled
from .criterion import PenaltyTerm, fab_scales, penalty, shortfall, unsupported
from .forward_backward import forward_backward
from .init import initial_posterior
from .problem import Problem
from .weights import reward_to_go, transform

CRITERIA = ("wfic", "fic", "ml")
INITS = ("auto", "kmeans", "random")
KERNELS = ("auto", "compiled", "numpy", "fused")


@dataclass
class FitOptions:
    """Options of a fit; every random choice flows from `seed`."""

    criterion: str = "wfic"
    max_states: int | None = None
    restarts: int = 3
    seed: int = 0
    max_iter: int = 300
    tol: float = 1e-7
    # states with N_k < threshold * (number of steps) are removed, and states below the
    # support floor (criterion.support_floor); 0 turns all shrinkage off
    shrink_threshold: float = 1e-3
    moves: bool = True  # delete moves after each converged path
    # Merge moves as well: measured on paper_synthetic, helicopter and gaussian_hmm data
    # (benchmarks/search_moves.py) they never changed the outcome and cost 15-50 % more time.
    merge: bool = False
    screen_iter: int = 8  # iterations a move candidate gets before candidates are ranked
    finalists: int = 2  # candidates run to convergence per search round
    search_tol: float = 1e-5  # convergence of finalists; the kept state is then run to `tol`
    init: str = "auto"  # "auto", "kmeans" or "random"; see `init_method`
    jobs: int = 1  # processes for restarts and move candidates; results equal the serial ones
    # forward-backward: "compiled" (numba, the `fast` extra), "numpy", "fused" (the
    # log-density and M-step statistics inside the compiled pass, for a model with one
    # closed-form emission: `fused_engine`), or "auto" (compiled when numba is installed,
    # fused on long data where possible); all agree to rounding (tests/test_kernels.py)
    kernel: str = "auto"

    def __post_init__(self):
        if self.criterion not in CRITERIA:
            raise ValueError(f"criterion {self.criterion!r}: expected one of {CRITERIA}")
        if self.init not in INITS:
            raise ValueError(f"init {self.init!r}: expected one of {', '.join(INITS)}")
        if self.kernel not in KERNELS:
            raise ValueError(f"kernel {self.kernel!r}: expected one of {', '.join(KERNELS)}")
        if self.kernel in ("compiled", "fused") and not fb_compiled.available():
            raise ValueError(f"kernel {self.kernel!r} needs numba: pip install 'fabdsl[fast]'")
        for name in ("restarts", "max_iter", "screen_iter", "finalists", "jobs"):
            if not (isinstance(getattr(self, name), (int, np.integer))
                    and getattr(self, name) >= 1):
                raise ValueError(f"{name} must be an integer of at least 1, "
                                 f"got {getattr(self, name)!r}")
        for name in ("tol", "search_tol"):  # 0: always run max_iter iterations
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0 <= self.shrink_threshold < 1:
            raise ValueError(f"shrink_threshold must be in [0, 1), got {self.shrink_threshold!r}")
        if self.max_states is not None and not (
                isinstance(self.max_states, (int, np.integer)) and self.max_states >= 1):
            raise ValueError(f"max_states must be an integer of at least 1, "
                             f"got {self.max_states!r}")


@dataclass
class PathState:
    """A point of the search: surviving states, parameters, posterior and criterion."""

    states: np.ndarray  # indices into the model's state values
    params: dict
    q: np.ndarray
    logs: list | None = None  # per-emission log-densities at `params`
    wfic: float = -np.inf
    converged: bool = False
    n_iter: int = 0
    history: list = field(default_factory=list)

    @property
    def K(self) -> int:
        return len(self.states)


class Engine:
    """Runs FABPS on a bound problem."""

    def __init__(self, problem: Problem, options: FitOptions, progress=None):
        self.p = problem
        self.opt = options
        self.progress = progress
        self.penalised = options.criterion != "ml"
        self.mask = problem.mask
        self.n_steps = int(self.mask.sum())
        self._fixed_w = None
        self.nested = any(e.nested for e in problem.emissions)
        self.compiled_kernel = options.kernel in ("compiled", "fused") or (
            options.kernel == "auto" and fb_compiled.available())

    @property
    def reward_weighted(self) -> bool:
        """The policy terms carry reward weights (wfic, a policy and a reward); else w = 1."""
        p = self.p
        return self.opt.criterion == "wfic" and p.has_policy and p.has_reward

    @property
    def weights_refreshed(self) -> bool:
        """Weights follow the posterior (a state-dependent reward under wfic)."""
        return self.reward_weighted and self.p.reward_depends_on_state

    def describe_weights(self) -> str:
        """Where the weights come from, for the result file."""
        p = self.p
        if not self.reward_weighted:
            crit = self.opt.criterion
            return "none: all weights 1" + (f" (criterion {crit})" if crit != "wfic" else "")
        if p.reward_source == "recorded":
            if p.compiled.reward_kind == "expression":
                return ("recorded rewards (the data's 'rewards' take precedence over the "
                        "declared expression)")
            return "recorded rewards"
        if self.weights_refreshed:
            return "reward expression, expected under the posterior, refreshed each iteration"
        return "reward expression"

    # ---- weights and penalties ------------------------------------------------------------
    def weights(self, states: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Step weights (n, T): reward-based under wfic, all 1 under fic and ml."""
        if not self.reward_weighted:
            return self.unit_weights()
        if self._fixed_w is not None:
            return self._fixed_w
        opts = self.p.weight_options
        Q = self.reward_to_go(states, q)
        w = transform(Q, self.mask, opts.transform, opts.normalise, opts.tau,
                      self.p.data.source)
        if not self.p.reward_depends_on_state:
            self._fixed_w = w
        return w

    def reward_to_go(self, states: np.ndarray, q: np.ndarray) -> np.ndarray:
        """(n, T) discounted reward-to-go, the reward expected under q where it has s."""
        p = self.p
        return reward_to_go(p.step_rewards(p.values[states], q), self.mask, p.discount)

    def penalty_terms(self, K: int, w: np.ndarray, params: dict | None = None
                      ) -> list[PenaltyTerm]:
        """The per-state penalties; their D come from `params` where the complexity is
        chosen per state (None: each family's fixed count)."""
        dims = self.penalty_dims(K, params)
        if not dims:  # ml: nothing penalised
            return []
        coefs = [e.observed * (w if e.weighted else 1.0) for e in self.p.emissions]
        if len(dims) > len(coefs):  # the transition rows: steps that depart a state
            departs = (np.arange(self.mask.shape[1])[None, :] < (self.p.lengths - 1)[:, None])
            coefs.append(departs.astype(float))
        return [PenaltyTerm(label, D, coef) for (label, D), coef in zip(dims, coefs,
                                                                        strict=True)]

    def penalty_dims(self, K: int, params: dict | None = None) -> list[tuple[str, np.ndarray]]:
        """(label, D) of each penalty term: the emissions', then the transition's."""
        if not self.penalised:
            return []
        dims = [(e.role, np.full(K, float(e.n_free())) if params is None
                 else e.state_dims(params["emissions"][i], K))
                for i, e in enumerate(self.p.emissions)]
        D_trans = self.p.transition.n_free_per_state(K)
        if D_trans:
            dims.append(("transition", np.full(K, float(D_trans))))
        return dims

    def global_penalty(self, K: int) -> float:
        if not self.penalised:
            return 0.0
        groups = self.p.transition.global_groups(K) + self.p.initial.global_groups(K)
        return float(sum(0.5 * D * np.log(N) for D, N in groups if D > 0 and N > 0))

    # ---- pieces of one iteration ------------------------------------------------------------
    def emission_logs(self, states, params) -> list[np.ndarray]:
        """Each emission's exact log-density (n, T, K) at `params`."""
        values = self.p.values[states]
        return [e.log_density(pe, values) for e, pe in zip(self.p.emissions, params["emissions"],
                                                             strict=True)]

    def estep_logs(self, states, params) -> list[np.ndarray]:
        """Each emission's E-step term: inner FAB factors folded in (nested families)."""
        values = self.p.values[states]
        return [e.estep_log_density(pe, values, self.penalised) if e.nested
                else e.log_density(pe, values)
                for e, pe in zip(self.p.emissions, params["emissions"], strict=True)]

    def bound_logs(self, states, params, previous) -> list[np.ndarray]:
        """Each emission's criterion term at `params`, with the inner posterior of the
        E-step that `previous` ran (nested families); the log-density otherwise."""
        values = self.p.values[states]
        return [e.bound_log_density(pe, pp, values, self.penalised) if e.nested
                else e.log_density(pe, values)
                for e, pe, pp in zip(self.p.emissions, params["emissions"],
                                     previous["emissions"], strict=True)]

    def combine(self, logs, w, writable: bool = False) -> np.ndarray:
        """log p*(o, a | k) per step: the policy term carries the weight as exponent.

        A lone unweighted term is returned as it is unless `writable` (callers never write
        into it otherwise): on long data every (n, T, K) array not made is memory not held.
        """
        total, owned = None, False
        for e, lg in zip(self.p.emissions, logs, strict=True):
            term = lg * w[..., None] if e.weighted else lg
            if total is None:
                total, owned = term, e.weighted
            elif owned:
                total += term
            elif e.weighted:  # `term` is a new array: add into it
                term += total
                total, owned = term, True
            else:
                total, owned = total + term, True
        return total.copy() if writable and not owned else total

    def log_star_dot(self, q, logs, w) -> float:
        """sum q log p*, term by term: the combined (n, T, K) array is never made."""
        # per step first, then weighted: a third faster than einsum's three-operand loop
        return float(sum(np.einsum("ntk,ntk->nt", q, lg).ravel() @ w.ravel() if e.weighted
                         else total_dot(q, lg)
                         for e, lg in zip(self.p.emissions, logs, strict=True)))

    def tilted_log_star(self, logs, w, terms, scales) -> np.ndarray:
        """log p* plus the FAB factors of `terms` at `scales`: the E-step's emission term,
        written in one array."""
        if not terms:
            return self.combine(logs, w)
        log_e = self.combine(logs, w, writable=True)
        for term, scale in zip(terms, scales, strict=True):
            if np.any(term.D > 0):
                log_e -= term.coef[..., None] * scale
        return log_e

    def estep(self, states, params, logs, w, q_prev, penalise=True):
        """Posterior of the FAB-tilted chain; returns q, transition stats, entropy, log Z."""
        terms = self.penalty_terms(len(states), w, params) if penalise else []
        scales = fab_scales(terms, [t.occupancy(q_prev) for t in terms]) if terms else []
        q, stats, dot, first, log_z = self.estep_local(states, params, logs, w, terms, scales)
        expected = self.expected_from(dot, first, stats, params)
        return q, stats, float(log_z - expected), float(log_z)

    def estep_local(self, states, params, logs, w, terms, scales):
        """Forward-backward on this engine's data, the FAB factors given by `scales`.

        Returns q, the transition statistics, sum q log p*, sum_i q[i, 0] and sum log Z:
        sums that add up over the parts of sharded data."""
        values = self.p.values[states]
        K = len(states)
        log_e = self.tilted_log_star(logs, w, terms, scales)
        trans, tp = self.p.transition, params["transition"]
        stats = trans.new_stats(K)
        log_p0 = self.p.initial.log_probs(params["initial"])
        if self.compiled_kernel:
            A, index = trans.indexed(tp, values)
            q, log_z, counts = fb_compiled.forward_backward_indexed(
                log_e, log_p0, A, index, self.p.lengths)
            trans.accumulate_counts(stats, counts)
        else:
            q, log_z = forward_backward(
                log_e, log_p0, lambda t0, t1: trans.matrices(tp, values, t0, t1),
                self.p.lengths, lambda t0, t1, xi: trans.accumulate(stats, t0, t1, xi),
            )
        return q, stats, total_dot(q, log_e), self.first_steps(q), float(np.sum(log_z))

    def expected_from(self, dot: float, first: np.ndarray, trans_stats, params) -> float:
        """E_q[log p*] from its sums: the emissions' `dot`, the first steps' posterior and
        the transition statistics."""
        log_p0 = self.p.initial.log_probs(params["initial"])
        return float(dot + first @ log_p0
                     + self.p.transition.expected_loglik(trans_stats, params["transition"]))

    def mstep(self, states, q, w, trans_stats, previous) -> dict:
        values = self.p.values[states]
        emissions = [self.emission_mstep(i, q, w, values,
                                         previous["emissions"][i] if previous else None)
                     for i in range(len(self.p.emissions))]
        if trans_stats is None:
            transition = previous["transition"] if previous is not None else \
                self.p.transition.init_params(len(states), values)
        else:
            transition = self.p.transition.mstep(trans_stats, values)
        prev_init = previous["initial"] if previous is not None else \
            self.p.initial.init_params(len(states), states)
        initial = self.p.initial.mstep(self.first_steps(q), prev_init)
        return {"emissions": emissions, "transition": transition, "initial": initial}

    def emission_mstep(self, i: int, q, w, values, previous) -> dict:
        """Emission i's M-step: weights q, or w q for a policy."""
        e = self.p.emissions[i]
        shrink = self.opt.shrink_threshold if self.penalised else 0.0  # inner components
        weights = q * w[..., None] if e.weighted else q
        return e.mstep(weights, values, previous, self.penalised, shrink)

    def first_steps(self, q) -> np.ndarray:
        """sum_i q[i, 0, k], the initial distribution's statistic."""
        return q[:, 0].sum(axis=0)

    def occupancy(self, q) -> np.ndarray:
        """(K,) expected steps in each state."""
        return column_sums(q)

    def expected_log_star(self, q, logs, w, trans_stats, params) -> float:
        """E_q[log p*] at `params`, from the posterior and the transition statistics."""
        return self.expected_from(self.log_star_dot(q, logs, w), self.first_steps(q),
                                  trans_stats, params)

    def criterion(self, states, q, w, entropy, trans_stats, params, logs) -> float:
        """wFIC at (q, params); `logs` are the emissions' criterion terms (`bound_logs`)."""
        K = len(states)
        inner = sum(e.inner_penalty(pe) for e, pe in zip(self.p.emissions, params["emissions"],
                                                         strict=True)) if self.penalised else 0
        return (self.expected_log_star(q, logs, w, trans_stats, params) + entropy
                - self.penalty(K, w, params, q) - self.global_penalty(K) - inner)

    def penalty(self, K: int, w, params, q) -> float:
        """sum of (D_k / 2) log occupancy_k over the per-state terms."""
        return penalty(self.penalty_terms(K, w, params), q)

    # ---- shrinkage and restriction ----------------------------------------------------------
    def restrict(self, state: PathState, keep: np.ndarray, q=None, normalised: bool = False):
        """The state set `keep` (positions into state.states), parameters restricted.

        `q` (default state.q) is the posterior to restrict, or with `normalised` the
        posterior already restricted to `keep`."""
        p = self.p
        params = {
            "emissions": [e.restrict(pe, keep) for e, pe in zip(p.emissions,
                                                                state.params["emissions"],
                                                                strict=True)],
            "transition": p.transition.restrict(state.params["transition"], keep),
            "initial": p.initial.restrict(state.params["initial"], keep),
        }
        q = state.q if q is None else q
        if not normalised:
            q = self.restricted_posterior(q, keep)
        return PathState(state.states[keep], params, q, None, -np.inf, False, state.n_iter,
                         list(state.history))

    def restricted_posterior(self, q, keep: np.ndarray):
        """q over the states `keep`, renormalised per step."""
        # fancy indexing on the last axis leaves a transposed layout: keep q C-ordered, so
        # that sums over it run in one order wherever the state travels (see `jobs`)
        return renormalise(np.ascontiguousarray(q[..., keep]), self.mask)

    def _too_small(self, q, w=None, params=None) -> np.ndarray:
        """States to remove: N_k below shrink_threshold x the steps and, under a penalised
        criterion, every state with a block whose occupancy is below its support floor (as
        many steps as twice the free parameters: `criterion.unsupported`); a threshold of 0
        turns both off. One state always survives; if it is itself below the floor, a
        warning gives the figures."""
        occ = self.occupancy(q)
        small = occ < self.opt.shrink_threshold * self.n_steps
        short = np.zeros_like(small)
        if self.penalised and w is not None and self.opt.shrink_threshold > 0:
            K = len(occ)
            dims = self.penalty_dims(K, params)
            for i, e in enumerate(self.p.emissions):  # a mixture's block holds its components
                if params is not None and hasattr(e, "support_dims"):
                    dims[i] = (dims[i][0], e.support_dims(params["emissions"][i], K))
            block_occ = (q.term_occ if getattr(q, "term_occ", None) is not None  # sharded
                         else [weighted_column_sums(t.coef, q)
                               for t in self.penalty_terms(K, w, params)])
            short = unsupported([D for _, D in dims], block_occ)
            small |= short
        if small.all():
            keep = int(np.argmax(occ))
            small[keep] = False
            if short[keep] and not getattr(self, "_warned_support", False):
                self._warned_support = True
                warnings.warn(
                    f"data too small for the asymptotics of the criterion: "
                    f"{'; '.join(shortfall(dims, block_occ, keep))} ({self.n_steps} steps); the "
                    f"criterion of this lone state is not an asymptotic approximation",
                    FabdslWarning, stacklevel=2)
        return small

    # ---- the iteration ------------------------------------------------------------------------
    def iterate(self, state: PathState, max_iter: int, tag: str = "fab",
                tol: float | None = None) -> PathState:
        """FABPS iterations from `state` (its q is the previous posterior) until the relative
        change of the criterion is at most `tol` (default: the fit's tolerance)."""
        tol = self.opt.tol if tol is None else tol
        for _ in range(max_iter):
            w = self.weights(state.states, state.q)
            logs = state.logs or self.estep_logs(state.states, state.params)
            q, stats, H, _ = self.estep(state.states, state.params, logs, w, state.q,
                                        self.penalised)
            if self.penalised:
                small = self._too_small(q, w, state.params)
                if small.any():  # the survivors' share of this posterior is the new q-bar
                    state = self.restrict(state, np.flatnonzero(~small), q)
                    state.history.append({"event": "shrink", "n_states": state.K})
                    continue  # redo the E-step on the survivors
            params = self.mstep(state.states, q, w, stats, state.params)
            logs = self.estep_logs(state.states, params)  # also the next E-step's
            if self.nested:
                bound = self.bound_logs(state.states, params, state.params)
            else:
                bound = logs
            value = self.criterion(state.states, q, w, H, stats, params, bound)
            previous = state.wfic
            state = PathState(state.states, params, q, logs, value, False, state.n_iter + 1,
                              state.history)
            entry = {"iteration": state.n_iter, "wfic": value, "n_states": state.K,
                     "stage": tag}
            if self.weights_refreshed:
                entry["weights_from_iteration"] = state.n_iter - 1  # its posterior made w
            state.history.append(entry)
            if self.progress is not None:
                self.progress(state)
            if np.isfinite(previous) and abs(value - previous) <= tol * abs(value):
                state.converged = True
                break
        return state

    def init_method(self, restart: int) -> str:
        """How restart number `restart` starts.

        ``auto``: when a family is known (no free parameters, like ``N(o; s, 1)``), random
        Dirichlet posteriors: the first M-step gives every state the same policy, and the
        known family then sorts the steps by state value, which measured more reliable than
        clustering; restarts alternate with k-means so the starts differ in kind. Without a
        known family the values are mere labels and random starts are symmetric, so k-means.
        """
        if self.opt.init != "auto":
            return self.opt.init
        if any(e.n_free() == 0 for e in self.p.emissions):
            return ("random", "kmeans")[restart % 2]
        return "kmeans"

    def start(self, rng: np.random.Generator, restart: int = 0) -> PathState:
        """Initial posterior q(0) and the parameters of one M-step from it."""
        K = self.opt.max_states or len(self.p.values)
        states = np.arange(K)
        q0 = self.initial_q(states, rng, self.init_method(restart))
        w = self.weights(states, q0)
        params = self.mstep(states, q0, w, None, None)
        return PathState(states, params, q0)

    def initial_q(self, states, rng: np.random.Generator, method: str):
        return initial_posterior(self.p, states, rng, method)

    def unit_weights(self):
        return self.mask.astype(float)

    def log_likelihood(self, state: PathState) -> float:
        """Plain observed-data log-likelihood: unweighted, unpenalised."""
        logs = self.emission_logs(state.states, state.params)
        ones = self.unit_weights()
        *_, log_z = self.estep(state.states, state.params, logs, ones, state.q, penalise=False)
        return log_z

    # ---- the posterior in search moves ----------------------------------------------------
    def merged_posterior(self, q, k1: int, k2: int, keep: np.ndarray):
        """q with state k2's mass given to k1, restricted to `keep` and renormalised."""
        q = q.copy()
        q[..., k1] += q[..., k2]
        return renormalise(np.ascontiguousarray(q[..., keep]), self.mask)

    def pair_gaps(self, q, logs) -> np.ndarray:
        """(K, K) q-weighted mean |log f_k1 - log f_k2| over the steps either state uses
        (upper triangle; inf elsewhere)."""
        return gaps_from(*pair_sums(q, logs))


def pair_sums(q: np.ndarray, logs: list) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator of each state pair's gap: sums over steps, so that the
    parts of sharded data add up."""
    total = sum(logs)
    K = q.shape[-1]
    num, den = np.zeros((K, K)), np.zeros((K, K))
    for k1 in range(K):
        for k2 in range(k1 + 1, K):
            weight = q[..., k1] + q[..., k2]
            num[k1, k2] = np.sum(weight * np.abs(total[..., k1] - total[..., k2]))
            den[k1, k2] = weight.sum()
    return num, den


def gaps_from(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    K = len(num)
    gaps = np.full((K, K), np.inf)
    upper = np.triu(np.ones((K, K), dtype=bool), 1)
    gaps[upper] = num[upper] / np.maximum(den[upper], 1e-300)
    return gaps


def renormalise(q: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Rows of q summing to one over the states kept (uniform where nothing is left)."""
    total = q.sum(axis=-1, keepdims=True)
    K = q.shape[-1]
    out = np.where(total > 1e-300, q / np.where(total > 1e-300, total, 1.0), 1.0 / K)
    return out * mask[..., None]
