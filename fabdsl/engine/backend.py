"""The engine's one seam to the data: where the parts are, and the sums over them.

The engine (`fabdsl.engine.fabps.Engine`) holds no per-step array. A posterior, a weight
array or a log-density array is a handle per part of the data (`Posterior`, `Weights`,
`Logs`), and what the iteration needs from them is a sum over the parts: an E-step's
`EStep`, the M-step's sums through a `Reducer`, the criterion's E_q[log p*]. A `Backend`
computes these sums on `fabdsl.engine.parts.DataPart` objects held by a placement:

    Engine ──► Backend ──► placement ──► DataPart ──► kernel
    (the       (sums over  InProcess:    (one part:    numpy, compiled (numba) or
    algorithm)  the parts)  this process  its arrays)   fused (the family's log-density
                            DaskShards:                 and statistics in the pass)
                            a cluster

Data held in one piece is one part in this process; data in shards are several parts, in
this process or on Dask workers (`fabdsl.engine.dask_shards`). `choose_kernel` is the one
place that picks the forward-backward kernel, and `check_capabilities` the one place that
explains a refusal.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass, field
from functools import reduce

import numpy as np

from . import fb_compiled, init
from .options import FitOptions
from .parts import DataPart, fused_emissions
from .weights import combine_summaries

# Below this many steps the numba compile of a generated kernel (5 to 8 s per family and
# threading mode, once per process) costs more than fusing saves (measured: about 25 ms
# an iteration at 10^5 steps, K = 6), so ``kernel="auto"`` keeps the compiled kernel.
FUSED_MIN_STEPS = 2**18


# ---- choosing the kernel and explaining refusals ---------------------------------------------
def fusable(problem) -> str | None:
    """Why `problem` cannot use the fused E-step, or None if it can."""
    if not fb_compiled.available():
        return "it needs numba: pip install 'fabdsl[fast]'"
    refused = [e.role for e in problem.emissions if e.nested or not e.fusable()]
    if refused:
        return (f"the {' and '.join(refused)} family needs a closed-form M-step (or no free "
                f"parameters), no inputs, and a log-density numba can evaluate")
    return None


def choose_kernel(problem, kernel: str, n_steps: int) -> str:
    """The forward-backward kernel of a part: what `kernel` (an option value) asks for,
    ``auto`` resolved by what is installed and by the part's size."""
    if kernel == "fused":
        reason = fusable(problem)
        if reason is not None:
            raise ValueError(f"kernel 'fused' is not available for this model: {reason}")
        return "fused"
    if kernel == "auto":
        if not fb_compiled.available():
            return "numpy"
        if n_steps >= FUSED_MIN_STEPS and fusable(problem) is None:
            return "fused"
        return "compiled"
    return kernel


def check_capabilities(problem, n_parts: int) -> None:
    """Refuse, with the reason, a model the backend cannot fit on `n_parts` parts."""
    refused = [e.role for e in problem.emissions if not e.distributable]
    if refused:
        where = "on sharded data" if n_parts > 1 else "by this engine"
        raise ValueError(
            f"the {' and '.join(refused)} family cannot be fitted {where}: its M-step is "
            f"not a sum over the data's parts (Emission.partial / solve)")
    if n_parts > 1 and not getattr(problem.transition, "distributable", True):
        raise ValueError(
            f"the {problem.transition.describe()} transition cannot be fitted on sharded "
            f"data: its statistics are per step, not a sum over the data's parts")


# ---- handles and results ----------------------------------------------------------------------
@dataclass
class Posterior:
    """A posterior over the states, one handle per part, with the sums that travel with it.

    occupancy : (K,) sum of q over steps, for shrinkage and merge moves
    first : (K,) sum_i q[i, 0], the initial distribution's statistic
    term_occ : each penalty term's occupancy under the weights `term_weights`
    passes : per emission, the summed sums of the fused passes that made q (None where
        the log-density was read from an array, or q was not made by an E-step)
    """

    parts: list
    occupancy: np.ndarray
    first: np.ndarray
    term_occ: list | None = None
    term_weights: object = None
    passes: list | None = None


@dataclass
class Weights:
    """The step weights (n, T) of every part: reward-based under wFIC, else 1."""

    parts: list


@dataclass
class Logs:
    """Each part's list of (n, T, K) log-densities, one per emission (None for an emission
    a fused pass evaluates itself)."""

    parts: list


@dataclass
class EStep:
    """What one E-step leaves; the engine reads nothing else of it.

    q : the posterior of the tilted chain
    log_z : sum over sequences of the tilted chain's log normaliser
    entropy : H(q) of the chain posterior
    trans_stats : the transition family's sufficient statistics (expected counts)
    weights : the weights the E-step used
    ahead : per emission, ((name, *args), sum) of the sum its M-step asks for first, taken
        with the E-step (None if it asks for none)
    passes : per emission, the sums of the fused passes over all parts (None where the
        log-density was read from an array)
    """

    q: Posterior
    log_z: float
    entropy: float
    trans_stats: np.ndarray
    weights: Weights
    ahead: list = field(default_factory=list)
    passes: list = field(default_factory=list)


def tree_sum(values: list):
    """Elementwise sum of equally nested tuples/lists of arrays and numbers, in order."""
    first = values[0]
    if first is None:  # absent in every part (an emission without a fused pass)
        return None
    if isinstance(first, (tuple, list)):
        return type(first)(tree_sum(list(parts)) for parts in zip(*values, strict=True))
    return reduce(operator.add, values)


def _sum_dicts(parts: list[dict]) -> dict:
    return {key: tree_sum([p[key] for p in parts]) for key in parts[0]}


def _same_request(a: tuple, b: tuple) -> bool:
    return len(a) == len(b) and a[0] == b[0] and all(
        np.array_equal(x, y) for x, y in zip(a[1:], b[1:], strict=True))


# ---- placements ---------------------------------------------------------------------------------
class InProcess:
    """Parts held in this process: each call runs on each part in turn."""

    def __init__(self, parts: list[DataPart]):
        self.workers = list(parts)

    def __len__(self) -> int:
        return len(self.workers)

    def run(self, name: str, per_part: list | None = None, *common) -> list:
        """``part.name(*per_part[s], *common)`` on every part; handles of the results."""
        per_part = per_part or [()] * len(self.workers)
        return [getattr(w, name)(*args, *common)
                for w, args in zip(self.workers, per_part, strict=True)]

    def gather(self, handles: list) -> list:
        return handles

    def run_split(self, name: str, per_part: list | None = None, *common):
        """For methods returning (array, sums): handles of the arrays, and the sums."""
        out = self.run(name, per_part, *common)
        return [o[0] for o in out], [o[1] for o in out]

    def total(self, name: str, per_part: list | None = None, *common):
        return tree_sum(self.gather(self.run(name, per_part, *common)))

    def call_one(self, s: int, name: str, *args):
        """``part.name(*args)`` on part s alone; its value."""
        return getattr(self.workers[s], name)(*args)

    def close(self) -> None:
        pass


# ---- the backend ---------------------------------------------------------------------------------
class Reducer:
    """``reduce(name, *args)`` for emission i's `solve`: the sum over all parts of its
    `partial`, answered from the E-step's sums where they hold it (no trip to the parts)."""

    def __init__(self, backend: Backend, i: int, q: Posterior, w: Weights, values,
                 ahead=None, fused=None):
        self.backend, self.i, self.q, self.w, self.values = backend, i, q, w, values
        self.ahead = ahead
        self.fused = fused

    def __call__(self, name: str, *args):
        if self.fused is not None:
            return self.backend.p.emissions[self.i].fused_partial(self.fused, name, *args)
        if self.ahead is not None and _same_request(self.ahead[0], (name, *args)):
            found, self.ahead = self.ahead[1], None
            return found
        per = list(zip(self.q.parts, self.w.parts, strict=True))
        return self.backend.parts.total("partial", per, self.i, self.values, name, *args)


class Backend:
    """The sums of the per-step work over the parts of the data.

    `template` is the model bound to some of the data (all of it, for data in one piece;
    the first sequence will do): it answers what does not depend on the data, such as
    parameter counts and restrictions.
    """

    def __init__(self, parts, template, kernel: str):
        self.parts = parts
        self.p = template
        self.kernel = kernel
        self.fused = fused_emissions(kernel, len(template.emissions))
        check_capabilities(template, len(parts))
        facts = parts.gather(parts.run("facts"))
        if len({f["has_rewards"] for f in facts}) > 1:
            have = [f["source"] for f in facts if f["has_rewards"]]
            lack = [f["source"] for f in facts if not f["has_rewards"]]
            raise ValueError(f"{lack[0]} has no 'rewards' but {have[0]} has: every shard "
                             f"must record rewards, or none")
        self.facts = facts
        self.n_steps = sum(f["n_steps"] for f in facts)
        self.floors = [self._floor(i) for i in range(len(template.emissions))]
        self._groups: dict[int, list] = {}
        self._unit = None

    @property
    def local(self) -> bool:
        """All the data in one part in this process (handles are the arrays)."""
        return isinstance(self.parts, InProcess) and len(self.parts) == 1

    def _floor(self, i: int) -> np.ndarray:
        sums = self.parts.gather(self.parts.run("column_sums", None, i))
        n = sum(s[0] for s in sums)
        mean = sum(s[1] for s in sums) / max(n, 1)
        spread = self.parts.total("column_spread", None, i, mean)
        return self.p.emissions[i].scale_floor(np.sqrt(spread / max(n, 1)))

    def close(self) -> None:
        self.parts.close()

    # ---- facts ---------------------------------------------------------------------------
    def global_groups(self, K: int) -> list[tuple[int, float]]:
        """(D_g, N_g) of the global parameter groups, N_g summed over the parts."""
        if K not in self._groups:
            parts = self.parts.gather(self.parts.run("global_groups", None, K))
            self._groups[K] = [(D, sum(p[g][1] for p in parts))
                               for g, (D, _) in enumerate(parts[0])]
        return self._groups[K]

    # ---- weights and occupancies ---------------------------------------------------------
    def unit_weights(self) -> Weights:
        if self._unit is None:
            self._unit = Weights(self.parts.run("unit_weights"))
        return self._unit

    def weights(self, states, q: Posterior, dims: list) -> Weights:
        """Reward-based weights of the posterior q; q keeps the penalty terms' occupancies
        under them (which the next E-step's FAB factors need)."""
        per = [(h,) for h in q.parts]
        summaries = self.parts.gather(self.parts.run("weight_summary", per, states))
        constants = combine_summaries(summaries, self.p.weight_options.tau)
        handles, occ = self.parts.run_split("weights", per, states, constants, dims)
        w = Weights(handles)
        q.term_occ, q.term_weights = tree_sum(occ), w
        return w

    def term_occupancies(self, q: Posterior, w: Weights, dims: list) -> list:
        """Each penalty term's (K,) occupancy of q under the weights w."""
        if q.term_occ is None or q.term_weights is not w or len(q.term_occ) != len(dims):
            per = list(zip(q.parts, w.parts, strict=True))
            q.term_occ = self.parts.total("occupancies", per, dims)
            q.term_weights = w
        return q.term_occ

    # ---- log-densities -------------------------------------------------------------------
    def logs(self, states, params, penalise: bool = False, exact: bool = True) -> Logs:
        return Logs(self.parts.run("logs", None, states, params, penalise, exact))

    def bound_logs(self, states, params, previous, penalise: bool) -> Logs:
        return Logs(self.parts.run("bound_logs", None, states, params, previous, penalise))

    # ---- the E-step ----------------------------------------------------------------------
    def estep(self, states, params, logs: Logs, w: Weights, terms: list, asks: list,
              centres: list) -> tuple[Posterior, dict]:
        """The parts' E-steps; the posterior and the sums over the parts."""
        per = list(zip(logs.parts, w.parts, strict=True))
        handles, sums = self.parts.run_split("estep", per, states, params, terms, asks,
                                             centres)
        total = _sum_dicts([{k: v for k, v in s.items() if k not in ("ahead", "passes")}
                            for s in sums])
        q = Posterior(handles, total["occupancy"], total["first"])
        total["ahead"] = [None if ask is None else (ask, tree_sum([s["ahead"][i] for s in sums]))
                          for i, ask in enumerate(asks)]
        total["passes"] = (None if sums[0]["passes"] is None else
                           [tree_sum([s["passes"][i] for s in sums])
                            for i in range(len(sums[0]["passes"]))])
        return q, total

    def reducer(self, i: int, q: Posterior, w: Weights, values, estep: EStep | None = None):
        """The sums emission i's M-step asks for, from the E-step `estep` that made q where
        it holds them."""
        ahead = fused = None
        if estep is not None and estep.q is q and estep.weights is w:
            ahead = estep.ahead[i] if estep.ahead else None
            fused = estep.passes[i] if estep.passes else None
        return Reducer(self, i, q, w, values, ahead, fused)

    def dot(self, q: Posterior, logs: Logs, w: Weights) -> float:
        """sum q log p* over the emissions whose log-densities `logs` holds."""
        per = list(zip(q.parts, logs.parts, w.parts, strict=True))
        return float(self.parts.total("dot", per))

    # ---- posteriors in restriction, moves and starts -------------------------------------
    def _posterior(self, handles, sums) -> Posterior:
        total = _sum_dicts(sums)
        return Posterior(handles, total["occupancy"], total["first"])

    def restrict(self, q: Posterior, keep) -> Posterior:
        return self._posterior(*self.parts.run_split("restrict", [(h,) for h in q.parts],
                                                     keep))

    def merge(self, q: Posterior, k1: int, k2: int, keep) -> Posterior:
        return self._posterior(*self.parts.run_split("merge", [(h,) for h in q.parts],
                                                     k1, k2, keep))

    def pair_sums(self, q: Posterior, logs: Logs | None, states, params):
        held = logs.parts if logs is not None else [None] * len(q.parts)
        per = list(zip(q.parts, held, strict=True))
        return self.parts.total("pair_sums", per, states, params)

    def posterior_of(self, q: np.ndarray) -> Posterior:
        """The posterior given as one (n, T, K) array, for data in one part here."""
        if not self.local:
            raise ValueError("a posterior array needs the data in one part in this process")
        return self._posterior(*self.parts.run_split("restrict", [(q,)],
                                                     np.arange(q.shape[-1])))

    def array(self, q: Posterior) -> np.ndarray | None:
        """The posterior as one (n, T, K) array for data in one part in this process; None
        otherwise (a sharded posterior stays with its parts)."""
        if not self.local:
            return None
        return self.parts.call_one(0, "posterior_array", q.parts[0])

    def initial_q(self, states, rng: np.random.Generator, method: str) -> Posterior:
        """q(0) (`fabdsl.engine.init`), each global sum taken over the parts: the same
        q(0) however the sequences are split."""
        K = len(states)
        key = int(rng.integers(2**63))
        if method == "random" or K == 1:
            return self._posterior(*self.parts.run_split("posterior", None, K, key, None))
        sums = self.parts.gather(self.parts.run("feature_sums"))
        counts = [s[0] for s in sums]
        mean = init.feature_mean(counts, [s[1] for s in sums])
        sd = init.feature_sd(counts, self.parts.gather(
            self.parts.run("feature_spread", None, mean)))
        candidates = self.parts.gather(self.parts.run("subsample", None,
                                                      init.sub_key(key, 1)))
        X = (init.merge_subsamples(candidates) - mean) / sd
        centres = init.kmeans(X, K, rng, iters=0 if method == "spread" else 10)
        scores = (self.parts.total("match_scores", None, states, mean, sd, centres)
                  if init.known_families(self.p) else None)
        order = init.cluster_order(self.p, states, centres, scores)
        share = (init.SPREAD_SHARE,) if method == "spread" else ()
        return self._posterior(*self.parts.run_split("posterior", None, K, key,
                                                     (mean, sd, centres, order, *share)))


def split_backend(model, data, options: FitOptions, n_parts: int) -> Backend:
    """The data set `data` in `n_parts` parts of consecutive sequences, held in this
    process: what a cluster's shards do, without the cluster."""
    cuts = [c for c in np.array_split(np.arange(data.n_sequences), n_parts) if len(c)]
    problems = [model.bind(data.sequences(c, f"{data.source}, part {i}"))
                for i, c in enumerate(cuts)]
    kernel = choose_kernel(problems[0], options.kernel, 0)
    parts = [DataPart(p, kernel, int(c[0])) for p, c in zip(problems, cuts, strict=True)]
    return Backend(InProcess(parts), model.bind(parts[0].head()), kernel)


def local_backend(problem, options: FitOptions) -> Backend:
    """The backend of data held in one piece: one part, in this process."""
    kernel = choose_kernel(problem, options.kernel, int(problem.mask.sum()))
    return Backend(InProcess([DataPart(problem, kernel)]), problem, kernel)
