"""The per-step work of the FABPS iteration on one part of the data, held in memory.

A `DataPart` is a model bound to some sequences, with the forward-backward kernel chosen
for it. Its methods return either arrays that stay with the part (a posterior, weights,
log-densities: the engine holds them only as opaque handles) or the few sums the
iteration needs (occupancies, transition counts, the M-step's sums). The engine
(`fabdsl.engine.fabps.Engine`) combines the sums of all parts through a placement
(`fabdsl.engine.backend`): one part in this process for data held in one piece, several
in this process or on a Dask cluster for data in shards. Every global quantity is a sum
over the parts, so the fit does not depend on where the data are, up to the order of
additions.

An E-step's part of the posterior is a `PartPosterior`: the (n, T, K) marginals and, for
an emission whose log-density ran inside a fused pass, that pass's sums. Nothing else
travels with a posterior, and nothing about it is kept anywhere else.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..reductions import column_sums, total_dot, weighted_column_sums
from . import fb_compiled, init
from .forward_backward import forward_backward
from .weights import apply_weights, reward_to_go, weight_summary

KERNELS = ("numpy", "compiled", "fused")
KEEP_ENTRIES = 2**22  # the largest w q (n, T, K) a part keeps between an M-step's sums


@dataclass
class PartPosterior:
    """One part's posterior marginals q (n, T, K), and the sums of the fused pass that made
    them, one entry per emission (None where the emission's log-density was read from an
    array)."""

    q: np.ndarray
    passes: tuple | None = None


def fused_emissions(kernel: str, n_emissions: int) -> tuple[bool, ...]:
    """Which emissions the fused pass evaluates: under the fused kernel, all of them
    (`fabdsl.engine.backend.fusable` has checked that each can be)."""
    return (kernel == "fused",) * n_emissions


def _q(post) -> np.ndarray:
    return post.q if isinstance(post, PartPosterior) else post


class DataPart:
    """One part of the data and the per-step work on it.

    Parameters
    ----------
    problem
        The model bound to this part's sequences (`fabdsl.engine.problem.Problem`).
    kernel
        ``numpy``, ``compiled`` (the numba kernel on precomputed log-densities) or
        ``fused`` (every emission's log-density and M-step statistics inside the pass);
        the engine's `fabdsl.engine.backend.choose_kernel` decides.
    first_sequence
        Index of the part's first sequence in the whole data set (for the seeded initial
        posterior and for messages).
    """

    def __init__(self, problem, kernel: str, first_sequence: int = 0):
        if kernel not in KERNELS:
            raise ValueError(f"kernel {kernel!r}: expected one of {KERNELS}")
        self.p = problem
        self.kernel = kernel
        self.first_sequence = first_sequence
        self.mask = problem.mask
        self.fused = fused_emissions(kernel, len(problem.emissions))
        # the penalty terms' coefficients that never change (`_fixed`), found once
        self._fixed_terms: list = [None] * (len(problem.emissions) + 1)
        # the last posterior's reward-to-go (a weight refresh asks for it twice: the
        # summary, then the weights) and the last weighted posterior w q an M-step's
        # sums read (each of its sums asks again); keyed by the arrays themselves, which
        # are never changed in place
        self._to_go = (None, None, None)  # (q, states, reward-to-go)
        self._weighted = (None, None, None)  # (q, w, w q)

    # ---- facts about the part ------------------------------------------------------------
    def facts(self) -> dict:
        data = self.p.data
        return {"n_sequences": int(data.n_sequences), "n_steps": int(self.mask.sum()),
                "max_length": int(data.max_length), "source": data.source,
                "has_rewards": data.rewards is not None}

    def head(self):
        """The part's first sequence: data for a coordinator's template."""
        return self.p.data.sequences(np.arange(1), "first sequence")

    def global_groups(self, K: int) -> list:
        shared = [g for e in self.p.emissions for g in e.global_groups(K)]
        return shared + self.p.transition.global_groups(K) + self.p.initial.global_groups(K)

    def column_sums(self, i: int):
        return self.p.emissions[i].column_sums()

    def column_spread(self, i: int, mean):
        return self.p.emissions[i].column_spread(mean)

    # ---- the initial posterior -----------------------------------------------------------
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

    # ---- weights -------------------------------------------------------------------------
    def reward_to_go(self, q, states) -> np.ndarray:
        held, held_states, value = self._to_go
        q = _q(q)
        if held is q and np.array_equal(held_states, states):
            return value
        p = self.p
        value = reward_to_go(p.step_rewards(p.values[states], q), self.mask, p.discount)
        self._to_go = (q, np.array(states), value)
        return value

    def weight_summary(self, q, states):
        opts = self.p.weight_options
        return weight_summary(self.reward_to_go(q, states), self.mask, opts.transform,
                              opts.tau, self.p.data.source, self.first_sequence)

    def weights(self, q, states, constants, dims):
        """The weights, and the penalty terms' occupancies of q under them (which the next
        E-step's FAB factors need: one trip to the parts fewer)."""
        opts = self.p.weight_options
        w = apply_weights(self.reward_to_go(q, states), self.mask, opts.transform,
                          opts.normalise, opts.tau, constants)
        return w, self.occupancies(q, w, dims)

    def unit_weights(self):
        return self.mask.astype(float)

    # ---- penalties -----------------------------------------------------------------------
    def coefficients(self, w, n_terms: int) -> list[np.ndarray]:
        """(n, T) coefficient of each penalty term: the steps it explains and how they count
        (1 for an observation family, w for a policy, [t < T_i - 1] for the transition)."""
        coefs = [e.observed * w if e.weighted else self._fixed(i)[0]
                 for i, e in enumerate(self.p.emissions)]
        if n_terms > len(coefs):  # the transition rows: steps that depart a state
            coefs.append(self._fixed(len(coefs))[0])
        return coefs[:n_terms]

    def _fixed(self, i: int) -> tuple[np.ndarray, int | None]:
        """Term i's coefficient when it never changes (an unweighted emission's observed
        steps; for i = the number of emissions, the transition's departing steps), and P
        if it is 1 on the steps t < P of every row and 0 beyond (else None, see `_tilt`).
        Found once per part."""
        if self._fixed_terms[i] is None:
            if i < len(self.p.emissions):
                coef = self.p.emissions[i].observed.astype(float)
            else:
                T = self.mask.shape[1]
                coef = (np.arange(T)[None, :] < (self.p.lengths - 1)[:, None]).astype(float)
            T = coef.shape[1]
            prefix = next((P for P in (T, T - 1) if P >= 0 and np.all(coef[:, :P] == 1.0)
                           and np.all(coef[:, P:] == 0.0)), None)
            self._fixed_terms[i] = (coef, prefix)
        return self._fixed_terms[i]

    def occupancies(self, q, w, dims: list) -> list[np.ndarray]:
        """(K,) sum of coef q for each penalty term whose D `dims` has a positive entry;
        zeros for a term without parameters, which neither penalises nor tilts."""
        q = _q(q)
        return [weighted_column_sums(c, q) if np.any(D > 0) else np.zeros(q.shape[-1])
                for c, D in zip(self.coefficients(w, len(dims)), dims, strict=True)]

    # ---- log-densities -------------------------------------------------------------------
    def logs(self, states, params, penalise: bool = False, exact: bool = True) -> list:
        """Each emission's (n, T, K) log-density at `params`; with ``exact=False`` the
        E-step's term (a nested family's inner FAB factors folded in when `penalise`), and
        None for an emission the fused pass evaluates itself."""
        values = self.p.values[states]
        out = []
        for e, pe, fused in zip(self.p.emissions, params["emissions"], self.fused,
                                strict=True):
            if not exact and fused:
                out.append(None)
            elif not exact and e.nested:
                out.append(e.estep_log_density(pe, values, penalise))
            else:
                out.append(e.log_density(pe, values))
        return out

    def bound_logs(self, states, params, previous, penalise: bool) -> list:
        """Each emission's criterion term at `params`, with the inner posterior of the E-step
        that `previous` ran (nested families); the log-density otherwise (None where a
        fused pass gives the term from its sums)."""
        values = self.p.values[states]
        return [None if fused else
                e.bound_log_density(pe, pp, values, penalise) if e.nested else
                e.log_density(pe, values)
                for e, pe, pp, fused in zip(self.p.emissions, params["emissions"],
                                            previous["emissions"], self.fused, strict=True)]

    def combine(self, logs, w, writable: bool = False) -> np.ndarray:
        """log p*(o, a | k) per step: the policy term carries the weight as exponent.

        A lone unweighted term is returned as it is unless `writable` (callers never write
        into it otherwise): on long data every (n, T, K) array not made is memory not held.
        """
        total, owned = None, False
        for e, lg in zip(self.p.emissions, logs, strict=True):
            term = _times_steps(lg, w) if e.weighted else lg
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

    def dot(self, q, logs, w) -> float:
        """sum q log p* over the emissions with a log-density array, term by term: the
        combined (n, T, K) array is never made."""
        q = _q(q)
        # per step first, then weighted: a third faster than einsum's three-operand loop
        return float(sum(np.einsum("ntk,ntk->nt", q, lg).ravel() @ w.ravel() if e.weighted
                         else total_dot(q, lg)
                         for e, lg in zip(self.p.emissions, logs, strict=True)
                         if lg is not None))

    # ---- the E-step ----------------------------------------------------------------------
    def estep(self, logs, w, states, params, terms, asks, centres):
        """Forward-backward on the FAB-tilted chain of this part.

        `terms` is [(label, D (K,), scale (K,))] of the penalty terms whose factor tilts
        the emission, `asks` per emission the (name, *args) of the sum its M-step asks for
        first (or None), `centres` per emission where a fused pass centres its statistics
        (the same for every part, so that the parts' statistics add up).
        Returns the part's posterior and its sums: the transition statistics, sum q log e
        (the tilted emission), sum log Z, the first steps' and the occupancies, and the sums
        `asks` named.
        """
        values = self.p.values[states]
        K = len(states)
        trans, tp = self.p.transition, params["transition"]
        stats = trans.new_stats(K)
        log_p0 = self.p.initial.log_probs(params["initial"])
        if any(self.fused):
            post, sums = self._fused_estep(values, params, w, log_p0, terms, centres)
            trans.accumulate_counts(stats, sums.pop("counts"))
        else:
            log_e = self._tilted_log_star(logs, w, terms)
            if self.kernel == "compiled":
                A, index = trans.indexed(tp, values)
                q, log_z, counts = fb_compiled.forward_backward_indexed(
                    log_e, log_p0, A, index, self.p.lengths)
                trans.accumulate_counts(stats, counts)
            else:
                q, log_z = forward_backward(
                    log_e, log_p0, lambda t0, t1: trans.matrices(tp, values, t0, t1),
                    self.p.lengths, lambda t0, t1, xi: trans.accumulate(stats, t0, t1, xi))
            post = PartPosterior(q)
            sums = {"dot": total_dot(q, log_e), "log_z": float(np.sum(log_z)),
                    "first": q[:, 0].sum(axis=0), "passes": None}
        sums["stats"] = stats
        sums["occupancy"] = column_sums(post.q)
        # the sum each emission's M-step asks for first, while q is at hand: one trip fewer
        sums["ahead"] = [None if ask is None else self.partial(post, w, i, values, *ask)
                         for i, ask in enumerate(asks)]
        return post, sums

    def _tilted_log_star(self, logs, w, terms) -> np.ndarray:
        """log p* plus the FAB factors of `terms`: the E-step's emission term, written in
        one array."""
        tilts = [(i, scale) for i, (_label, D, scale) in enumerate(terms) if np.any(D > 0)]
        if not tilts:
            return self.combine(logs, w)
        log_e = self.combine(logs, w, writable=True)
        coefs = self.coefficients(w, len(terms))
        emissions = self.p.emissions
        for i, scale in tilts:
            weighted = i < len(emissions) and emissions[i].weighted
            self._tilt(log_e, coefs[i], scale, None if weighted else self._fixed(i)[1])
        return log_e

    @staticmethod
    def _tilt(log_e: np.ndarray, coef: np.ndarray, scale: np.ndarray,
              prefix: int | None) -> None:
        """log_e -= coef[..., None] * scale, in place, with the same bits; `prefix` P if
        coef is 1 on each row's steps t < P and 0 beyond (`_fixed`), else None.

        numpy broadcasts an (n, T, 1) by (K,) product with its inner loop over the K
        states (110 us at 400 x 30 x 8). A coefficient that is 1 on each row's first
        steps and 0 beyond (an observation family's on fully observed data, the
        transition's on sequences of full length) subtracts a tiled scale from each row's
        run of steps instead (24 us); any other one (a policy's weights) forms the product
        state-major, with the inner loop over the steps (62 us)."""
        if not log_e.flags.c_contiguous:  # its reshapes below would be copies
            log_e -= coef[..., None] * scale
            return
        n, T, K = log_e.shape
        if prefix is not None:
            if prefix:
                rows = log_e.reshape(n, T * K)[:, : prefix * K]  # a view: written in place
                rows -= np.tile(scale, prefix)
            return
        product = np.multiply.outer(scale, coef.reshape(-1))  # (K, n T): long inner loop
        flat = log_e.reshape(n * T, K)
        flat -= product.T

    def _fused_estep(self, values, params, w, log_p0, terms, centres):
        """The E-step of a part whose emissions are all evaluated inside the fused pass."""
        from .fb_fused import FusedEmission, FusedPass, fused_passes

        emissions = self.p.emissions
        # the terms are the emissions' in order, then the transition's (if it has one)
        tilts = [-scale if np.any(D > 0) else None for _label, D, scale in terms]
        tilts += [None] * (len(emissions) + 1 - len(tilts))
        passes = [FusedEmission(**e.fused_kernel(pe, values, c), log_term=tilt,
                                weighted=e.weighted)
                  for e, pe, c, tilt in zip(emissions, params["emissions"], centres,
                                            tilts[:len(emissions)], strict=True)]
        A, index = self.p.transition.indexed(params["transition"], values)
        results = fused_passes(passes, self.p.lengths, log_p0, A, index,
                               weights=w if any(e.weighted for e in emissions) else None,
                               depart_term=tilts[len(emissions)], return_q=True)
        fused = tuple(FusedPass(r, c) for r, c in zip(results, centres, strict=True))
        first = results[0]
        sums = {"dot": first.expected, "log_z": float(np.sum(first.log_z)),
                "first": first.first, "counts": first.counts,
                "passes": tuple(f.without_posterior() for f in fused)}
        return PartPosterior(first.q, fused), sums

    # ---- the M-step's sums ---------------------------------------------------------------
    def partial(self, q, w, i: int, values, name: str, *args):
        """This part's contribution to the sum emission i's M-step asks for by `name`."""
        e = self.p.emissions[i]
        passes = q.passes if isinstance(q, PartPosterior) else None
        if passes is not None and passes[i] is not None:
            return e.fused_partial(passes[i], name, *args)
        q = _q(q)
        return e.partial(self._weighted_q(q, w) if e.weighted else q, values, name, *args)

    def _weighted_q(self, q: np.ndarray, w: np.ndarray) -> np.ndarray:
        """w q (n, T, K), the same array for each sum of one M-step (a family may keep
        what it derives from it, by identity, for the next sum)."""
        held_q, held_w, value = self._weighted
        if held_q is not q or held_w is not w:
            value = _times_steps(q, w)
            # kept while small: on long data the product outlives the M-step into the next
            # E-step, memory a fit's peak would pay for
            self._weighted = (q, w, value) if value.size <= KEEP_ENTRIES else (None,) * 3
        return value

    # ---- posteriors in restriction, moves and starts -------------------------------------
    def _sums(self, q) -> dict:
        return {"occupancy": column_sums(q), "first": q[:, 0].sum(axis=0)}

    def restrict(self, q, keep):
        """q over the states `keep`, renormalised per step."""
        # fancy indexing on the last axis leaves a transposed layout: keep q C-ordered, so
        # that sums over it run in one order wherever the state travels (see `jobs`)
        q = renormalise(np.ascontiguousarray(_q(q)[..., keep]), self.mask)
        return q, self._sums(q)

    def merge(self, q, k1: int, k2: int, keep):
        """q with state k2's mass given to k1, restricted to `keep` and renormalised."""
        q = _q(q).copy()
        q[..., k1] += q[..., k2]
        q = renormalise(np.ascontiguousarray(q[..., keep]), self.mask)
        return q, self._sums(q)

    def pair_sums(self, q, logs, states, params):
        """`pair_sums` of the emissions' exact log-densities at `params`: the E-step's
        arrays `logs` where they are exact (a plain family's), evaluated here for a nested
        family (whose E-step term holds inner FAB factors) or one a fused pass evaluated."""
        values = self.p.values[states]
        logs = logs if logs is not None else [None] * len(self.p.emissions)
        exact = [lg if lg is not None and not e.nested else e.log_density(pe, values)
                 for e, pe, lg in zip(self.p.emissions, params["emissions"], logs, strict=True)]
        return pair_sums(_q(q), exact)

    def posterior_array(self, q) -> np.ndarray:
        return _q(q)


def _times_steps(a: np.ndarray, w: np.ndarray) -> np.ndarray:
    """a (n, T, K) times w (n, T) per step, a new array: numpy broadcasts w[..., None]
    with its inner loop over the K states (94 us at 400 x 30 x 8); each step's weight
    repeated K times, the product is one flat loop (50 us), with the same bits."""
    if not a.flags.c_contiguous or a.shape[:-1] != w.shape:
        return a * w[..., None]
    return (a.reshape(-1) * np.repeat(w.reshape(-1), a.shape[-1])).reshape(a.shape)


def pair_sums(q: np.ndarray, logs: list) -> tuple[np.ndarray, np.ndarray]:
    """Numerator and denominator of each state pair's gap (the q-weighted mean
    |log f_k1 - log f_k2| over the steps either state uses): sums over steps, so that the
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


def renormalise(q: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Rows of q summing to one over the states kept (uniform where nothing is left)."""
    total = q.sum(axis=-1, keepdims=True)
    K = q.shape[-1]
    out = np.where(total > 1e-300, q / np.where(total > 1e-300, total, 1.0), 1.0 / K)
    return out * mask[..., None]
