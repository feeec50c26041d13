"""Compile one declared family (observation or policy) into numpy pieces.

From the family's sympy log-density and its parameters' constraints this derives

* the free-parameter count per hidden state (D_eta_k or D_theta_k of the wFIC penalty),
* a vectorised log-density over (step, state),
* the weighted maximum-likelihood M-step: closed form through sufficient statistics when
  sympy solves the stationary equations, otherwise L-BFGS in unconstrained coordinates
  with a sympy-derived gradient.

Parameter arrays have the state on the first axis: (K, width) for a scalar parameter of
an elementwise family over `width` data entries, (K, size) for a vector parameter.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
import sympy as sp

from ..errors import ModelError
from ..language.constraints import Constraint, simplex
from ..language.families import Family, Free
from ..language.model import Variable
from . import cache
from .mstep import ClosedFormMStep, NumericalMStep, derive_closed_form
from .symbolic import NoClosedFormError, broadcast, lambdify

K_SYMBOL = sp.Symbol("K", integer=True, positive=True)


@dataclass(frozen=True)
class FreeParam:
    """A free family parameter: its constraint, its entries (None for a scalar) and symbols."""

    name: str
    constraint: Constraint
    size: int | None
    symbols: tuple[sp.Symbol, ...]


class CompiledFamily:
    """A family bound to a data column, compiled once."""

    def __init__(self, family: Family, variable: Variable, state: sp.Symbol, where: str):
        self.family = family
        self.variable = variable
        self.role = variable.role
        self.where = where
        space = variable.space
        self._check_support(space)
        self.width = space.width if family.elementwise else 1
        self.x = sp.Symbol("x", real=True)
        self.s = state
        self.centre = sp.Symbol("c", real=True)  # a state's weighted data mean, in M-steps
        self.free: list[FreeParam] = []
        self.fixed: dict[str, object] = {}
        args = {name: self._bind(name, constraint, space)
                for name, constraint in family.parameters.items()}
        self.expr = self._log_density(args)
        self.param_symbols = [sym for p in self.free for sym in p.symbols]
        self._logpdf = lambdify([self.x, self.s, *self.param_symbols], self.expr)
        self.count = sum(
            (p.constraint.free_size(1 if p.size is None else p.size) for p in self.free),
            sp.Integer(0),
        ) * self.width
        self.mstep = self._derive_mstep()

    # ---- declaration checks ---------------------------------------------------------------
    def _check_support(self, space):
        family = self.family
        if family.support == "discrete" and not space.discrete:
            raise ModelError(
                f"{self.where}: {family.name} needs a discrete space fd.Discrete(n), "
                f"but the {self.role} space is {space.describe()}"
            )
        if family.support == "real" and space.discrete:
            raise ModelError(
                f"{self.where}: {family.name} is a density on real values, but the {self.role} "
                f"space is {space.describe()}; use fd.Categorical for a discrete space"
            )
        if not family.elementwise and space.dim is not None:
            raise ModelError(
                f"{self.where}: {family.name} is not elementwise and cannot model the vector "
                f"space {space.describe()}"
            )

    def _bind(self, name, default, space):
        binding = self.family.bindings[name]
        size = self.family.param_size(name, space)
        if size is not None and self.family.elementwise and space.dim is not None:
            raise ModelError(
                f"{self.where}: vector parameter {name!r} of {self.family.name} on the vector "
                f"space {space.describe()} is not supported"
            )
        if isinstance(binding, Free):
            constraint = binding.constraint or default
            if constraint.vector_only and size is None:
                raise ModelError(
                    f"{self.where}: parameter {name!r} of {self.family.name} is a scalar, but "
                    f"it is declared free({constraint.name}), which needs a vector"
                )
            if size is None:
                symbols = (sp.Symbol(name, real=True),)
            else:
                symbols = tuple(sp.Symbol(f"{name}_{j}", real=True) for j in range(size))
            self.free.append(FreeParam(name, constraint, size, symbols))
            return symbols[0] if size is None else list(symbols)
        return self._fixed_value(name, binding, size, default)

    def _fixed_value(self, name, binding, size, constraint):
        if size is None and isinstance(binding, (list, tuple, np.ndarray)):
            raise ModelError(
                f"{self.where}: parameter {name!r} of {self.family.name} takes one number or "
                f"expression (applied to every entry of a vector space), got {binding!r}; "
                f"per-entry fixed values are not supported, declare it fd.free() instead"
            )
        try:
            if size is None:
                value = sp.sympify(binding)
                entries = [value]
            else:
                entries = [sp.sympify(v) for v in binding]
                value = entries
        except (sp.SympifyError, TypeError) as exc:
            raise ModelError(
                f"{self.where}: parameter {name!r} of {self.family.name} must be a number, an "
                f"expression of the state value, or fd.free(...); got {binding!r} ({exc})"
            ) from None
        if size is not None and len(entries) != size:
            raise ModelError(
                f"{self.where}: parameter {name!r} of {self.family.name} needs {size} entries, "
                f"got {len(entries)}"
            )
        for entry in entries:
            extra = entry.free_symbols - {self.s}
            if extra:
                raise ModelError(
                    f"{self.where}: fixed parameter {name!r} of {self.family.name} may depend "
                    f"only on the state value {self.s}, but uses {sorted(map(str, extra))}"
                )
        self.fixed[name] = (value, constraint)
        return value

    def _log_density(self, args):
        try:
            expr = sp.sympify(self.family.log_density(self.x, **args))
        except Exception as exc:  # a user family's code: report, never crash
            raise ModelError(
                f"{self.where}: the log-density of {self.family.name} could not be built: "
                f"{type(exc).__name__}: {exc}"
            ) from None
        if not isinstance(expr, sp.Expr):
            raise ModelError(
                f"{self.where}: the log-density of {self.family.name} must be a sympy "
                f"expression, got {type(expr).__name__}"
            )
        allowed = {self.x, self.s} | {sym for p in self.free for sym in p.symbols}
        extra = expr.free_symbols - allowed
        if extra:
            raise ModelError(
                f"{self.where}: the log-density of {self.family.name}, {expr}, uses unknown "
                f"symbols {sorted(map(str, extra))}; it may use only the data value, the "
                f"state value and the family's parameters"
            )
        if self.x not in expr.free_symbols:
            raise ModelError(
                f"{self.where}: the log-density of {self.family.name}, {expr}, does not depend "
                f"on the data value"
            )
        if expr.has(sp.zoo, sp.nan, sp.oo, -sp.oo):
            raise ModelError(
                f"{self.where}: the log-density of {self.family.name} is not finite: {expr}"
            )
        return expr

    def check_fixed(self, values: np.ndarray) -> None:
        """Fixed parameters must satisfy their constraints at every state value."""
        for name, (value, constraint) in self.fixed.items():
            entries = value if isinstance(value, list) else [value]
            arr = np.array(
                [[float(sp.sympify(e).subs(self.s, v)) for e in entries] for v in values]
            )
            ok = constraint.feasible(arr if isinstance(value, list) else arr[:, 0])
            if not np.all(ok):
                bad = values[~np.atleast_1d(ok)][0]
                raise ModelError(
                    f"{self.where}: fixed parameter {name!r} of {self.family.name} = {value} "
                    f"violates its constraint {constraint.name} at state value {bad:g}"
                )

    # ---- M-step derivation ---------------------------------------------------------------
    def _derive_mstep(self):
        """Closed form on centred data, else on raw data, else numerical; cached."""
        if not self.free:
            return None
        key = repr((sp.srepr(self.expr), [(p.name, p.constraint.name, p.size) for p in self.free]))
        solved = cache.load(key)
        if solved is None:
            solved = self._solve()
            cache.store(key, solved)
        if isinstance(solved, str):
            return NumericalMStep(self, reason=solved)
        *closed, centred = solved
        return ClosedFormMStep(self, *closed, centred=centred)

    def _solve(self):
        """(stats, S, objective, roots, centred), or the reason there is no closed form.

        Centring helps where the statistics are raw moments of the data (a free location);
        where they already involve the state value (``loc=s``) it only adds statistics in
        c that cancel numerically, so the centred form is kept only if it needs no more
        statistics than the raw one.
        """
        try:
            raw = (*derive_closed_form(self.expr, self.free), False)
        except NoClosedFormError as exc:
            raw = str(exc)
        if self.family.support != "real":  # centring is exact only for continuous data
            return raw
        try:
            centred = (*derive_closed_form(self.expr, self.free, self.x, self.centre), True)
        except NoClosedFormError:
            return raw
        if isinstance(raw, str) or len(centred[0]) <= len(raw[0]):
            return centred
        return raw

    @property
    def mstep_kind(self) -> str:
        return "none (no free parameters)" if self.mstep is None else self.mstep.kind

    # ---- numerics ------------------------------------------------------------------------
    def symbol_arrays(self, params: dict[str, np.ndarray]) -> list[np.ndarray]:
        """One (K, w) array per parameter symbol, in `param_symbols` order."""
        out = []
        for p in self.free:
            arr = np.asarray(params[p.name], dtype=float)
            if p.size is None:
                out.append(arr.reshape(arr.shape[0], self.width))
            else:
                out.extend(arr[:, j : j + 1] for j in range(p.size))
        return out

    def params_from_symbols(self, arrays: list[np.ndarray]) -> dict[str, np.ndarray]:
        params, i = {}, 0
        for p in self.free:
            if p.size is None:
                params[p.name] = arrays[i]
                i += 1
            else:
                params[p.name] = np.concatenate(arrays[i : i + p.size], axis=1)
                i += p.size
        return params

    def log_density(self, x: np.ndarray, values: np.ndarray, params: dict) -> np.ndarray:
        """log f(x_n | state k) as an (N, K) array; x is (N, width), values (K,)."""
        K = len(values)
        args = [a[None, :, :] for a in self.symbol_arrays(params)] if self.free else []
        out = self._logpdf(x[:, None, :], values[None, :, None], *args)
        return broadcast(out, (x.shape[0], K, self.width)).sum(axis=-1)

    def fit(self, x, weights, values, previous, floor):
        """Weighted MLE per state; weights is (N, K)."""
        if self.mstep is None:
            return {}
        return self.mstep(x, weights, values, previous, floor)

    def initial_params(self, x, weights, floor) -> dict[str, np.ndarray]:
        """A moment-based starting point for a numerical M-step."""
        total = np.maximum(weights.sum(axis=0), 1e-300)[:, None]
        mean = weights.T @ x / total
        var = weights.T @ (x**2) / total - mean**2
        params = {}
        for p in self.free:
            name = p.constraint.name
            if p.size is not None:
                params[p.name] = np.full((len(total), p.size), 1.0 / p.size)
            elif name == "positive":
                params[p.name] = np.sqrt(np.maximum(var, floor**2))
            elif name == "unit_interval":
                params[p.name] = np.full_like(mean, 0.5)
            else:
                params[p.name] = mean
        return params

    def project(self, params, floor):
        """Admissible values: floors on positive parameters keep degenerate states finite."""
        out = {}
        for p in self.free:
            arr = np.asarray(params[p.name], dtype=float)
            if p.constraint is simplex or p.size is not None:
                out[p.name] = p.constraint.project(arr, 0.0)
            else:
                out[p.name] = p.constraint.project(arr, np.broadcast_to(floor, arr.shape))
        return out

    def sample(self, rng: np.random.Generator, values: np.ndarray, rows: dict) -> np.ndarray:
        """One draw per row: state values (n,) and that row's free parameters -> (n, width)."""
        if not self.family.has_sampler():
            raise ModelError(f"{self.where}: {self.family.name} has no sampler; define sample()")
        n = len(values)
        kwargs = {}
        for name in self.family.parameters:
            if name in self.fixed:
                is_vector, fns = self._fixed_fns[name]
                cols = [broadcast(fn(values), (n,)) for fn in fns]
                kwargs[name] = np.stack(cols, axis=-1) if is_vector else cols[0]
            else:
                kwargs[name] = np.asarray(rows[name], dtype=float)
        if self.family.elementwise:
            kwargs = {k: (v[:, None] if v.ndim == 1 else v) for k, v in kwargs.items()}
            draw = self.family.sample(rng, **kwargs)
            return broadcast(draw, (n, self.width))
        return np.asarray(self.family.sample(rng, **kwargs), dtype=float).reshape(n, 1)

    @functools.cached_property
    def _fixed_fns(self) -> dict:
        """Fixed parameters as functions of the state value: name -> (is_vector, fns)."""
        out = {}
        for name, (value, _) in self.fixed.items():
            entries = value if isinstance(value, list) else [value]
            out[name] = (isinstance(value, list),
                         [lambdify([self.s], sp.sympify(e)) for e in entries])
        return out

    def describe_count(self) -> str:
        return str(sp.simplify(self.count))
