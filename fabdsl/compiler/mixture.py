"""Mixture families: a component index nested inside each hidden state (spec §4b).

The reward weight is an exponent on the mixture density, pi_k(a)^w with
pi_k(a) = sum_j c_kj f(a | theta_kj), so the inner variational bound is
w * sum_j r_j (log c_kj f_kj - log r_j) and the responsibilities are not tempered:

    r_{n,k,j}  propto  c_kj f(a_n | theta_kj) exp(-D_c / (2 W_kj-bar))

with W_kj = sum w q r the component's weighted occupancy, penalised (D_c / 2) log W_kj.
The mixture weights of a state are a simplex of J_k - 1 free parameters, penalised by the
engine with the state's W_k. Components are slots of a fixed (K, J_max) array; an
``active`` mask says which survive shrinkage and moves.
"""

from __future__ import annotations

import itertools

import numpy as np
import sympy as sp

from ..engine.criterion import fab_slope, log_count, support_floor
from ..engine.problem import Emission
from ..errors import FabdslError
from ..language.structured import Mixture
from ..reductions import column_sums
from .emissions import ObservedRows
from .family import CompiledFamily

J_SYMBOL = sp.Symbol("J_k", integer=True, positive=True)
PREFIX = "component."


class CompiledMixture:
    """A `Mixture` declaration compiled: the component family and the mixture's counts."""

    kind = "mixture"

    def __init__(self, decl: Mixture, variable, state: sp.Symbol, where: str):
        self.family = decl
        self.variable = variable
        self.role = variable.role
        self.where = where
        self.component = CompiledFamily(decl.component, variable, state, f"{where} component")
        self.J = decl.max_components
        self.D_component = int(self.component.count)
        self.count = J_SYMBOL * self.component.count + J_SYMBOL - 1

    @property
    def mstep_kind(self) -> str:
        return f"EM over components; each component: {self.component.mstep_kind}"

    def describe_count(self) -> str:
        return (f"{self.count} for J_k components (each component {self.D_component}, "
                f"penalised with its own weighted occupancy W_kj; the J_k - 1 weights with W_k)")

    def describe_lines(self) -> list[str]:
        c = self.component
        return [f"  component log-density: {c.expr}",
                f"  at most {self.J} components per state",
                f"  free parameters per state: {self.describe_count()}",
                f"  M-step: {self.mstep_kind}"]

    def check_fixed(self, values: np.ndarray) -> None:
        self.component.check_fixed(values)

    def bind(self, x: np.ndarray, mask: np.ndarray, weighted: bool, data) -> MixtureEmission:
        return MixtureEmission(self, x, mask, weighted)

    # ---- densities -------------------------------------------------------------------------
    # Inner arrays are (J, N, K): reductions over the component then run over whole
    # contiguous slices. Component parameters are stored (K, J, ...) and handed to the
    # component family flattened component-major, as J * K pseudo-states.
    def flat(self, params: dict) -> dict:
        """Component parameters as (J * K, ...) pseudo-states, component-major."""
        return {n: np.swapaxes(v, 0, 1).reshape(-1, *v.shape[2:])
                for n, v in _component_params(params).items()}

    def component_logs(self, x: np.ndarray, values: np.ndarray, params: dict) -> np.ndarray:
        """log f(x_n | theta_kj) as (J, N, K) for data x (N, width)."""
        J, K = params["weights"].shape[1], len(values)
        flat = self.component.log_density(x, np.tile(values, J), self.flat(params))
        return np.ascontiguousarray(flat.reshape(-1, J, K).transpose(1, 0, 2))

    def log_density(self, x: np.ndarray, values: np.ndarray, params: dict) -> np.ndarray:
        """log sum_j c_kj f(x_n | theta_kj) as (N, K)."""
        with np.errstate(divide="ignore"):
            log_c = np.log(params["weights"]).T[:, None, :]
        active = (params["active"] > 0).T[:, None, :]
        return logsumexp(np.where(active, self.component_logs(x, values, params) + log_c,
                                  -np.inf))

    # ---- parameters as JSON ------------------------------------------------------------
    def state_to_json(self, params: dict, k: int) -> dict:
        """{"weights": [...], "components": [{...}, ...]} of the active components."""
        active = np.flatnonzero(params["active"][k] > 0)
        comp = _component_params(params)
        rows = [self.component.state_to_json({n: v[k] for n, v in comp.items()}, j)
                for j in active]
        return {"weights": [float(params["weights"][k, j]) for j in active], "components": rows}

    def complexity(self, params: dict, k: int) -> dict:
        """What the search chose for state k: its number of components."""
        return {"components": int(np.sum(params["active"][k] > 0))}

    def state_from_json(self, entries: list[dict], role: str, values, source: str) -> dict:
        K = len(entries)
        J = max(len(e.get("components", [])) for e in entries)
        if J < 1:
            raise FabdslError(f"{source}: the {role} mixture needs 'components' per state")
        weights = np.zeros((K, J))
        active = np.zeros((K, J))
        comp_rows = []
        for k, e in enumerate(entries):
            comps, wts = e.get("components"), e.get("weights")
            if not isinstance(comps, list) or not isinstance(wts, list) \
                    or len(comps) != len(wts) or not comps:
                raise FabdslError(
                    f"{source}: state {k} (value {values[k]:g}) needs {role} 'weights' and "
                    f"'components' lists of the same, non-zero length"
                )
            wts = np.asarray(wts, dtype=float)
            if np.any(wts < 0) or not np.isclose(wts.sum(), 1.0, atol=1e-6):
                raise FabdslError(
                    f"{source}: state {k} {role} mixture 'weights' must be non-negative and "
                    f"sum to 1, got {wts.tolist()}"
                )
            weights[k, : len(wts)] = wts
            active[k, : len(wts)] = 1.0
            comp_rows.append(comps + [comps[0]] * (J - len(comps)))  # padding slots: inactive
        flat_rows = [row for rows in comp_rows for row in rows]
        flat_values = np.repeat(values, J)
        comp = self.component.state_from_json(flat_rows, role, flat_values, source)
        out = {"weights": weights, "active": active, "occupancy": weights.copy()}
        for name, arr in comp.items():
            out[PREFIX + name] = arr.reshape(K, J, *arr.shape[1:])
        return out

    def sample(self, rng: np.random.Generator, values: np.ndarray, rows: dict,
               context=None) -> np.ndarray:
        """One draw per row: pick a component by the weights, then draw from it."""
        probs = rows["weights"] * (rows["active"] > 0)
        probs = probs / probs.sum(axis=1, keepdims=True)
        u = rng.random(len(values))
        j = np.minimum((u[:, None] > np.cumsum(probs, axis=1)).sum(axis=1), probs.shape[1] - 1)
        idx = np.arange(len(values))
        comp = {n: v[idx, j] for n, v in _component_params(rows).items()}
        return self.component.sample(rng, values, comp)


def _live(source) -> np.ndarray:
    """(J * K,) the active pseudo-states j * K + k of an M-step source."""
    return source[-1].T.reshape(-1)


def _component_params(params: dict) -> dict:
    return {n[len(PREFIX):]: v for n, v in params.items() if n.startswith(PREFIX)}


class _Inner:
    """One parameter set's component log-densities on the emission's rows, and the inner
    posteriors computed from them (by tilt and active set): what an iteration asks for
    up to four times (E-step, M-step, criterion, moves) is computed once.

    Arrays are (J, K, N): the component first, so that reductions over it run over whole
    contiguous (K, N) slices, and each (k, n) row of the data last. Only the active slots
    of the parameters are evaluated (every active set asked of them is a subset: shrinkage
    and moves only remove components); the others hold 0 and are never read."""

    def __init__(self, logs: np.ndarray, finite: bool):
        self.logs = logs  # log f(x_n | theta_kj)
        self.finite = finite  # over the active slots
        self.posteriors: dict = {}


class _Posterior:
    """The inner posterior of one tilt and active set: log sum_j (the E-step's term),
    r_j and sum_j r_j log r_j, each per (k, n); `live` lists each state's active
    components."""

    def __init__(self, lse: np.ndarray, r: np.ndarray, neg_entropy: np.ndarray,
                 live: list):
        self.lse, self.r, self.neg_entropy, self.live = lse, r, neg_entropy, live


def _rows(arr: np.ndarray, jj: np.ndarray, k: int) -> np.ndarray:
    """arr[jj, k] of a (J, K, ...) array: a view where jj is a run of components."""
    if len(jj) and jj[-1] - jj[0] + 1 == len(jj):
        return arr[jj[0] : jj[-1] + 1, k]
    return arr[jj, k]


class MixtureEmission(ObservedRows, Emission):
    """A mixture family on its data column: the engine's nested-emission hooks.

    The M-step is `solve` on sums of `partial` over the rows, each part computing the
    inner posterior (component responsibilities) of its own rows from the previous
    parameters, so the same code fits data in one piece (`mstep`) and in shards."""

    nested = True
    distributable = True

    def __init__(self, compiled: CompiledMixture, x: np.ndarray, mask: np.ndarray,
                 weighted: bool):
        self.compiled = compiled
        self.comp = compiled.component
        self.J = compiled.J
        self.min_weight = compiled.family.min_weight
        self.D = float(compiled.D_component)
        self.role = compiled.role
        self.weighted = weighted
        self.observed = mask & ~np.isnan(x).any(axis=-1)
        self._all = bool(self.observed.all())
        self.x = x[self.observed]
        spread = np.nanstd(self.x, axis=0) if self.x.size else np.ones(x.shape[-1])
        self.floor = 1e-3 * np.where(spread > 0, spread, 1.0)
        # the rows sorted by the first data entry: the initial components' quantiles
        self._order = np.argsort(self.x[:, 0], kind="stable")
        self._sorted = self.x[self._order, 0]
        self._records: list = []  # [(params, values key, _Inner)], newest first
        self._cumulative = (None, None)  # (weights, their cumulative sums in sorted order)
        self._component_weights = (None, None, None)  # (weights, source key, (JK, N))

    # ---- shapes --------------------------------------------------------------------------
    def n_free(self) -> int:
        return int(self.J * self.D + self.J - 1)

    def state_dims(self, params: dict, K: int) -> np.ndarray:
        return np.sum(params["active"] > 0, axis=1) - 1.0

    def rows(self, weights: np.ndarray) -> np.ndarray:
        """(N, K) weights of the observed rows of an (n, T, K) array (a view if all are)."""
        return weights.reshape(-1, weights.shape[-1]) if self._all else weights[self.observed]

    def support_dims(self, params: dict, K: int) -> np.ndarray:
        """The count whose support floor a state's W_k must reach: its simplex, J_k - 1,
        and one component's D_c. Each further component has its own floor (`solve`), so
        a state is removed only when even its largest component is unsupported."""
        return np.sum(params["active"] > 0, axis=1) - 1.0 + self.D

    def _scatter(self, kn: np.ndarray) -> np.ndarray:
        """(n, T, K) from per-row values (K, N), zero on steps not observed."""
        n, T = self.observed.shape
        if self._all:
            return np.ascontiguousarray(kn.T).reshape(n, T, kn.shape[0])
        out = np.zeros((n, T, kn.shape[0]))
        out[self.observed] = kn.T
        return out

    # ---- the inner posterior ---------------------------------------------------------------
    def _record(self, params: dict, values: np.ndarray) -> _Inner:
        """The component log-densities at `params`, computed once per parameter dict (the
        last few are kept, keyed by the dict itself: parameters are never changed in place).
        Only the active slots are evaluated: an inactive slot is never read."""
        key = values.tobytes()
        for ref, k, rec in self._records:
            if ref is params and k == key:
                return rec
        J, K = params["weights"].shape[1], len(values)
        live = (params["active"] > 0).T.reshape(-1)  # pseudo-states j * K + k
        flat = self.compiled.flat(params)
        tiled = np.tile(values, J)
        if not live.all():
            flat = {n: v[live] for n, v in flat.items()}
            tiled = tiled[live]
        found = self.comp.log_density(self.x, tiled, flat)  # (N, live pseudo-states)
        if live.all():
            logs = np.ascontiguousarray(found.T).reshape(J, K, len(self.x))
        else:
            logs = np.zeros((J * K, len(self.x)))
            logs[live] = found.T
            logs = logs.reshape(J, K, len(self.x))
        rec = _Inner(logs, bool(np.isfinite(found).all()))
        self._records = [(params, key, rec), *self._records[:2]]
        return rec

    def _posterior(self, params: dict, values: np.ndarray, penalise: bool,
                   active: np.ndarray | None = None) -> _Posterior:
        """r_{n,k,j} propto c_kj f_kj (exp(-D / (2 W_kj-bar)) under FAB) over `active`."""
        rec = self._record(params, values)
        own = params["active"] > 0
        if active is None:
            active = own
        elif np.any(active & ~own):  # the record holds the active slots of `params` only
            raise ValueError("mixture: an inner posterior over slots `params` does not use")
        key = (penalise, active.tobytes())
        post = rec.posteriors.get(key)
        if post is None:
            post = self._tilted(rec, params, penalise, active)
            rec.posteriors = {key: post, **dict(list(rec.posteriors.items())[:1])}
        return post

    def _tilted(self, rec: _Inner, params, penalise: bool, active) -> _Posterior:
        """The posterior state by state over its active components only: an inactive slot
        costs no exp (numpy's exp of -inf costs 3-4 times one of a finite value) and holds r = 0.
        Each sum over the components adds them in slot order, as a sum over all slots with
        zeros in the inactive ones would."""
        with np.errstate(divide="ignore"):
            extra = np.log(params["weights"])
        if penalise:  # the FAB slope D_c / (2 W_kj) of the component's own penalty
            extra = extra - fab_slope(self.D, params["occupancy"])
        finite = rec.finite and bool(np.isfinite(extra[active]).all())
        J, K, N = rec.logs.shape
        r = np.zeros((J, K, N))
        lse, neg_entropy = np.empty((K, N)), np.empty((K, N))
        live = [np.flatnonzero(active[k]) for k in range(K)]
        with np.errstate(divide="ignore", invalid="ignore"):
            for k, jj in enumerate(live):
                if not len(jj):  # no component (never left by shrinkage or moves)
                    lse[k], neg_entropy[k] = -np.inf, 0.0
                    continue
                joint = _rows(rec.logs, jj, k) + extra[k, jj][:, None]
                if finite and len(jj) == 1:  # r = 1: the one component's joint
                    lse[k], r[jj[0], k], neg_entropy[k] = joint[0], 1.0, 0.0
                    continue
                # all finite: the maximum is finite and s >= 1 (its own term is exp(0))
                m = joint.max(axis=0)
                if not finite:
                    m = np.where(np.isfinite(m), m, 0.0)
                joint -= m
                run = jj[-1] - jj[0] + 1 == len(jj)  # r's rows of this state are a view
                rk = np.exp(joint, out=r[jj[0] : jj[-1] + 1, k]) if run else np.exp(joint)
                s = rk.sum(axis=0)
                log_s = np.log(s)
                rk /= s if finite else np.where(s > 0, s, 1.0)
                if not run:
                    r[jj, k] = rk
                np.add(log_s, m, out=lse[k])
                # sum_j r_j log r_j = sum_j r_j (joint_j - m) - log s, as sum_j r_j = 1
                if finite:
                    np.einsum("jn,jn->n", rk, joint, out=neg_entropy[k])
                    neg_entropy[k] -= log_s
                else:
                    neg_entropy[k] = np.where(rk > 0, rk * (joint - log_s), 0.0).sum(axis=0)
        return _Posterior(lse, r, neg_entropy, live)

    def responsibilities(self, params, values, penalise: bool, active=None) -> np.ndarray:
        """(J, N, K) posterior of the component within each state (tilted under FAB)."""
        return self._posterior(params, values, penalise, active).r.transpose(0, 2, 1)

    # ---- densities -------------------------------------------------------------------------
    def log_density(self, params, values) -> np.ndarray:
        return self._scatter(self._posterior(params, values, False).lse)

    def estep_log_density(self, params, values, penalise: bool) -> np.ndarray:
        return self._scatter(self._posterior(params, values, penalise).lse)

    def bound_log_density(self, params, previous, values, penalise: bool) -> np.ndarray:
        """sum_j r_j (log c_kj f_kj - log r_j) at `params`, r from the E-step of `previous`."""
        post = self._posterior(previous, values, penalise, params["active"] > 0)
        rec = self._record(params, values)
        with np.errstate(divide="ignore"):
            log_c = np.log(params["weights"])
        r = post.r
        K, N = post.lse.shape
        terms = np.empty((K, N))
        if rec.finite and np.isfinite(log_c[params["active"] > 0]).all():
            for k, jj in enumerate(post.live):  # the active slots: r = 0 in the others
                rk = _rows(r, jj, k)
                terms[k] = (np.einsum("jn,jn->n", rk, _rows(rec.logs, jj, k))
                            + np.einsum("jn,j->n", rk, log_c[k, jj]))
        else:
            with np.errstate(invalid="ignore"):
                for k, jj in enumerate(post.live):
                    rk = _rows(r, jj, k)
                    lj = _rows(rec.logs, jj, k) + log_c[k, jj][:, None]
                    terms[k] = np.where(rk > 0, rk * lj, 0.0).sum(axis=0)
        return self._scatter(terms - post.neg_entropy)

    def inner_penalty(self, params) -> float:
        # log W_kj, 0 below one step (engine/criterion.py's log_count): a component that
        # explains less than a step is not penalised by a negative amount, which would
        # raise the criterion above the log-likelihood
        active = params["active"] > 0
        return float(0.5 * self.D * np.sum(log_count(params["occupancy"])[active]))

    # ---- M-step: sums over the rows, then the solve -------------------------------------------
    def mstep(self, weights, values, previous, penalise: bool = True,
              shrink: float = 0.0) -> dict:
        return self.solve(LocalSums(self, weights, values), values, previous, self.floor,
                          penalise=penalise, shrink=shrink)

    def solve(self, reduce, values, previous, floor, penalise: bool = True,
              shrink: float = 0.0) -> dict:
        """The M-step from ``reduce(name, *args)``, the sums of `partial` over all parts.

        `previous` (the parameters of the E-step just run) gives the inner posterior; None
        starts from soft assignments to centres at each state's weighted quantiles.
        Components whose weighted occupancy is below `shrink` times the total weight, or
        whose share of their state is below `min_weight`, are removed first."""
        K = len(values)
        if previous is None:
            active = np.ones((K, self.J), dtype=bool)
            source = ("start", *self._start(reduce, K), active)
        else:
            active = previous["active"] > 0
            source = ("params", previous, penalise, active)
        occ, total = reduce("occupancy", source)
        if shrink > 0:
            within = occ / np.maximum(np.sum(occ * active, axis=1, keepdims=True), 1e-300)
            # the support floor one level down (engine/criterion.py): a component needs a
            # weighted occupancy of at least support_floor(its D free parameters)
            small = active & ((occ < shrink * max(total, 1e-300))
                              | (occ < support_floor(self.D)) | (within < self.min_weight))
            small[np.arange(K), np.argmax(np.where(active, occ, -1), axis=1)] = False
            if small.any():
                active = active & ~small
                source = (*source[:-1], active)
                occ, _ = reduce("occupancy", source)
        occ = np.where(active, occ, 0.0)
        sums = occ.sum(axis=1, keepdims=True)
        mix = np.where(sums > 0, occ / np.where(sums > 0, sums, 1.0),
                       active / active.sum(axis=1, keepdims=True))

        def inner(name, *args):
            return reduce("component", source, name, *args)

        # the component family fits the active pseudo-states only (`partial` sums theirs);
        # an inactive slot keeps its parameters
        keep = active.T.reshape(-1)
        if previous is None:
            found = self.comp._moment_start(inner("moments"), floor)
            # a slot removed at the start has no weight: its moments are zero
            width = self.comp.width
            zero = np.zeros(len(keep))
            prev_flat = self.comp._moment_start(
                (zero, np.zeros((len(keep), width)), np.zeros((len(keep), width))), floor)
            for name, arr in found.items():
                prev_flat[name][keep] = arr
            prev = found
        else:
            prev_flat = self.compiled.flat(previous)
            prev = {name: arr[keep] for name, arr in prev_flat.items()}
        fitted = self.comp.solve(inner, np.tile(values, self.J)[keep], prev, floor)
        out = {"weights": mix, "active": active.astype(float), "occupancy": occ}
        for name, arr in fitted.items():
            full = np.array(prev_flat[name], dtype=float)  # inactive: unchanged
            full[keep] = arr
            out[PREFIX + name] = self._unflat(full, K)
        return out

    def _unflat(self, arr: np.ndarray, K: int) -> np.ndarray:
        return np.swapaxes(arr.reshape(self.J, K, *arr.shape[1:]), 0, 1)

    def partial(self, weights, values, name: str, *args):
        """This part's contribution to the sum `solve` (or `moves_from`) asks for.

        ``occupancy`` (source): (W_kj, sum of all weights); ``component`` (source, name,
        *args): the component family's sum `name` with weights w r_j per pseudo-state
        j * K + k; ``below`` (thresholds (K, L)): weight and count of rows at or below
        each threshold (the start's quantiles); ``pair gaps`` (params): each state's
        component pairs' sum w (r_1 + r_2) |log f_1 - log f_2| and its weight;
        ``merged`` (params, k, j1, j2, name, *args): the component sum `name` with
        weights w (r_1 + r_2) of state k. A source is ("params", previous, penalise,
        active) or ("start", centres, widths, active): where r comes from."""
        w = self.rows(weights)
        if name == "occupancy":  # from the pseudo-states' weights the refit reads next
            source = args[0]
            comp_w = self._weights_of(weights, w, values, source)
            occ = np.zeros(source[-1].size)
            occ[_live(source)] = comp_w @ np.ones(len(self.x))
            return occ.reshape(self.J, -1).T, float(column_sums(w).sum())
        if name == "component":
            source, inner_name, *rest = args
            comp_w = self._weights_of(weights, w, values, source)
            return self.comp.partial(inner_name, self.x, comp_w.T,
                                     np.tile(values, self.J)[_live(source)], *rest)
        if name == "below":
            return self._below(weights, w, args[0])
        if name == "pair gaps":
            return self._pair_sums(w, values, args[0])
        if name == "merged":
            params, k, j1, j2, inner_name, *rest = args
            r = self._posterior(params, values, True).r
            mass = (w[:, k] * (r[j1, k] + r[j2, k]))[:, None]
            return self.comp.partial(inner_name, self.x, mass, values[k : k + 1], *rest)
        raise ValueError(f"mixture M-step: unknown sum {name!r}")

    def _inner(self, values, source) -> np.ndarray:
        """(J, K, N) responsibilities of this part's rows from a `solve` source."""
        if source[0] == "params":
            _, previous, penalise, active = source
            return self._posterior(previous, values, penalise, active).r
        _, centres, widths, active = source
        return self._start_responsibilities(centres, widths, active)

    def _weights_of(self, weights, w, values, source) -> np.ndarray:
        """(pseudo-states, N) weights w r of each active pseudo-state j * K + k of the
        source (in that order), kept for the solve's next sum."""
        held, key, value = self._component_weights
        if held is weights and key is source:
            return value
        r = self._inner(values, source)
        live = _live(source)
        # the shape spelled out: a part with no observed row (N = 0) cannot infer a -1
        shape = (r.shape[0] * r.shape[1], len(self.x))
        if live.all():
            value = (r * w.T[None]).reshape(shape)
        else:
            value = r.reshape(shape)[live] * w.T[np.flatnonzero(live) % r.shape[1]]
        self._component_weights = (weights, source, value)
        return value

    # ---- the start: components at weighted quantiles --------------------------------------
    def _start(self, reduce, K: int) -> tuple[np.ndarray, np.ndarray]:
        """(centres (K, J), widths (K,)): J centres at each state's weighted quantiles of
        the first data entry, as order statistics found from sums of the parts.

        A centre is the smallest data value whose cumulative weight reaches its level
        (the smallest order statistic of that rank where a state has no weight at all);
        it is found by bisection on the bits of the float, 64 rounds of `below` sums of
        every state and level at once, and is the data value itself, not an
        approximation. The range of the data comes the same way."""
        J = self.J
        if J == 1:  # one component takes every row
            return np.zeros((K, 1)), np.ones(K)
        inf = np.full((K, 1), np.inf)
        total, count = reduce("below", inf)
        total, N = total[:, 0], int(count[0, 0])
        if N == 0:  # no observed row in any part: nothing to place the centres at
            return np.zeros((K, J)), np.ones(K)
        levels = (np.arange(J) + 0.5) / J
        # per state and target: the J levels, then the data's minimum and maximum
        by_count = np.zeros((K, J + 2), dtype=bool)
        by_count[:, J:] = True
        by_count[total <= 0, :J] = True
        level = np.broadcast_to(np.concatenate([levels, [0.0, 0.0]]), (K, J + 2))
        ranks = np.searchsorted(np.linspace(0, 1, max(N, 1)), levels) + 1.0
        need = np.broadcast_to(np.concatenate([np.minimum(ranks, N), [1.0, N]]), (K, J + 2))
        lo = np.full((K, J + 2), _ordered(-np.inf))
        hi = np.full((K, J + 2), _ordered(np.inf))
        tot = np.where(total > 0, total, 1.0)[:, None]
        while np.any(hi - lo > 1):
            mid = lo + (hi - lo) // np.uint64(2)
            weight, rows = reduce("below", _unordered(mid))
            reached = np.where(by_count, rows >= need, weight / tot >= level)
            hi = np.where(reached, mid, hi)
            lo = np.where(reached, lo, mid)
        found = _unordered(hi)
        centres = found[:, :J]
        span = found[0, J + 1] - found[0, J]
        widths = np.maximum(np.ptp(centres, axis=1) / J, 1e-3 * (span + 1e-12))
        return centres, widths

    def _below(self, weights, w, thresholds) -> tuple[np.ndarray, np.ndarray]:
        """(K, L) weight and number of this part's rows with first entry <= each
        threshold: cumulative sums in sorted order, kept for the bisection's next round."""
        held, cum = self._cumulative
        if held is not weights:
            cum = np.cumsum(w[self._order], axis=0)
            self._cumulative = (weights, cum)
        K, L = thresholds.shape
        at = np.searchsorted(self._sorted, thresholds, side="right")
        padded = np.concatenate([np.zeros((1, K)), cum]) if len(cum) else np.zeros((1, K))
        weight = padded[at, np.arange(K)[:, None]]
        return weight, at.astype(float)

    def _start_responsibilities(self, centres, widths, active) -> np.ndarray:
        """(J, K, N) soft assignments of the rows to the start's centres."""
        K, N = len(centres), len(self.x)
        if self.J == 1:
            return np.ones((1, K, N))
        z = self.x[:, 0]
        logit = -0.5 * ((z[None, None, :] - centres.T[:, :, None])
                        / widths[None, :, None]) ** 2
        r = np.exp(logit - logsumexp(logit, axis=0, keepdims=True))
        if not active.all():
            r = _renormalise(r * active.T[:, :, None])
        return r

    # ---- moves --------------------------------------------------------------------------------
    def moves(self, params, values, weights) -> list:
        """Per state with two or more components: merge its two closest pairs (their
        responsibilities added, the merged component refitted), and delete its smallest."""
        return self.moves_from(LocalSums(self, weights, values), params, values)

    def moves_from(self, reduce, params, values) -> list:
        """`moves` from the sums of `partial` over all parts: ``pair gaps`` once, then
        ``merged`` for each merge's refit."""
        active = params["active"] > 0
        num, den = reduce("pair gaps", params)
        out = []
        for k, v in enumerate(values):
            live = np.flatnonzero(active[k])
            if len(live) < 2:
                continue
            pairs = sorted((num[k, a, b] / max(den[k, a, b], 1e-300), a, b)
                           for i, a in enumerate(live) for b in live[i + 1:])
            for _, j1, j2 in pairs[:2]:
                out.append((f"merge components {j1 + 1}+{j2 + 1} of state {v:g}",
                            self._merged(reduce, params, values, k, j1, j2)))
            small = live[np.argmin(params["occupancy"][k, live])]
            out.append((f"delete component {small + 1} of state {v:g}",
                        self._deleted(params, k, small)))
        return out

    def _pair_sums(self, w, values, params) -> tuple[np.ndarray, np.ndarray]:
        """(K, J, J) sums over rows of w (r_1 + r_2) |log f_1 - log f_2|, and of w (r_1 + r_2),
        for each pair of active components (upper triangle)."""
        active = params["active"] > 0
        r = self._posterior(params, values, True, active).r
        logs = self._record(params, values).logs
        K, J = active.shape
        num, den = np.zeros((K, J, J)), np.zeros((K, J, J))
        wT = w.T
        for j1, j2 in itertools.combinations(range(J), 2):  # components, not data points
            both = active[:, j1] & active[:, j2]
            if not both.any():
                continue
            mass = wT * (r[j1] + r[j2])
            num[:, j1, j2] = np.einsum("kn,kn->k", mass, np.abs(logs[j1] - logs[j2]))
            den[:, j1, j2] = mass.sum(axis=1)
        return num, den

    def _merged(self, reduce, params, values, k, j1, j2) -> dict:
        def inner(name, *args):
            return reduce("merged", params, k, j1, j2, name, *args)

        if params["occupancy"][k, j2] > params["occupancy"][k, j1]:
            j1, j2 = j2, j1  # the larger component keeps its slot and starts the refit
        prev = {n: v[k, j1][None] for n, v in _component_params(params).items()}
        fitted = self.comp.solve(inner, values[k : k + 1], prev, self.floor)
        new = {n: v.copy() for n, v in params.items()}
        new["weights"][k, j1] += new["weights"][k, j2]
        new["occupancy"][k, j1] += new["occupancy"][k, j2]
        for key in ("weights", "occupancy", "active"):
            new[key][k, j2] = 0.0
        for name, arr in fitted.items():
            new[PREFIX + name][k, j1] = arr[0]
        return new

    @staticmethod
    def _deleted(params, k, j) -> dict:
        new = {n: v.copy() for n, v in params.items()}
        for key in ("weights", "occupancy", "active"):
            new[key][k, j] = 0.0
        new["weights"][k] /= new["weights"][k].sum()
        return new

class LocalSums:
    """``reduce(name, *args)`` over data held in one piece: the emission's `partial` on
    all its rows. Sharded data sum the same `partial` over their parts."""

    def __init__(self, emission, weights: np.ndarray, values: np.ndarray):
        self.emission, self.weights, self.values = emission, weights, values

    def __call__(self, name: str, *args):
        return self.emission.partial(self.weights, self.values, name, *args)


_SIGN = np.uint64(1 << 63)


def _ordered(v) -> np.ndarray:
    """Float64 as uint64 keys in the floats' order (-inf lowest, +inf highest)."""
    bits = np.asarray(v, dtype=np.float64).view(np.uint64)
    return np.where(bits & _SIGN, ~bits, bits | _SIGN)


def _unordered(key) -> np.ndarray:
    key = np.asarray(key, dtype=np.uint64)
    return np.where(key & _SIGN, key & ~_SIGN, ~key).view(np.float64)


def logsumexp(x: np.ndarray, axis: int = 0, keepdims: bool = False) -> np.ndarray:
    """log sum exp over `axis`, -inf where every entry is -inf (scipy's is 5x slower here)."""
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True)) + m
    return out if keepdims else np.squeeze(out, axis=axis)


def _renormalise(r: np.ndarray) -> np.ndarray:
    total = r.sum(axis=0, keepdims=True)
    return r / np.where(total > 0, total, 1.0)
