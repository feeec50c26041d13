"""What the engine needs from a model bound to data: the hooks, and nothing family-specific.

The compiler (`fabdsl.compiler.model.BoundModel`) implements these protocols; the engine
(`fabps.Engine`, and the per-part work of `parts.DataPart`) uses nothing else. Parameters
are plain dicts of arrays whose first axis is the state (for emissions) and are opaque to
the engine.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np


class Emission:
    """One factor of the per-step emission: an observation family or a policy.

    Every family (hooks the engine always calls):
      `n_free` / `state_dims` (the D of its penalty), `log_density`, `restrict`, and the
      M-step as `solve` on sums: ``solve(reduce, values, previous, floor, ...)`` asks
      ``reduce(name, *args)`` for the sum over all parts of the data of
      ``partial(weights, values, name, *args)``, so the same code fits data in one piece,
      in shards, or from a fused pass's sums. `first_partial` names the sum `solve` asks
      for first (a remote part takes it with its E-step); `column_sums`,
      `column_spread` and `scale_floor` give the floor of its scales. A family whose
      M-step is not such a sum (``distributable`` False) is refused, with the reason.
    A family the fused kernel can run (optional): `fusable`, `fused_centres`,
      `fused_kernel`, `fused_partial`, `fused_expected`.
    A family with a latent variable inside each state (a mixture's component, spec §4b)
      sets ``nested = True``: the engine then tilts, bounds and penalises that inner
      latent through `estep_log_density`, `bound_log_density` and `inner_penalty`, and
      asks it for its inner moves from sums (`moves_from`), through the same reducer; its
      `solve` takes `penalise` and `shrink` for the inner components.
    """

    role: str
    weighted: bool  # the reward weight is an exponent on this factor (the policy)
    observed: np.ndarray  # (n, T) bool: steps this factor explains
    nested: bool = False  # has an inner latent variable: the nested hooks differ
    distributable: bool = False  # the M-step is `solve` on sums of `partial`

    # ---- every family ----------------------------------------------------------------
    def n_free(self) -> int:
        """Free parameters per state (D of its wFIC penalty) for a fixed-size family."""
        raise NotImplementedError

    def global_groups(self, K: int) -> list[tuple[int, float]]:
        """(D_g, N_g) of parameters the family shares across states (none by default)."""
        return []

    def state_dims(self, params: dict, K: int) -> np.ndarray:
        """(K,) parameters penalised with the state's occupancy: N_k, or W_k for a policy.

        Differs from state to state where the complexity is chosen per state (a feature
        subset, or a mixture's J_k - 1 weights, whose components are penalised inside).
        """
        return np.full(K, float(self.n_free()))

    def support_dims(self, params: dict, K: int) -> np.ndarray:
        """(K,) the count whose support floor the state's occupancy must reach
        (`fabdsl.engine.criterion.support_floor`): its penalised D, and for a mixture one
        component's parameters besides."""
        return self.state_dims(params, K)

    def log_density(self, params: dict, values: np.ndarray) -> np.ndarray:
        """(n, T, K) log-density at each step and state, 0 where not `observed`."""
        raise NotImplementedError

    def partial(self, weights: np.ndarray, values: np.ndarray, name: str, *args):
        """This part of the data's contribution to the sum `solve` asks for by `name`,
        from (n, T, K) weights (q, or w q for a policy)."""
        raise NotImplementedError

    def solve(self, reduce, values: np.ndarray, previous: dict | None, floor,
              penalise: bool = True, shrink: float = 0.0) -> dict:
        """Weighted MLE per state from ``reduce(name, *args)``: `partial` summed over all
        parts (`previous` None: a start from moments). A nested family takes its inner
        posterior from `previous` (the parameters of the E-step just run), tilts it under
        `penalise`, and removes inner components whose weighted occupancy is below
        `shrink` times the total weight."""
        raise NotImplementedError

    def first_partial(self, K: int) -> tuple | None:
        """(name, *args) of the sum `solve` asks for first, given previous parameters."""
        return None

    def column_sums(self) -> tuple[int, np.ndarray]:
        """(rows, column sums) of the data explained: with `column_spread`, the spread
        that `scale_floor` turns into the M-step's scale floor."""
        raise NotImplementedError

    def column_spread(self, mean: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def scale_floor(self, spread: np.ndarray) -> np.ndarray:
        """The smallest scale `solve` may return, from the data's standard deviation."""
        raise NotImplementedError

    def restrict(self, params: dict, keep: np.ndarray) -> dict:
        """Parameters of the states `keep` (positions)."""
        return {k: v[keep] for k, v in params.items()}

    # ---- the fused kernel (optional) -----------------------------------------------------
    def fusable(self) -> bool:
        """Whether `fused_kernel` can describe an E-step with the log-density inside it."""
        return False

    def fused_centres(self, previous, reduce, K: int):
        """(K, width) centres of the next pass, the same for every part (None if its
        statistics are not centred): from the sums of the pass `previous` that made the
        previous posterior, or ``reduce("centres")`` over that posterior."""
        raise NotImplementedError

    def fused_kernel(self, params, values, centres) -> dict:
        """The description of a fused pass at `params`, which the engine runs: the keywords
        of `fb_fused.fused_forward_backward` that belong to the emission (``x``, its data
        column; ``observed``; ``logpdf`` and ``coef``; with M-step statistics ``stats``,
        ``stat_coef`` and ``n_stats``). The pass's sums (`fb_fused.FusedPass`: log Z,
        sum q log e, the first steps', the transition counts and the statistics) add up
        over parts."""
        raise NotImplementedError

    def fused_partial(self, sums, name: str, *args):
        """The sum `solve` asks for by `name`, from a fused pass's sums."""
        raise NotImplementedError

    def fused_expected(self, sums, values, params) -> float:
        """sum q log f at `params`, q the fused pass's posterior, from its sums."""
        raise NotImplementedError

    # ---- an inner latent variable (nested families) -----------------------------------------
    def estep_log_density(self, params: dict, values: np.ndarray, penalise: bool) -> np.ndarray:
        """The E-step's term: the log-density with any inner FAB factors folded in."""
        return self.log_density(params, values)

    def bound_log_density(self, params: dict, previous: dict, values: np.ndarray,
                          penalise: bool) -> np.ndarray:
        """The criterion's term at `params` with the inner posterior of `previous`."""
        return self.log_density(params, values)

    def inner_penalty(self, params: dict) -> float:
        """Penalties of inner parameters, at the inner occupancies stored in `params`."""
        return 0.0

    def moves_from(self, reduce, params: dict, values: np.ndarray) -> list:
        """Inner search moves, (label, parameters) candidates such as component merges,
        from the sums ``reduce(name, *args)`` over the data's parts."""
        return []


class Transition(Protocol):
    """p(s_t | s_{t-1}, a_{t-1}) with its sufficient statistics."""

    def n_free_per_state(self, K: int) -> int: ...

    def global_groups(self, K: int) -> list[tuple[int, float]]:
        """(D_g, N_g) of each global parameter group, penalised (D_g / 2) log N_g."""

    def init_params(self, K: int, values: np.ndarray) -> dict: ...

    def matrices(self, params: dict, values: np.ndarray, t0: int, t1: int) -> np.ndarray:
        """(n or 1, t1 - t0 or 1, K, K) transition probabilities into steps t0..t1-1."""

    def indexed(self, params: dict, values: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """(M, K, K) matrices and the (n, T) index of each step's matrix (None if M = 1):
        the compiled and fused kernels' form of `matrices`."""

    def new_stats(self, K: int) -> np.ndarray: ...

    def accumulate(self, stats: np.ndarray, t0: int, t1: int, xi: np.ndarray) -> None:
        """Add the pairwise posteriors (n, t1 - t0, K, K) of the last `matrices` block."""

    def accumulate_counts(self, stats: np.ndarray, counts: np.ndarray) -> None:
        """Add the (M, K, K) expected counts by matrix of a compiled pass on `indexed`."""

    def mstep(self, stats: np.ndarray, values: np.ndarray,
              previous: dict | None = None) -> dict:
        """The parameters maximising the expected counts' log-likelihood. `previous` is the
        path's parameters before this M-step (None at a start): a numerical M-step starts
        from them, never from state kept between calls, so that a path's result depends on
        that path alone (restarts and move candidates give the same bits in any order, on
        any process)."""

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
    data: object  # the `fabdsl.io.data.Dataset`: its source, sizes and first sequence
    emissions: list[Emission]
    transition: Transition
    initial: Initial
    discount: float
    weight_options: object  # the declaration's `fd.Weights` (transform, normalise, tau)
    has_policy: bool
    has_reward: bool
    reward_source: str  # "recorded", "expression" or "none"
    reward_kind: str  # what the model declares: "expression", "recorded" or "none"
    reward_depends_on_state: bool

    def step_rewards(self, values: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        """(n, T) rewards: recorded, or expected under the posterior q."""
