"""What the engine needs from a model bound to data: the hooks, and nothing family-specific.

The compiler (`fabdsl.compiler.model.BoundModel`) implements these protocols; the engine
(`fabps.Engine`) uses nothing else. Parameters are plain dicts of arrays whose first axis
is the state (for emissions) and are opaque to the engine.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class Emission:
    """One factor of the per-step emission: an observation family or a policy.

    A plain family overrides `n_free`, `log_density`, `mstep` and `restrict`. A family with
    a latent variable of its own inside each state (a mixture policy's component, spec §4b)
    also sets ``nested = True`` and overrides the hooks below their defaults: the engine
    then tilts, bounds and penalises that inner latent through them without knowing what
    it is.
    """

    role: str
    weighted: bool  # the reward weight is an exponent on this factor (the policy)
    observed: np.ndarray  # (n, T) bool: steps this factor explains
    nested: bool = False  # has an inner latent variable: the hooks below differ
    # the M-step is `solve` on sums of `partial` over the rows, so the data may be sharded
    distributable: bool = False

    def n_free(self) -> int:
        """Free parameters per state (D of its wFIC penalty) for a fixed-size family."""
        raise NotImplementedError

    def state_dims(self, params: dict, K: int) -> np.ndarray:
        """(K,) parameters penalised with the state's occupancy: N_k, or W_k for a policy.

        Differs from state to state where the complexity is chosen per state (a feature
        subset, or a mixture's J_k - 1 weights, whose components are penalised inside).
        """
        return np.full(K, float(self.n_free()))

    def log_density(self, params: dict, values: np.ndarray) -> np.ndarray:
        """(n, T, K) log-density at each step and state, 0 where not `observed`."""
        raise NotImplementedError

    def estep_log_density(self, params: dict, values: np.ndarray, penalise: bool) -> np.ndarray:
        """The E-step's term: the log-density with any inner FAB factors folded in."""
        return self.log_density(params, values)

    def mstep(self, weights: np.ndarray, values: np.ndarray, previous: dict | None,
              penalise: bool = True, shrink: float = 0.0) -> dict:
        """Weighted MLE per state from (n, T, K) weights (q, or w q for a policy).

        A nested family takes its inner posterior from `previous` (the parameters of the
        E-step just run) and removes inner components whose weighted occupancy is below
        `shrink` times the total weight.
        """
        raise NotImplementedError

    def partial(self, weights: np.ndarray, values: np.ndarray, name: str, *args):
        """This part of the data's contribution to the sum `solve` asks for by `name`."""
        raise NotImplementedError

    def solve(self, reduce, values: np.ndarray, previous: dict | None, floor) -> dict:
        """The M-step from ``reduce(name, *args)``: `partial` summed over all parts."""
        raise NotImplementedError

    def first_partial(self, K: int) -> tuple | None:
        """(name, *args) of the sum `solve` asks for first, given previous parameters: a
        shard computes it with its E-step and saves the cluster a round trip."""
        return None

    def fusable(self) -> bool:
        """Whether `fused_pass` can run the E-step with the log-density inside it."""
        return False

    def fused_pass(self, params, values, q_prev, lengths, log_p0, A, index, log_term,
                   depart_term):
        """Forward-backward with this family's log-density evaluated inside the pass,
        tilted by `log_term` (K,) on observed steps and `depart_term` (K,) on steps that
        leave a state. Returns (q, sums): ``sums.result`` is the kernel's
        `fabdsl.engine.fb_fused.FusedResult` (log Z, sum q log e, the first steps' and the
        transition sums); the rest of `sums` is the family's own."""
        raise NotImplementedError

    def fused_mstep(self, sums, values, previous) -> dict:
        """The M-step from the sums of the fused pass that made the current posterior."""
        raise NotImplementedError

    def fused_expected(self, sums, values, params) -> float:
        """sum q log f at `params`, from the sums of a fused pass."""
        raise NotImplementedError

    def column_sums(self) -> tuple[int, np.ndarray]:
        """(rows, column sums) of the data explained: with `column_spread`, the spread
        that sets the M-step's scale floor."""
        raise NotImplementedError

    def column_spread(self, mean: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def bound_log_density(self, params: dict, previous: dict, values: np.ndarray,
                          penalise: bool) -> np.ndarray:
        """The criterion's term at `params` with the inner posterior of `previous`."""
        return self.log_density(params, values)

    def inner_penalty(self, params: dict) -> float:
        """Penalties of inner parameters, at the inner occupancies stored in `params`."""
        return 0.0

    def moves(self, params: dict, values: np.ndarray, weights: np.ndarray) -> list:
        """Inner search moves: (label, parameters) candidates, such as component merges."""
        return []

    def restrict(self, params: dict, keep: np.ndarray) -> dict:
        """Parameters of the states `keep` (positions)."""
        return {k: v[keep] for k, v in params.items()}


class Transition(Protocol):
    """p(s_t | s_{t-1}, a_{t-1}) with its sufficient statistics."""

    def n_free_per_state(self, K: int) -> int: ...

    def global_groups(self, K: int) -> list[tuple[int, float]]:
        """(D_g, N_g) of each global parameter group, penalised (D_g / 2) log N_g."""

    def init_params(self, K: int, values: np.ndarray) -> dict: ...

    def matrices(self, params: dict, values: np.ndarray, t0: int, t1: int) -> np.ndarray:
        """(n or 1, t1 - t0 or 1, K, K) transition probabilities into steps t0..t1-1."""

    def new_stats(self, K: int) -> np.ndarray: ...

    def accumulate(self, stats: np.ndarray, t0: int, t1: int, xi: np.ndarray) -> None:
        """Add the pairwise posteriors (n, t1 - t0, K, K) of the last `matrices` block."""

    def mstep(self, stats: np.ndarray, values: np.ndarray) -> dict: ...

    def expected_loglik(self, stats: np.ndarray, params: dict) -> float: ...

    def restrict(self, params: dict, keep: np.ndarray) -> dict: ...


class Initial(Protocol):
    """p0 over the surviving states."""

    def global_groups(self, K: int) -> list[tuple[int, float]]: ...

    def init_params(self, K: int, states: np.ndarray) -> dict: ...

    def log_probs(self, params: dict) -> np.ndarray: ...

    def mstep(self, first: np.ndarray, params: dict) -> dict:
        """From sum_i q[i, 0, k], the first steps' posterior summed over sequences."""

    def restrict(self, params: dict, keep: np.ndarray) -> dict: ...


class Problem(Protocol):
    """A model bound to a data set."""

    values: np.ndarray  # (K_max,) state values
    lengths: np.ndarray  # (n,)
    mask: np.ndarray  # (n, T) steps inside their sequence
    emissions: list[Emission]
    transition: Transition
    initial: Initial
    discount: float
    has_policy: bool
    has_reward: bool
    reward_depends_on_state: bool

    def step_rewards(self, values: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        """(n, T) rewards: recorded, or expected under the posterior q."""
