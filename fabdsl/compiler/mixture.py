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

import numpy as np
import sympy as sp

from ..engine.criterion import support_floor
from ..engine.problem import Emission
from ..errors import FabdslError
from ..language.structured import Mixture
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


def _component_params(params: dict) -> dict:
    return {n[len(PREFIX):]: v for n, v in params.items() if n.startswith(PREFIX)}


class MixtureEmission(Emission):
    """A mixture family on its data column: the engine's nested-emission hooks."""

    nested = True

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
        self.x = x[self.observed]
        spread = np.nanstd(self.x, axis=0) if self.x.size else np.ones(x.shape[-1])
        self.floor = 1e-3 * np.where(spread > 0, spread, 1.0)
        self._memo = []

    # ---- shapes --------------------------------------------------------------------------
    def n_free(self) -> int:
        return int(self.J * self.D + self.J - 1)

    def state_dims(self, params: dict, K: int) -> np.ndarray:
        return np.sum(params["active"] > 0, axis=1) - 1.0

    def support_dims(self, params: dict, K: int) -> np.ndarray:
        """The count whose support floor a state's W_k must reach: its simplex, J_k - 1,
        and one component's D_c. Each further component has its own floor (`mstep`), so
        a state is removed only when even its largest component is unsupported."""
        return np.sum(params["active"] > 0, axis=1) - 1.0 + self.D

    def _unflat(self, arr: np.ndarray, K: int) -> np.ndarray:
        return np.swapaxes(arr.reshape(self.J, K, *arr.shape[1:]), 0, 1)

    def _component_logs(self, params: dict, values: np.ndarray) -> np.ndarray:
        """log f(x_n | theta_kj) as (J, N, K) on this emission's observed steps."""
        return self.compiled.component_logs(self.x, values, params)

    def _log_joint(self, params, values, penalise: bool, active=None) -> np.ndarray:
        """log c_kj + log f_kj (+ the FAB factor of each component), -inf where inactive.

        An iteration asks for the same parameters' joint up to three times (E-step, M-step,
        criterion): the last few are kept, keyed by the parameter dict itself."""
        active = params["active"] > 0 if active is None else active
        key = (penalise, active.tobytes(), values.tobytes())
        for ref, k, value in self._memo:
            if ref is params and k == key:
                return value
        value = self._compute_joint(params, values, penalise, active)
        self._memo = [(params, key, value), *self._memo[:2]]
        return value

    def _compute_joint(self, params, values, penalise, active) -> np.ndarray:
        with np.errstate(divide="ignore"):
            log_c = np.log(params["weights"])
        extra = log_c
        if penalise:
            occ = np.maximum(params["occupancy"], 1e-300)
            extra = log_c - 0.5 * self.D / occ
        out = self._component_logs(params, values) + extra.T[:, None, :]
        return np.where(active.T[:, None, :], out, -np.inf)

    def _scatter(self, values_nk: np.ndarray) -> np.ndarray:
        n, T = self.observed.shape
        out = np.zeros((n, T, values_nk.shape[1]))
        out[self.observed] = values_nk
        return out

    # ---- densities -------------------------------------------------------------------------
    def log_density(self, params, values) -> np.ndarray:
        return self._scatter(logsumexp(self._log_joint(params, values, False)))

    def estep_log_density(self, params, values, penalise: bool) -> np.ndarray:
        return self._scatter(logsumexp(self._log_joint(params, values, penalise)))

    def responsibilities(self, params, values, penalise: bool, active=None) -> np.ndarray:
        """(J, N, K) posterior of the component within each state (tilted under FAB)."""
        lj = self._log_joint(params, values, penalise, active)
        return np.exp(lj - logsumexp(lj, keepdims=True))

    def bound_log_density(self, params, previous, values, penalise: bool) -> np.ndarray:
        """sum_j r_j (log c_kj f_kj - log r_j) at `params`, r from the E-step of `previous`."""
        active = params["active"] > 0
        r = self.responsibilities(previous, values, penalise, active)
        lj = self._log_joint(params, values, False)
        with np.errstate(divide="ignore", invalid="ignore"):
            terms = np.where(r > 0, r * (lj - np.log(r)), 0.0)
        return self._scatter(terms.sum(axis=0))

    def inner_penalty(self, params) -> float:
        active = params["active"] > 0
        occ = np.maximum(params["occupancy"], 1e-300)
        return float(0.5 * self.D * np.sum(np.log(occ)[active]))

    # ---- M-step ------------------------------------------------------------------------------
    def mstep(self, weights, values, previous, penalise: bool = True,
              shrink: float = 0.0) -> dict:
        wts = weights[self.observed]  # (N, K)
        K = len(values)
        if previous is None:
            active = np.ones((K, self.J), dtype=bool)
            r = self._initial_responsibilities(wts)
        else:
            active = previous["active"] > 0
            r = self.responsibilities(previous, values, penalise, active)
        occ = np.einsum("nk,jnk->kj", wts, r)
        if shrink > 0:
            within = occ / np.maximum(np.sum(occ * active, axis=1, keepdims=True), 1e-300)
            # the support floor one level down (engine/criterion.py): a component needs a
            # weighted occupancy of at least support_floor(its D free parameters)
            small = active & ((occ < shrink * max(wts.sum(), 1e-300))
                              | (occ < support_floor(self.D)) | (within < self.min_weight))
            small[np.arange(K), np.argmax(np.where(active, occ, -1), axis=1)] = False
            if small.any():
                active = active & ~small
                r = self.responsibilities(previous, values, penalise, active) \
                    if previous is not None else _renormalise(r * active.T[:, None, :])
                occ = np.einsum("nk,jnk->kj", wts, r)
        occ = np.where(active, occ, 0.0)
        total = occ.sum(axis=1, keepdims=True)
        mix = np.where(total > 0, occ / np.where(total > 0, total, 1.0),
                       active / active.sum(axis=1, keepdims=True))
        comp_w = (wts[None] * r).transpose(1, 0, 2).reshape(len(wts), self.J * K)
        rep_values = np.tile(values, self.J)
        if previous is None:
            prev_flat = self.comp.initial_params(self.x, comp_w, self.floor)
        else:
            prev_flat = self.compiled.flat(previous)
        fitted = self.comp.fit(self.x, comp_w, rep_values, prev_flat, self.floor)
        out = {"weights": mix, "active": active.astype(float), "occupancy": occ}
        keep = active.T.reshape(-1)
        for name, arr in fitted.items():
            arr = np.where(_expand(keep, arr), arr, prev_flat[name])  # inactive: unchanged
            out[PREFIX + name] = self._unflat(arr, K)
        return out

    def _initial_responsibilities(self, wts: np.ndarray) -> np.ndarray:
        """Soft assignments to J centres at each state's weighted quantiles of the data."""
        N, K = wts.shape
        if self.J == 1:
            return np.ones((1, N, K))
        z = self.x[:, 0]
        order = np.argsort(z, kind="stable")
        zs = z[order]
        levels = (np.arange(self.J) + 0.5) / self.J
        r = np.empty((self.J, N, K))
        for k in range(K):  # K is small: a loop over states, not data points
            cum = np.cumsum(wts[order, k])
            cum = cum / cum[-1] if cum[-1] > 0 else np.linspace(0, 1, N)
            centres = zs[np.minimum(np.searchsorted(cum, levels), N - 1)]
            width = max(np.ptp(centres) / self.J, 1e-3 * (np.ptp(z) + 1e-12))
            logit = -0.5 * ((z[:, None] - centres[None]) / width) ** 2
            r[:, :, k] = np.exp(logit - logsumexp(logit, axis=1, keepdims=True)).T
        return r

    # ---- moves --------------------------------------------------------------------------------
    def moves(self, params, values, weights) -> list:
        """Per state with two or more components: merge its two closest pairs (their
        responsibilities added, the merged component refitted), and delete its smallest."""
        wts = weights[self.observed]
        active = params["active"] > 0
        r = self.responsibilities(params, values, True, active)
        logs = self._component_logs(params, values)
        out = []
        for k, v in enumerate(values):
            live = np.flatnonzero(active[k])
            if len(live) < 2:
                continue
            pairs = []
            for a in range(len(live)):
                for b in range(a + 1, len(live)):
                    j1, j2 = live[a], live[b]
                    mass = wts[:, k] * (r[j1, :, k] + r[j2, :, k])
                    gap = np.sum(mass * np.abs(logs[j1, :, k] - logs[j2, :, k]))
                    pairs.append((gap / max(mass.sum(), 1e-300), j1, j2))
            pairs.sort()
            for _, j1, j2 in pairs[:2]:
                out.append((f"merge components {j1 + 1}+{j2 + 1} of state {v:g}",
                            self._merged(params, values, wts, r, k, j1, j2)))
            small = live[np.argmin(params["occupancy"][k, live])]
            out.append((f"delete component {small + 1} of state {v:g}",
                        self._deleted(params, k, small)))
        return out

    def _merged(self, params, values, wts, r, k, j1, j2) -> dict:
        if params["occupancy"][k, j2] > params["occupancy"][k, j1]:
            j1, j2 = j2, j1
        new = {n: v.copy() for n, v in params.items()}
        new["weights"][k, j1] += new["weights"][k, j2]
        new["occupancy"][k, j1] += new["occupancy"][k, j2]
        for key in ("weights", "occupancy", "active"):
            new[key][k, j2] = 0.0
        w = (wts[:, k] * (r[j1, :, k] + r[j2, :, k]))[:, None]
        prev = {n: v[k, j1][None] for n, v in _component_params(params).items()}
        fitted = self.comp.fit(self.x, w, values[k : k + 1], prev, self.floor)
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


def logsumexp(x: np.ndarray, axis: int = 0, keepdims: bool = False) -> np.ndarray:
    """log sum exp over `axis`, -inf where every entry is -inf (scipy's is 5x slower here)."""
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    with np.errstate(divide="ignore"):
        out = np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True)) + m
    return out if keepdims else np.squeeze(out, axis=axis)


def _expand(keep: np.ndarray, arr: np.ndarray) -> np.ndarray:
    return keep.reshape(-1, *([1] * (arr.ndim - 1)))


def _renormalise(r: np.ndarray) -> np.ndarray:
    total = r.sum(axis=0, keepdims=True)
    return r / np.where(total > 0, total, 1.0)
