"""Weighted maximum-likelihood M-steps, derived from a family's sympy log-density.

Closed form: the log-density splits into sum_m g_m(theta) h_m(x); the weighted objective is
then sum_m g_m(theta) S_m with S_m = sum_n w_n h_m(x_n), and the stationary equations (with
a Lagrange multiplier per simplex) are solved once, at compile time, in terms of the S_m.
At run time every root is evaluated; per state the feasible root with the highest
objective wins. Numerical: L-BFGS in unconstrained coordinates, gradient by sympy.

For a density on real values the derivation is first tried on data centred per state,
x = c + y with c the state's weighted mean: raw moments such as S0 S2 - S1^2 cancel
catastrophically when |mean| >> sd, centred ones do not (c is a known constant to sympy,
so it cancels symbolically wherever it can).
"""

from __future__ import annotations

import functools
import operator

import numpy as np
import sympy as sp

from ..language.constraints import positive, simplex
from ..reductions import column_sums
from .symbolic import NoClosedFormError, broadcast, lambdify, split_statistics


def derive_closed_form(expr: sp.Expr, free, x: sp.Symbol | None = None,
                       centre: sp.Symbol | None = None, polynomial: bool = False,
                       input_centres: tuple = ()) -> tuple:
    """Solve the weighted stationary equations; returns ``(stats, S, objective, roots)``.

    With `centre`, the data symbol `x` stands for x - centre in the statistics, and the
    roots may use `centre`; each ``(u, d)`` of `input_centres` does the same for an input
    u. With `polynomial`, each equation is replaced by its numerator:
    a regression's equations (b, phi and a scale over sums of the value and an input) took
    sympy minutes as rational functions and 0.2 s as polynomials. A root that only clears
    a denominator (a zero scale) is then among the roots, and is dropped at run time by
    `ClosedFormMStep.solve` (infeasible, or its objective not finite). Raises
    `NoClosedFormError` with the reason when no usable root exists.
    """
    symbols = [sym for p in free for sym in p.symbols]
    known = []
    if centre is not None:
        shifts = {x: x + centre, **{u: u + d for u, d in input_centres}}
        expr = expr.subs(shifts)  # as before inputs: subs, whose roots the cache holds
        known = [centre, *(d for _, d in input_centres)]
    stats, coefs = split_statistics(expr, symbols + known)
    S = sp.symbols(f"S0:{len(stats)}", real=True)
    objective = sum((g * Sm for g, Sm in zip(coefs, S, strict=True)), sp.Integer(0))
    equations, unknowns = [], list(symbols)
    for p in free:
        if p.constraint is simplex:
            mu = sp.Dummy(f"mu_{p.name}")
            equations += [sp.diff(objective, sym) - mu for sym in p.symbols]
            equations.append(sum(p.symbols) - 1)
            unknowns.append(mu)
        else:
            equations += [sp.diff(objective, sym) for sym in p.symbols]
    try:
        if polynomial:
            solutions = _solve_in_blocks([_numerator(e) for e in equations], unknowns)
        else:
            solutions = sp.solve(equations, unknowns, dict=True)
    except (NotImplementedError, ValueError) as exc:
        raise NoClosedFormError(f"sympy could not solve the stationary equations: {exc}") from None
    roots = []
    for sol in solutions:
        if not all(sym in sol for sym in symbols):
            continue
        values = [sp.simplify(sol[sym]) for sym in symbols]
        if any(v.free_symbols & set(symbols) for v in values):
            continue
        roots.append(tuple(values))
    if not roots:
        raise NoClosedFormError("the stationary equations have no explicit root")
    return stats, S, objective, roots


def _numerator(expr: sp.Expr) -> sp.Expr:
    return sp.numer(sp.together(expr))


def _solve_in_blocks(equations: list, unknowns: list) -> list[dict]:
    """`sp.solve` of a polynomial system, a block of equations in fewer unknowns first.

    A regression's equations in its coefficients do not hold the scale: solved first (a
    linear system), they leave one equation in the scale. As one system, sympy's
    Groebner bases took 12 s for loc = b0 + b1 u + b2 u^2 and 250 s for b0 + b1 u v."""
    present = [e.free_symbols & set(unknowns) for e in equations]
    for u in unknowns:
        block = [i for i, f in enumerate(present) if u not in f]
        if not block or len(block) == len(equations):
            continue
        inner = set().union(*(present[i] for i in block))
        if len(inner) != len(block):  # not a square subsystem
            continue
        first = _solve_in_blocks([equations[i] for i in block],
                                 [v for v in unknowns if v in inner])
        rest = [e for i, e in enumerate(equations) if i not in block]
        later = [v for v in unknowns if v not in inner]
        out = []
        for sol in first:
            for tail in _solve_in_blocks([_numerator(e.xreplace(sol)) for e in rest], later):
                out.append({**sol, **tail})
        return out
    return sp.solve(equations, unknowns, dict=True)


class ClosedFormMStep:
    """Evaluate the solved roots from weighted sufficient statistics."""

    kind = "closed-form"

    def __init__(self, fam, stats, S, objective, roots, centred: bool = False):
        self.fam = fam
        self.stats, self.S, self.objective, self.roots = stats, S, objective, roots
        self.centred = centred
        x, s, c = fam.x, fam.s, fam.centre
        # inputs the log-density uses ride as the rows' trailing columns (family.py's
        # `data_function`): a statistic such as sum w u x is one of the value and an input.
        # Centred statistics centre them too, each at its own weighted mean d per state:
        # raw sums of an input whose mean is 10^4 of its spread lost 8 digits of a slope
        self._inputs = list(getattr(fam, "covariates", ()))
        d = list(getattr(fam, "input_centres", ()))
        data = {x, *self._inputs}
        # (function, uses the state value, uses the data) of each statistic
        self._stat_fns = [(lambdify([x, s, *self._inputs], h), s in h.free_symbols,
                           bool(h.free_symbols & data)) for h in stats]
        self._root_fns = [lambdify([*S, s, c, *d], list(root)) for root in roots]
        self._objective_fn = lambdify([*S, s, c, *d, *fam.param_symbols], objective)

    def partial(self, name: str, x, weights, values, *args):
        """A sum over the rows of `x` that `solve` asks for (see `LocalRows`)."""
        if name == "centres":  # of the value columns and the trailing inputs
            return column_sums(weights), weights.T @ x
        if name == "statistics":
            return self.statistics(x, weights, values, *args)
        if name in ("total", "objective"):  # the fallback's sums (`_fallback`)
            return self._fallback.partial(name, x, weights, values, *args)
        raise ValueError(f"closed-form M-step: unknown sum {name!r}")

    @functools.cached_property
    def _fallback(self) -> NumericalMStep:
        """L-BFGS for a state with weight whose roots are all undefined: a regression whose
        input is constant within the state (its design is singular: 0 / 0 in the slope)."""
        return NumericalMStep(self.fam, reason="no finite root")

    def statistics(self, x, weights, values, centres=None, data_free: bool = True,
                   chunk: int = 2**16):
        """S_m = sum_n weights[n, k] h_m(x_n - c_k, v_k), each (K, width).

        With `data_free` False, None in place of each statistic h(v_k) without the data
        (then h(v_k) sum_n weights[n, k]: `solve` forms it from the weights' total it has).
        Summed over blocks of `chunk` rows: the (rows, K, width) temporaries of h stay
        bounded on long data."""
        if len(x) > chunk:
            parts = [self.statistics(x[i : i + chunk], weights[i : i + chunk], values, centres,
                                     data_free, chunk) for i in range(0, len(x), chunk)]
            return [None if ps[0] is None else np.sum(ps, axis=0)
                    for ps in zip(*parts, strict=True)]
        N, K = weights.shape
        width = self.fam.width
        shape = (K, N, width)  # state-major: numpy's inner loops run over the rows
        x, inputs = x[:, :width], [x[:, width + j : width + j + 1]
                                   for j in range(len(self._inputs))]
        # state-major (K or 1, N, ...) copies; centres (K, width + inputs) hold the value's
        # centre, then each input's
        if self.centred:
            y = x[None] - centres[:, None, :width]
            by_state_inputs = [u[None] - centres[:, None, width + j : width + j + 1]
                               for j, u in enumerate(inputs)]
        else:
            y = x[None]
            by_state_inputs = [u[None] for u in inputs]
        total = None
        by_state = None  # weights (K, 1, N), state-major like h
        out = []
        for fn, uses_state, uses_data in self._stat_fns:
            if not uses_data:  # h(v_k) sum_n w_nk: no pass over the rows
                if not data_free:
                    out.append(None)
                    continue
                total = column_sums(weights) if total is None else total
                out.append(self._without_data(fn, values) * total[:, None])
            elif uses_state or self.centred:
                h = broadcast(fn(y, values[:, None, None], *by_state_inputs), shape)
                if by_state is None:
                    # one transposed copy for all such statistics, then a BLAS product per
                    # state: 2.5 times faster than einsum over the (N, K) weights' strides
                    # (12 000 x 8: 45 + 16 us per statistic, against 60)
                    by_state = np.ascontiguousarray(weights.T)[:, None, :]
                out.append(np.matmul(by_state, h)[:, 0, :])
            else:
                h = broadcast(fn(x, 0.0, *inputs), (N, width))
                out.append(weights.T @ h)
        return out

    def _without_data(self, fn, values) -> np.ndarray:
        """(K, width) statistic h(v_k) of one that reads neither the value nor an input."""
        return broadcast(fn(0.0, values[:, None], *[0.0] * len(self._inputs)),
                         (len(values), self.fam.width))

    def solve(self, reduce, values, previous, floor):
        """Per state, the best root after projection onto the constraints.

        A maximum on the boundary (an unseen category, a zero variance) makes the raw root
        infeasible or its objective NaN (0 log 0); projecting it (probability floor,
        scale floor) gives the admissible point the M-step should return. A root the
        projection leaves unchanged is preferred to one it moves. A state whose
        root is undefined (no weight at all: 0 / 0 in a real parameter) keeps its previous
        parameters. `reduce(name, *args)` gives the sums of `partial` over all the data.
        """
        fam = self.fam
        K = len(values)
        shape = (K, fam.width)
        centres = np.zeros((K, fam.width + len(self._inputs)))
        if self.centred:  # each state's weighted means (of the value, then of each input)
            total, wx = reduce("centres")
            with np.errstate(invalid="ignore", divide="ignore"):
                centres = np.where(total[:, None] > 0,
                                   wx / np.where(total > 0, total, 1.0)[:, None], 0.0)
            # the statistics without the data come from `total` here: the parts do not sum
            # the weights a second time
            S_vals = reduce("statistics", centres, False)
            S_vals = [self._without_data(fn, values) * total[:, None] if S is None else S
                      for S, (fn, _, _) in zip(S_vals, self._stat_fns, strict=True)]
        else:
            S_vals = reduce("statistics", centres)
        sv = values[:, None]
        # the roots' centres: the value's (K, width), then each input's (K, 1)
        at = [centres[:, : fam.width]] + [centres[:, fam.width + j : fam.width + j + 1]
                                          for j in range(len(self._inputs))]
        given = floor  # as the family's constraints take it, for the fallback
        floor = np.broadcast_to(np.asarray(floor, dtype=float), shape)  # once, not per root
        best = [np.array(a, dtype=float) for a in fam.symbol_arrays(previous)]
        best_obj = np.full(shape, -np.inf)
        best_inside = np.zeros(shape, dtype=bool)
        with np.errstate(all="ignore"):
            for root_fn in self._root_fns:
                raw = [broadcast(v, shape).astype(float) for v in root_fn(*S_vals, sv, *at)]
                cand = fam.symbol_arrays(fam.project(fam.params_from_symbols(raw), floor))
                ok = functools.reduce(operator.and_, [np.isfinite(c) for c in cand])
                # a root the projection leaves as it is (admissible, a stationary point)
                # beats one it moved, whatever their objectives say: the objective is the
                # statistics' expansion, whose terms cancel where the data sit far from 0
                # (a regression on an input near 10^6 rated a scale at its floor highest)
                inside = functools.reduce(operator.and_, [c == r for c, r in
                                                          zip(cand, raw, strict=True)])
                obj = broadcast(self._objective_fn(*S_vals, sv, *at, *cand), shape)
                take = ok & np.isfinite(obj) & (
                    (inside & ~best_inside) | ((inside == best_inside) & (obj > best_obj)))
                best = [np.where(take, c, b) for c, b in zip(cand, best, strict=True)]
                best_obj = np.where(take, obj, best_obj)
                best_inside = np.where(take, inside, best_inside)
        out = fam.project(fam.params_from_symbols(best), floor)
        if self._inputs:
            # only with inputs can a state with weight have no finite root (a singular
            # design); without, an undefined root means no weight, and the previous
            # parameters stay
            stuck = ~np.isfinite(best_obj).all(axis=1)
            if stuck.any():
                out = self._fallback.solve(reduce, values, out, given, only=stuck)
        return out


class NumericalMStep:
    """L-BFGS on each state's weighted log-likelihood, in unconstrained coordinates, with
    the gradient sympy derives from the log-density."""

    kind = "numerical"

    def __init__(self, fam, reason: str):
        self.fam = fam
        self.reason = reason
        # from the log-sum-exp-factored form, its maxima held constant (see family.py)
        grads = [sp.diff(fam.numeric_expr, sym).xreplace(fam.held_max)
                 for sym in fam.param_symbols]
        self._grad_fn = fam.data_function(grads)

    def _pack(self, params):
        return np.concatenate([
            p.constraint.to_unconstrained(np.asarray(params[p.name], dtype=float)).ravel()
            for p in self.fam.free
        ])

    def _layout(self) -> list[tuple]:
        """(parameter, entries, unconstrained coordinates) of each free parameter, in
        `_pack`'s order."""
        fam, out = self.fam, []
        for p in fam.free:
            cols = fam.width if p.size is None else p.size
            out.append((p, cols, cols - 1 if p.constraint is simplex else cols))
        return out

    def _unpack(self, u):
        """One state's parameters, each (1, entries), from its unconstrained vector."""
        params, i = {}, 0
        for p, _, ucols in self._layout():
            params[p.name] = p.constraint.from_unconstrained(u[i : i + ucols].reshape(1, ucols))
            i += ucols
        return params

    def partial(self, name: str, x, weights, values, *args):
        """A sum over the rows of `x` that `solve` asks for (see `LocalRows`)."""
        if name == "total":
            return column_sums(weights)
        if name == "objective":  # state k at unconstrained point u
            k, u = args
            w = weights[:, k]
            used = w > 0
            return self._sums(x[used], w[used], values[k : k + 1], u)
        raise ValueError(f"numerical M-step: unknown sum {name!r}")

    def _sums(self, x, w, value, u):
        """sum_n w_n log f(x_n) and its gradient in each parameter symbol, one state."""
        fam = self.fam
        xb, sb = x[:, None, :], value[None, :, None]
        shape = (len(x), 1, fam.width)
        wts = w[:, None, None]
        args = [a[None] for a in fam.symbol_arrays(self._unpack(u))]
        with np.errstate(all="ignore"):
            f = float(np.sum(wts * broadcast(fam._logpdf(xb, sb, *args), shape)))
            grads = [np.sum(wts * broadcast(g, shape), axis=0)
                     for g in self._grad_fn(xb, sb, *args)]
        return f, grads

    def solve(self, reduce, values, previous, floor, only: np.ndarray | None = None):
        """One L-BFGS run per state: the objective separates, and a state that stalls on a
        kink (|x - loc|) must not stop the others. `reduce(name, *args)` gives the sums of
        `partial` over all the data. With `only` (K,) bool, the other states keep
        `previous`."""
        fam = self.fam
        start = fam.project(previous, floor)
        out = {name: np.array(v, dtype=float) for name, v in start.items()}
        totals = reduce("total")
        for k in range(len(values)):
            if not totals[k] > 0 or (only is not None and not only[k]):
                continue  # no data (or not asked for): keep the previous parameters
            row = {name: v[k : k + 1] for name, v in start.items()}
            fitted = self._fit_state(reduce, k, totals[k], row, floor)
            for name, v in fitted.items():
                out[name][k] = v[0]
        return fam.project(out, floor)

    def _fit_state(self, reduce, k, total, start, floor):
        def objective(u):
            return self._state_objective(reduce, k, total, u)

        from scipy.optimize import minimize  # 0.3 s to import: only where it is used

        # a positive scalar parameter bounded below by its floor during the search, not
        # only projected onto it after: a state on one data point drove a Laplace scale
        # to exp(-371), where the gradient overflowed and L-BFGS stepped to NaN
        res = minimize(objective, self._pack(start), jac=True, method="L-BFGS-B",
                       bounds=self._bounds(floor),
                       options={"maxiter": 500, "ftol": 1e-15, "gtol": 1e-10})
        return self._unpack(res.x)

    def _bounds(self, floor) -> list[tuple]:
        """L-BFGS-B's bounds on the unconstrained coordinates (`_pack`'s order): the floor,
        unconstrained, below a positive scalar parameter; none elsewhere."""
        out = []
        for p, cols, ucols in self._layout():
            if p.constraint is positive and p.size is None:
                at = np.broadcast_to(np.asarray(floor, dtype=float), (cols,))
                out += [(float(p.constraint.to_unconstrained(f)) if f > 0 else None, None)
                        for f in at]
            else:
                out += [(None, None)] * ucols
        return out

    def _state_objective(self, reduce, k, total, u):
        """-(1/total) sum_n w_nk log f(x_n) of state k at its unconstrained point u, and
        its gradient in u; a non-finite value is 1e300 (the line search backs off)."""
        fam = self.fam
        params = self._unpack(u)
        f, grads = reduce("objective", k, u)
        value_ = -f / total
        grads = [-g / total for g in grads]
        if not np.isfinite(value_):
            return 1e300, np.zeros_like(u)
        pieces, i = [], 0
        for p in fam.free:
            n = 1 if p.size is None else p.size
            g = grads[i] if p.size is None else np.concatenate(grads[i : i + n], axis=1)
            i += n
            pieces.append(p.constraint.pullback(np.asarray(params[p.name]), g).ravel())
        return value_, np.nan_to_num(np.concatenate(pieces))

    def _widths(self) -> list[int]:
        """Unconstrained coordinates of each free parameter, in `fam.free` order."""
        fam, out = self.fam, []
        for p in fam.free:
            cols = fam.width if p.size is None else p.size
            out.append(cols - 1 if p.constraint is simplex else cols)
        return out


class JointNumericalMStep(NumericalMStep):
    """L-BFGS over every state at once, for a family with parameters tied across states
    (`fd.shared`): the objective sum_k sum_n w_nk log f(x_n | theta_k, shared) no longer
    separates by state. The coordinates are each state's own parameters, then the shared
    ones once; the shared gradient is the sum of the states' (chain rule through the tie).
    States with no weight do not take part and keep their own parameters."""

    def solve(self, reduce, values, previous, floor):
        fam = self.fam
        start = fam.project(previous, floor)
        out = {name: np.array(v, dtype=float) for name, v in start.items()}
        totals = reduce("total")
        active = [k for k in range(len(values)) if totals[k] > 0]
        if not active:
            return fam.project(out, floor)
        widths = self._widths()
        bounds = np.cumsum([0, *widths])
        own = np.concatenate([np.arange(bounds[j], bounds[j + 1])
                              for j, p in enumerate(fam.free) if not p.shared]
                             or [np.zeros(0, int)]).astype(int)
        tied = np.concatenate([np.arange(bounds[j], bounds[j + 1])
                               for j, p in enumerate(fam.free) if p.shared]).astype(int)
        per_state = [self._pack({n: v[k : k + 1] for n, v in start.items()}) for k in active]
        grand = float(sum(totals[k] for k in active))
        x0 = np.concatenate([u[own] for u in per_state] + [per_state[0][tied]])
        n_own = len(own)

        def state_point(x, j):
            u = np.empty(bounds[-1])
            u[own] = x[j * n_own : (j + 1) * n_own]
            u[tied] = x[len(active) * n_own :]
            return u

        def objective(x):
            f, grad = 0.0, np.zeros_like(x)
            for j, k in enumerate(active):
                fk, gk = self._state_objective(reduce, k, grand, state_point(x, j))
                if fk >= 1e300:
                    return 1e300, np.zeros_like(x)
                f += fk
                grad[j * n_own : (j + 1) * n_own] = gk[own]
                grad[len(active) * n_own :] += gk[tied]
            return f, grad

        from scipy.optimize import minimize

        res = minimize(objective, x0, jac=True, method="L-BFGS-B",
                       options={"maxiter": 1000, "ftol": 1e-15, "gtol": 1e-10})
        for j, k in enumerate(active):
            for name, v in self._unpack(state_point(res.x, j)).items():
                out[name][k] = v[0]
        for p in fam.free:  # an empty state takes the tied value too
            if p.shared:
                out[p.name][:] = out[p.name][active[0]]
        return fam.project(out, floor)


class LocalRows:
    """``reduce(name, *args)`` over data held in one piece: the target's `partial` on the
    rows `x` with `weights` (N, K). Sharded data sum the same `partial` over their parts."""

    def __init__(self, target, x: np.ndarray, weights: np.ndarray, values: np.ndarray):
        self.target, self.x, self.weights, self.values = target, x, weights, values

    def __call__(self, name: str, *args):
        return self.target.partial(name, self.x, self.weights, self.values, *args)
