"""The FABPS iteration (spec §4): E-step with FAB factors, shrinkage, M-step, exact wFIC.

The engine knows no family and holds no per-step array. It sees a problem (emission
components, each with a free-parameter count per state, an M-step on sums and whether the
reward weight is its exponent; a transition family; an initial distribution; step
rewards) and a `fabdsl.engine.backend.Backend` that holds the data, wherever they are,
and answers with sums: each E-step an `EStep`, each M-step its emissions' sums through a
reducer, the criterion its E_q[log p*]. One engine serves data in memory, the fused
kernel and data in shards on a cluster alike.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np

from ..errors import FabdslWarning
from . import init
from .allocator import keep_freed_memory
from .backend import EStep, Posterior, Weights, local_backend
from .criterion import PenaltyTerm, fab_scales, penalty_from, shortfall, unsupported
from .options import CRITERIA, INITS, KERNELS, FitOptions
from .parts import pair_sums, renormalise
from .problem import Problem

__all__ = ["CRITERIA", "INITS", "KERNELS", "Engine", "EStep", "FitOptions", "PathState",
           "gaps_from", "pair_sums", "renormalise"]


@dataclass
class PathState:
    """A point of the search: surviving states, parameters, posterior and criterion."""

    states: np.ndarray  # indices into the model's state values
    params: dict
    q: Posterior
    logs: object = None  # the E-step's log-densities at `params` (a `backend.Logs`)
    wfic: float = -np.inf
    converged: bool = False
    n_iter: int = 0
    history: list = field(default_factory=list)

    @property
    def K(self) -> int:
        return len(self.states)


class Engine:
    """Runs FABPS on a problem whose data `backend` holds (default: `problem`'s own data,
    in this process)."""

    def __init__(self, problem: Problem, options: FitOptions, progress=None, backend=None):
        keep_freed_memory()  # numpy's temporaries reuse memory (engine/allocator.py)
        self.p = problem
        self.opt = options
        self.progress = progress
        self.penalised = options.criterion != "ml"
        self.data = backend if backend is not None else local_backend(problem, options)
        self.n_steps = self.data.n_steps
        self.nested = any(e.nested for e in problem.emissions)
        self._fixed_w = None
        self._warned_support = False  # the small-data warning is given once per fit

    @property
    def kernel(self) -> str:
        """The forward-backward kernel the backend's parts run."""
        return self.data.kernel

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
            if p.reward_kind == "expression":
                return ("recorded rewards (the data's 'rewards' take precedence over the "
                        "declared expression)")
            return "recorded rewards"
        if self.weights_refreshed:
            return "reward expression, expected under the posterior, refreshed each iteration"
        return "reward expression"

    # ---- weights and penalties -----------------------------------------------------------
    def weights(self, states: np.ndarray, q: Posterior) -> Weights:
        """Step weights (n, T): reward-based under wfic, all 1 under fic and ml."""
        if not self.reward_weighted:
            return self.data.unit_weights()
        if self._fixed_w is not None:
            return self._fixed_w
        w = self.data.weights(states, q, self.occupancy_dims(len(states)))
        if not self.p.reward_depends_on_state:
            self._fixed_w = w
        return w

    def unit_weights(self) -> Weights:
        return self.data.unit_weights()

    def penalty_dims(self, K: int, params: dict | None = None) -> list[tuple[str, np.ndarray]]:
        """(label, D) of each penalty term: the emissions', then the transition's. Their D
        come from `params` where the complexity is chosen per state (None: each family's
        fixed count)."""
        if not self.penalised:
            return []
        dims = [(e.role, np.full(K, float(e.n_free())) if params is None
                 else e.state_dims(params["emissions"][i], K))
                for i, e in enumerate(self.p.emissions)]
        D_trans = self.p.transition.n_free_per_state(K)
        if D_trans:
            dims.append(("transition", np.full(K, float(D_trans))))
        return dims

    def occupancy_dims(self, K: int) -> list[np.ndarray]:
        """The D that decide which terms' occupancies are taken: each family's fixed count,
        positive wherever a per-state count can be."""
        return [D for _label, D in self.penalty_dims(K)]

    def term_occupancies(self, q: Posterior, w: Weights) -> list[np.ndarray]:
        """Each penalty term's (K,) occupancy: N_k, W_k or N^dep_k (spec §3)."""
        return self.data.term_occupancies(q, w, self.occupancy_dims(len(q.occupancy)))

    def penalty(self, K: int, w: Weights, params: dict, q: Posterior) -> float:
        """sum of (D_k / 2) log occupancy_k over the per-state terms."""
        terms = [PenaltyTerm(label, D, None) for label, D in self.penalty_dims(K, params)]
        return penalty_from(terms, self.term_occupancies(q, w)) if terms else 0.0

    def global_penalty(self, K: int) -> float:
        if not self.penalised:
            return 0.0
        return float(sum(0.5 * D * np.log(N) for D, N in self.data.global_groups(K)
                         if D > 0 and N > 0))

    # ---- pieces of one iteration ---------------------------------------------------------
    def emission_logs(self, states, params):
        """Each emission's exact log-density (n, T, K) at `params`, on every part."""
        return self.data.logs(states, params)

    def estep_logs(self, states, params):
        """Each emission's E-step term: inner FAB factors folded in (nested families); none
        for an emission the fused kernel evaluates in its pass."""
        return self.data.logs(states, params, self.penalised, exact=False)

    def bound_logs(self, states, params, previous):
        """Each emission's criterion term at `params`, with the inner posterior of the
        E-step that `previous` ran (nested families); the log-density otherwise."""
        return self.data.bound_logs(states, params, previous, self.penalised)

    def estep(self, states, params, logs, w: Weights, q_prev: Posterior | None,
              penalise: bool = True, mstep: bool = True) -> EStep:
        """Forward-backward on the FAB-tilted chain, the factors' slopes taken at q_prev;
        with `mstep`, remote parts take the M-step's first sums with it."""
        K = len(states)
        dims = self.penalty_dims(K, params) if penalise else []
        terms = []
        if dims:
            occ = self.term_occupancies(q_prev, w)
            scales = fab_scales([PenaltyTerm(label, D, None) for label, D in dims], occ)
            terms = [(label, D, s) for (label, D), s in zip(dims, scales, strict=True)]
        values = self.p.values[states]
        q, total = self.data.estep(states, params, logs, w, terms,
                                   self._asks(K) if mstep else [None] * len(self.p.emissions),
                                   self._centres(q_prev, w, values))
        stats = total["stats"]
        log_z = float(total["log_z"])
        expected = self.expected_from(total["dot"], total["first"], stats, params)
        q.passes = total["passes"]
        return EStep(q, log_z, float(log_z - expected), stats, w, total["ahead"],
                     total["passes"] or [])

    def _asks(self, K: int) -> list:
        """The sum each emission's M-step asks for first, for the parts to take with the
        E-step: a round trip saved where the parts are remote, nothing asked otherwise."""
        if self.data.local:
            return [None] * len(self.p.emissions)
        fused = self.data.fused
        return [e.first_partial(K) if e.distributable and not fused[i] else None
                for i, e in enumerate(self.p.emissions)]

    def _centres(self, q_prev: Posterior | None, w: Weights, values) -> list:
        """Where each fused emission centres its statistics: the weighted means of the
        pass that made q_prev, or of q_prev itself; the same for every part."""
        out = []
        for i, (e, fused) in enumerate(zip(self.p.emissions, self.data.fused, strict=True)):
            if not fused:
                out.append(None)
                continue
            if q_prev is None:  # a likelihood: no posterior to centre at
                out.append(e.fused_centres(None, None, len(values)))
                continue
            previous = q_prev.passes[i] if q_prev.passes else None
            out.append(e.fused_centres(previous, self.data.reducer(i, q_prev, w, values),
                                       len(values)))
        return out

    def expected_from(self, dot: float, first: np.ndarray, trans_stats, params) -> float:
        """E_q[log p*] from its sums: the emissions' `dot`, the first steps' posterior and
        the transition statistics."""
        log_p0 = self.p.initial.log_probs(params["initial"])
        return float(dot + first @ log_p0
                     + self.p.transition.expected_loglik(trans_stats, params["transition"]))

    def mstep(self, states, q: Posterior, w: Weights, trans_stats, previous,
              estep: EStep | None = None) -> dict:
        """Parameters maximising E_q[log p*]; the emissions' sums come from `estep` (the
        E-step that made q) where it holds them."""
        values = self.p.values[states]
        emissions = [self.emission_mstep(i, q, w, values,
                                         previous["emissions"][i] if previous else None, estep)
                     for i in range(len(self.p.emissions))]
        if trans_stats is None:
            transition = previous["transition"] if previous is not None else \
                self.p.transition.init_params(len(states), values)
        else:
            transition = self.p.transition.mstep(
                trans_stats, values, previous["transition"] if previous is not None else None)
        prev_init = previous["initial"] if previous is not None else \
            self.p.initial.init_params(len(states), states)
        initial = self.p.initial.mstep(q.first, prev_init)
        couple = getattr(self.p.initial, "couple", None)
        if couple is not None and trans_stats is not None:
            # an initial distribution made from the transition (fd.Stationary): the two
            # are fitted together by the initial piece's hook
            transition, initial = couple(trans_stats, q.first, previous, transition)
        return {"emissions": emissions, "transition": transition, "initial": initial}

    def emission_mstep(self, i: int, q: Posterior, w: Weights, values, previous,
                       estep: EStep | None = None) -> dict:
        """Emission i's M-step: weights q, or w q for a policy."""
        e = self.p.emissions[i]
        shrink = self.opt.shrink_threshold if self.penalised else 0.0  # inner components
        return e.solve(self.data.reducer(i, q, w, values, estep), values, previous,
                       self.data.floors[i], penalise=self.penalised, shrink=shrink)

    def occupancy(self, q: Posterior) -> np.ndarray:
        """(K,) expected steps in each state."""
        return q.occupancy

    def expected_log_star(self, states, q: Posterior, logs, w: Weights, trans_stats,
                          params) -> float:
        """E_q[log p*] at `params`: the log-density arrays' sum over the parts, a fused
        emission's from its pass's sums."""
        values = self.p.values[states]
        dot = self.data.dot(q, logs, w)
        for i, fused in enumerate(self.data.fused):
            if fused:
                dot += self.p.emissions[i].fused_expected(q.passes[i], values,
                                                          params["emissions"][i])
        return self.expected_from(dot, q.first, trans_stats, params)

    def criterion(self, states, q: Posterior, w: Weights, entropy, trans_stats, params,
                  logs) -> float:
        """wFIC at (q, params); `logs` are the emissions' criterion terms (`bound_logs`)."""
        K = len(states)
        inner = sum(e.inner_penalty(pe) for e, pe in zip(self.p.emissions, params["emissions"],
                                                         strict=True)) if self.penalised else 0
        return (self.expected_log_star(states, q, logs, w, trans_stats, params) + entropy
                - self.penalty(K, w, params, q) - self.global_penalty(K) - inner)

    # ---- shrinkage and restriction -------------------------------------------------------
    def restrict(self, state: PathState, keep: np.ndarray, q: Posterior | None = None,
                 normalised: bool = False) -> PathState:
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
            q = self.data.restrict(q, keep)
        return PathState(state.states[keep], params, q, None, -np.inf, False, state.n_iter,
                         list(state.history))

    def _too_small(self, q: Posterior, w: Weights | None = None,
                   params: dict | None = None) -> np.ndarray:
        """States to remove: N_k below shrink_threshold x the steps and, under a penalised
        criterion, every state with a block whose occupancy is below its support floor (as
        many steps as twice the free parameters: `criterion.unsupported`); a threshold of 0
        turns both off. One state always survives; if it is itself below the floor, a
        warning gives the figures."""
        occ = q.occupancy
        small = occ < self.opt.shrink_threshold * self.n_steps
        short = np.zeros_like(small)
        if self.penalised and w is not None and self.opt.shrink_threshold > 0:
            K = len(occ)
            dims = self.penalty_dims(K, params)
            if params is not None:  # a mixture's block holds its components
                for i, e in enumerate(self.p.emissions):
                    dims[i] = (dims[i][0], e.support_dims(params["emissions"][i], K))
            block_occ = self.term_occupancies(q, w)  # also the next E-step's FAB slopes
            short = unsupported([D for _, D in dims], block_occ)
            small |= short
        if small.all():
            keep = int(np.argmax(occ))
            small[keep] = False
            if short[keep] and not self._warned_support:
                self._warned_support = True
                warnings.warn(
                    f"data too small for the asymptotics of the criterion: "
                    f"{'; '.join(shortfall(dims, block_occ, keep))} ({self.n_steps} steps); the "
                    f"criterion of this lone state is not an asymptotic approximation",
                    FabdslWarning, stacklevel=2)
        return small

    # ---- the iteration -------------------------------------------------------------------
    def iterate(self, state: PathState, max_iter: int, tag: str = "fab",
                tol: float | None = None) -> PathState:
        """FABPS iterations from `state` (its q is the previous posterior) until the relative
        change of the criterion is at most `tol` (default: the fit's tolerance)."""
        tol = self.opt.tol if tol is None else tol
        for _ in range(max_iter):
            w = self.weights(state.states, state.q)
            logs = state.logs if state.logs is not None else \
                self.estep_logs(state.states, state.params)
            res = self.estep(state.states, state.params, logs, w, state.q, self.penalised)
            if self.penalised:
                small = self._too_small(res.q, w, state.params)
                if small.any():  # the survivors' share of this posterior is the new q-bar
                    state = self.restrict(state, np.flatnonzero(~small), res.q)
                    state.history.append({"event": "shrink", "n_states": state.K})
                    continue  # redo the E-step on the survivors
            params = self.mstep(state.states, res.q, w, res.trans_stats, state.params, res)
            logs = self.estep_logs(state.states, params)  # also the next E-step's
            bound = self.bound_logs(state.states, params, state.params) if self.nested \
                else logs
            value = self.criterion(state.states, res.q, w, res.entropy, res.trans_stats,
                                   params, bound)
            previous = state.wfic
            state = PathState(state.states, params, res.q, logs, value, False,
                              state.n_iter + 1, state.history)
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
        method = self.init_method(restart)
        q0 = self.data.initial_q(states, rng, method)
        w = self.weights(states, q0)
        params = self.mstep(states, q0, w, None, None)
        if method == "spread":  # dynamics from q(0) too (`fabdsl.engine.init.spread_start`)
            params = init.spread_start(self.p, states, self.posterior_array(q0), params)
        return PathState(states, params, q0)

    def log_likelihood(self, state: PathState) -> float:
        """Plain observed-data log-likelihood at `state`'s parameters: unweighted,
        unpenalised (its posterior is not needed)."""
        logs = self.data.logs(state.states, state.params, penalise=False, exact=False)
        return self.estep(state.states, state.params, logs, self.unit_weights(), None,
                          penalise=False, mstep=False).log_z

    # ---- the posterior in search moves ---------------------------------------------------
    def merged_posterior(self, q: Posterior, k1: int, k2: int, keep: np.ndarray) -> Posterior:
        """q with state k2's mass given to k1, restricted to `keep` and renormalised."""
        return self.data.merge(q, k1, k2, keep)

    def pair_gaps(self, state: PathState) -> np.ndarray:
        """(K, K) q-weighted mean |log f_k1 - log f_k2| over the steps either state uses
        (upper triangle; inf elsewhere), f the emissions' exact densities at `state`'s
        parameters (its E-step arrays reused where they are those)."""
        return gaps_from(*self.data.pair_sums(state.q, state.logs, state.states,
                                              state.params))

    def inner_moves(self, state: PathState) -> list[tuple[str, int, dict]]:
        """(label, emission, parameters) of the moves the emissions propose inside states
        (a mixture's component merges and deletions)."""
        values = self.p.values[state.states]
        w = self.weights(state.states, state.q)
        return [(label, i, new)
                for i, e in enumerate(self.p.emissions) if e.nested
                for label, new in e.moves_from(self.data.reducer(i, state.q, w, values),
                                               state.params["emissions"][i], values)]

    def posterior(self, q: np.ndarray) -> Posterior:
        """A posterior given as one (n, T, K) array (rows renormalised), for data in one
        part in this process."""
        return self.data.posterior_of(q)

    def posterior_array(self, q: Posterior) -> np.ndarray | None:
        """q as one (n, T, K) array where the data are in one piece here; else None."""
        return self.data.array(q)

    def close(self) -> None:
        self.data.close()


def gaps_from(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    K = len(num)
    gaps = np.full((K, K), np.inf)
    upper = np.triu(np.ones((K, K), dtype=bool), 1)
    gaps[upper] = num[upper] / np.maximum(den[upper], 1e-300)
    return gaps
