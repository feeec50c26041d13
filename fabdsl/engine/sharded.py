"""FABPS on data split into shards of sequences, each shard's posterior kept beside it.

A shard is a `ShardWorker`: a bound model on its sequences with a local `Engine` that does
the per-step work (log-densities, the forward-backward, weights, the M-step's sums). The
coordinator, `ShardedEngine`, holds no per-step array: a posterior, a weight array or a
log-density array is a `Parts`, one handle per shard, with the few sums the iteration
needs (occupancies, the first steps' posterior). Every global quantity is a sum of the
shards' parts, in shard order; so the fit is the local one up to the order of additions.

Where the shards live is a `Shards` backend's business: in this process (`Shards`), or
on a Dask cluster (`fabdsl.engine.dask_shards`), where a handle is a future and the
arrays stay on the worker that holds the shard.
"""

from __future__ import annotations

import operator
from dataclasses import dataclass
from functools import reduce

import numpy as np

from . import init
from .criterion import PenaltyTerm, fab_scales, penalty_from
from .fabps import Engine, FitOptions, gaps_from, pair_sums, renormalise
from .weights import apply_weights, combine_summaries, weight_summary


@dataclass
class Parts:
    """Per-shard arrays (handles) and the sums over all shards that travel with them.

    occupancy : (K,) sum of q over steps, for shrinkage and merge moves
    first : (K,) sum_i q[i, 0], the initial distribution's statistic
    term_occ : each penalty term's occupancy under the weights `term_weights`
    """

    handles: list
    occupancy: np.ndarray | None = None
    first: np.ndarray | None = None
    term_occ: list | None = None
    term_weights: object = None
    # per emission, the (request, sum) its M-step asks for first, taken with `ahead_weights`
    ahead: list | None = None
    ahead_weights: object = None


def tree_sum(values: list):
    """Elementwise sum of equally nested tuples/lists of arrays and numbers, in order."""
    first = values[0]
    if isinstance(first, (tuple, list)):
        return type(first)(tree_sum(list(parts)) for parts in zip(*values, strict=True))
    return reduce(operator.add, values)


class ShardWorker:
    """One shard of the data and the per-step work on it; its methods return arrays that
    stay with the shard or sums that travel to the coordinator."""

    def __init__(self, problem, options: FitOptions, first_sequence: int):
        self.p = problem
        self.engine = Engine(problem, options)
        self.first_sequence = first_sequence

    # ---- facts about the shard --------------------------------------------------------
    def facts(self) -> dict:
        p = self.p
        return {"n_sequences": int(p.data.n_sequences), "n_steps": int(p.mask.sum()),
                "max_length": int(p.data.max_length), "source": p.data.source,
                "has_rewards": p.data.rewards is not None}

    def head(self):
        """The shard's first sequence: data for a coordinator's template."""
        return self.p.data.sequences(np.arange(1), "first sequence")

    def global_groups(self, K: int) -> list:
        return self.p.transition.global_groups(K) + self.p.initial.global_groups(K)

    def column_sums(self, i: int):
        return self.p.emissions[i].column_sums()

    def column_spread(self, i: int, mean):
        return self.p.emissions[i].column_spread(mean)

    # ---- the initial posterior ----------------------------------------------------------
    def feature_sums(self):
        return init.feature_sums(self.p)

    def feature_spread(self, mean):
        return init.feature_spread(self.p, mean)

    def subsample(self, key: int):
        return init.subsample(self.p, key, self.first_sequence)

    def match_scores(self, states, mean, sd, centres):
        return init.match_scores(self.p, states, mean, sd, centres)

    def posterior(self, K: int, key: int, clusters):
        q = init.posterior(self.p, K, key, self.first_sequence, clusters)
        return q, self._sums(q)

    # ---- weights ------------------------------------------------------------------------
    def weight_summary(self, q, states):
        opts = self.p.weight_options
        return weight_summary(self.engine.reward_to_go(states, q), self.p.mask, opts.transform,
                              opts.tau, self.p.data.source, self.first_sequence)

    def weights(self, q, states, constants):
        """The weights, and the penalty terms' occupancies of q under them (which the
        next E-step's FAB factors need: one trip to the shards fewer)."""
        opts = self.p.weight_options
        w = apply_weights(self.engine.reward_to_go(states, q), self.p.mask, opts.transform,
                          opts.normalise, opts.tau, constants)
        return w, self.occupancies(q, w, q.shape[-1])

    def unit_weights(self):
        return self.p.mask.astype(float)

    # ---- the iteration ------------------------------------------------------------------
    def estep_logs(self, states, params):
        return self.engine.estep_logs(states, params)

    def emission_logs(self, states, params):
        return self.engine.emission_logs(states, params)

    def occupancies(self, q, w, K: int) -> list:
        return [t.occupancy(q) for t in self.engine.penalty_terms(K, w)]

    def estep(self, logs, w, states, params, scales, penalise: bool):
        K = len(states)
        terms = self.engine.penalty_terms(K, w, params) if penalise else []
        q, stats, dot, first, log_z = self.engine.estep_local(states, params, logs, w, terms,
                                                              scales)
        values = self.p.values[states]
        # the sum each emission's M-step asks for first, while q is at hand: one trip fewer
        ahead = [(ask, self.partial(q, w, i, values, ask[0], *ask[1:])) if ask else None
                 for i, ask in enumerate(e.first_partial(K) for e in self.p.emissions)]
        sums = {"stats": stats, "dot": dot, "log_z": log_z, "ahead": ahead,
                **self._sums(q, w)}
        return q, sums

    def _sums(self, q, w=None) -> dict:
        out = {"occupancy": self.engine.occupancy(q), "first": self.engine.first_steps(q)}
        if w is not None:
            out["term_occ"] = self.occupancies(q, w, q.shape[-1])
        return out

    def partial(self, q, w, i: int, values, name: str, *args):
        e = self.p.emissions[i]
        return e.partial(q * w[..., None] if e.weighted else q, values, name, *args)

    def dot(self, q, logs, w) -> float:
        return self.engine.log_star_dot(q, logs, w)

    def restrict(self, q, keep):
        q = self.engine.restricted_posterior(q, keep)
        return q, self._sums(q)

    def merge(self, q, k1: int, k2: int, keep):
        q = self.engine.merged_posterior(q, k1, k2, keep)
        return q, self._sums(q)

    def pair_sums(self, q, logs):
        return pair_sums(q, logs)


class Shards:
    """Shards held in this process: each call runs on each shard in turn."""

    def __init__(self, workers: list[ShardWorker]):
        self.workers = list(workers)

    def __len__(self) -> int:
        return len(self.workers)

    def run(self, name: str, per_shard: list | None = None, *common) -> list:
        """``worker.name(*per_shard[s], *common)`` on every shard; handles of the results."""
        per_shard = per_shard or [()] * len(self.workers)
        return [getattr(w, name)(*args, *common)
                for w, args in zip(self.workers, per_shard, strict=True)]

    def gather(self, handles: list) -> list:
        return handles

    def run_split(self, name: str, per_shard: list | None = None, *common):
        """For methods returning (array, sums): handles of the arrays, and the sums."""
        out = self.run(name, per_shard, *common)
        return [o[0] for o in out], [o[1] for o in out]

    def total(self, name: str, per_shard: list | None = None, *common):
        return tree_sum(self.gather(self.run(name, per_shard, *common)))

    def call_one(self, s: int, name: str, *args):
        """``worker.name(*args)`` on shard s alone; its value."""
        return getattr(self.workers[s], name)(*args)

    def close(self) -> None:
        pass


def _same_request(a: tuple, b: tuple) -> bool:
    return len(a) == len(b) and a[0] == b[0] and all(
        np.array_equal(x, y) for x, y in zip(a[1:], b[1:], strict=True))


def _sum_dicts(parts: list[dict]) -> dict:
    return {key: tree_sum([p[key] for p in parts]) for key in parts[0]}


class ShardedEngine(Engine):
    """The FABPS iteration with the per-step work done shard by shard.

    `template` is the model bound to a little of the data (the first sequence will do): it
    answers what does not depend on the data, such as parameter counts and restrictions.
    """

    def __init__(self, shards: Shards, template, options: FitOptions, progress=None):
        super().__init__(template, options, progress)
        refused = [e.role for e in template.emissions if e.nested or not e.distributable]
        if refused:
            raise ValueError(
                f"the {' and '.join(refused)} family cannot be fitted on sharded data yet: "
                f"only plain families (closed-form or numerical M-steps) sum over shards"
            )
        self.shards = shards
        facts = shards.gather(shards.run("facts"))
        if len({f["has_rewards"] for f in facts}) > 1:
            have = [f["source"] for f in facts if f["has_rewards"]]
            lack = [f["source"] for f in facts if not f["has_rewards"]]
            raise ValueError(f"{lack[0]} has no 'rewards' but {have[0]} has: every shard "
                             f"must record rewards, or none")
        self.facts = facts
        self.n_steps = sum(f["n_steps"] for f in facts)
        self.mask = None  # per-step arrays live on the shards
        self.floors = [self._floor(i) for i in range(len(template.emissions))]
        self._groups: dict[int, list] = {}
        self._unit = None

    def _floor(self, i: int) -> np.ndarray:
        from ..compiler.emissions import floor_of

        sums = self.shards.gather(self.shards.run("column_sums", None, i))
        n = sum(s[0] for s in sums)
        mean = sum(s[1] for s in sums) / max(n, 1)
        spread = self.shards.total("column_spread", None, i, mean)
        return floor_of(np.sqrt(spread / max(n, 1)))

    # ---- weights and penalties ------------------------------------------------------------
    def unit_weights(self) -> Parts:
        if self._unit is None:
            self._unit = Parts(self.shards.run("unit_weights"))
        return self._unit

    def weights(self, states, q: Parts) -> Parts:
        if not self.reward_weighted:
            return self.unit_weights()
        if self._fixed_w is not None:
            return self._fixed_w
        per = [(h,) for h in q.handles]
        summaries = self.shards.gather(self.shards.run("weight_summary", per, states))
        constants = combine_summaries(summaries, self.p.weight_options.tau)
        handles, occ = self.shards.run_split("weights", per, states, constants)
        w = Parts(handles)
        q.term_occ, q.term_weights = tree_sum(occ), w
        if not self.p.reward_depends_on_state:
            self._fixed_w = w
        return w

    def global_penalty(self, K: int) -> float:
        if not self.penalised:
            return 0.0
        if K not in self._groups:
            parts = self.shards.gather(self.shards.run("global_groups", None, K))
            self._groups[K] = [(D, sum(p[g][1] for p in parts))
                               for g, (D, _) in enumerate(parts[0])]
        return float(sum(0.5 * D * np.log(N) for D, N in self._groups[K] if D > 0 and N > 0))

    def _terms(self, K: int, params) -> list[PenaltyTerm]:
        return [PenaltyTerm(label, D, None) for label, D in self.penalty_dims(K, params)]

    def penalty(self, K: int, w, params, q: Parts) -> float:
        terms = self._terms(K, params)
        return penalty_from(terms, self._term_occ(q, w, K)) if terms else 0.0

    def _term_occ(self, q: Parts, w: Parts, K: int) -> list:
        if q.term_occ is None or q.term_weights is not w:
            per = [(hq, hw) for hq, hw in zip(q.handles, w.handles, strict=True)]
            q.term_occ = self.shards.total("occupancies", per, K)
            q.term_weights = w
        return q.term_occ

    # ---- pieces of one iteration ------------------------------------------------------------
    def emission_logs(self, states, params) -> Parts:
        return Parts(self.shards.run("emission_logs", None, states, params))

    def estep_logs(self, states, params) -> Parts:
        return Parts(self.shards.run("estep_logs", None, states, params))

    def estep(self, states, params, logs: Parts, w: Parts, q_prev: Parts | None,
              penalise=True):
        K = len(states)
        terms = self._terms(K, params) if penalise else []
        scales = fab_scales(terms, self._term_occ(q_prev, w, K)) if terms else []
        per = [(hl, hw) for hl, hw in zip(logs.handles, w.handles, strict=True)]
        handles, sums = self.shards.run_split("estep", per, states, params, scales,
                                              bool(terms))
        total = _sum_dicts([{k: v for k, v in part.items() if k != "ahead"} for part in sums])
        q = Parts(handles, total["occupancy"], total["first"], total["term_occ"], w)
        q.ahead = [None if first is None else (first[0], tree_sum([p["ahead"][i][1]
                                                                   for p in sums]))
                   for i, first in enumerate(sums[0]["ahead"])]
        q.ahead_weights = w
        expected = self.expected_from(total["dot"], total["first"], total["stats"], params)
        log_z = float(total["log_z"])
        return q, total["stats"], float(log_z - expected), log_z

    def emission_mstep(self, i: int, q: Parts, w: Parts, values, previous) -> dict:
        per = [(hq, hw) for hq, hw in zip(q.handles, w.handles, strict=True)]
        ahead = q.ahead[i] if q.ahead is not None and q.ahead_weights is w else None

        def summed(name, *args):
            nonlocal ahead
            if ahead is not None and _same_request(ahead[0], (name, *args)):
                found, ahead = ahead[1], None
                return found
            return self.shards.total("partial", per, i, values, name, *args)

        return self.p.emissions[i].solve(summed, values, previous, self.floors[i])

    def first_steps(self, q: Parts) -> np.ndarray:
        return q.first

    def occupancy(self, q: Parts) -> np.ndarray:
        return q.occupancy

    def expected_log_star(self, q: Parts, logs: Parts, w: Parts, trans_stats, params) -> float:
        per = [(hq, hl, hw) for hq, hl, hw in zip(q.handles, logs.handles, w.handles,
                                                  strict=True)]
        return self.expected_from(self.shards.total("dot", per), q.first, trans_stats, params)

    def bound_logs(self, states, params, previous):
        raise AssertionError("nested families are refused on sharded data")

    # ---- posteriors in restriction, moves and starts --------------------------------------
    def _parts(self, handles, sums) -> Parts:
        total = _sum_dicts(sums)
        return Parts(handles, total["occupancy"], total["first"])

    def restricted_posterior(self, q: Parts, keep) -> Parts:
        return self._parts(*self.shards.run_split("restrict", [(h,) for h in q.handles], keep))

    def merged_posterior(self, q: Parts, k1: int, k2: int, keep) -> Parts:
        return self._parts(*self.shards.run_split("merge", [(h,) for h in q.handles],
                                                  k1, k2, keep))

    def pair_gaps(self, q: Parts, logs: Parts) -> np.ndarray:
        per = [(hq, hl) for hq, hl in zip(q.handles, logs.handles, strict=True)]
        return gaps_from(*self.shards.total("pair_sums", per))

    def initial_q(self, states, rng: np.random.Generator, method: str) -> Parts:
        """The steps of `init.initial_posterior`, each global sum taken over the shards."""
        K = len(states)
        key = int(rng.integers(2**63))
        if method == "random" or K == 1:
            return self._parts(*self.shards.run_split("posterior", None, K, key, None))
        sums = self.shards.gather(self.shards.run("feature_sums"))
        counts = [s[0] for s in sums]
        mean = init.feature_mean(counts, [s[1] for s in sums])
        sd = init.feature_sd(counts, self.shards.gather(
            self.shards.run("feature_spread", None, mean)))
        candidates = self.shards.gather(self.shards.run("subsample", None,
                                                        init.sub_key(key, 1)))
        X = (init.merge_subsamples(candidates) - mean) / sd
        centres = init.kmeans(X, K, rng)
        scores = (self.shards.total("match_scores", None, states, mean, sd, centres)
                  if init.known_families(self.p) else None)
        order = init.cluster_order(self.p, states, centres, scores)
        return self._parts(*self.shards.run_split("posterior", None, K, key,
                                                  (mean, sd, centres, order)))


__all__ = ["Parts", "ShardWorker", "Shards", "ShardedEngine", "renormalise", "tree_sum"]
