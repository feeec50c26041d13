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
import inspect
import keyword
import re
from dataclasses import dataclass

import numpy as np
import sympy as sp
from sympy.core.function import AppliedUndef

from ..errors import ModelError
from ..language.constraints import Constraint, real, simplex
from ..language.families import Coefficient, Family, Free, Shared
from ..language.model import Variable
from ..reductions import column_sums
from . import cache
from .mstep import (
    ClosedFormMStep,
    JointNumericalMStep,
    LocalRows,
    NumericalMStep,
    derive_closed_form,
)
from .symbolic import NoClosedFormError, broadcast, lambdify

K_SYMBOL = sp.Symbol("K", integer=True, positive=True)
RESERVED_NAMES = {"x", "s", "c"}  # symbol names of the data value, state value and centre


@dataclass(frozen=True)
class FreeParam:
    """A free family parameter: its constraint, its entries (None for a scalar) and symbols."""

    name: str
    constraint: Constraint
    size: int | None
    symbols: tuple[sp.Symbol, ...]
    coefficient: bool = False  # an `fd.coef` symbol inside a parameter expression
    shared: bool = False  # `fd.shared`: one value for every state


class CompiledFamily:
    """A family bound to a data column, compiled once."""

    def __init__(self, family: Family, variable: Variable, state: sp.Symbol, where: str,
                 inputs: list[Variable] | tuple = ()):
        self.family = family
        self.variable = variable
        self.role = variable.role
        self.where = where
        space = variable.space
        self._check_declaration()
        self._check_support(space)
        self.width = space.width if family.elementwise else 1
        self.x = sp.Symbol("x", real=True)
        self.s = state
        self.centre = sp.Symbol("c", real=True)  # a state's weighted data mean, in M-steps
        self.free: list[FreeParam] = []
        self.fixed: dict[str, object] = {}
        # the declared inputs' symbols, by name; those the expression uses become the
        # covariates, carried as the data rows' trailing columns (see `data_function`)
        self.input_symbols = {sym: var for var in inputs for sym in var.symbols}
        args = {name: self._bind(name, constraint, space)
                for name, constraint in family.parameters.items()}
        self.expr = self._log_density(args)
        self.param_symbols = [sym for p in self.free for sym in p.symbols]
        self.covariates = [sym for sym in self.input_symbols if sym in self.expr.free_symbols]
        self.covariate_columns = [(self.input_symbols[sym].key,
                                   self.input_symbols[sym].symbols.index(sym))
                                  for sym in self.covariates]
        self._covariate_vars = [self.input_symbols[sym] for sym in self.covariates]
        # each input's weighted mean per state, where a closed-form M-step centres it;
        # named apart from every symbol of the density (a coefficient may be c_u)
        taken = {str(sym) for sym in self.expr.free_symbols}
        self.input_centres = []
        for sym in self.covariates:
            name = f"c_{sym}"
            while name in taken:
                name += "_"
            taken.add(name)
            self.input_centres.append(sp.Symbol(name, real=True))
        if self.covariates and space.dim is not None:
            raise ModelError(
                f"{where}: {family.name} on the vector space {space.describe()} uses the "
                f"inputs {', '.join(map(str, self.covariates))}; a family with inputs needs a "
                f"scalar space (fd.Real() or fd.Discrete(n)); declare one stream per entry"
            )
        if self._uses_inputs_or_coefficients:
            self.expr = _separate_logs(self.expr)
        # what is evaluated (the log-density and the numerical M-step's gradient): the
        # same expression with each log-sum-exp's largest term m factored out, m held as
        # a symbol (`held_max`) so that a gradient treats it as a constant (its
        # derivative cancels exactly); sympy's derivations keep `expr`
        self.numeric_expr, self.held_max = _stable_log_sum_exp(self.expr)
        self._check_numeric(space)
        self._logpdf = self.data_function(self.numeric_expr.xreplace(self.held_max))
        self.count = sum(
            (p.constraint.free_size(1 if p.size is None else p.size) for p in self.free
             if not p.shared),
            sp.Integer(0),
        ) * self.width
        # tied across states (fd.shared): counted once, in a global penalty group
        self.shared_count = int(sum(
            (p.constraint.free_size(1 if p.size is None else p.size) for p in self.free
             if p.shared),
            sp.Integer(0),
        ) * self.width)
        self.mstep = self._derive_mstep()

    def data_function(self, expr):
        """`expr` as a numpy function f(x, s, *params) of the data rows, the state value and
        the free parameters' symbols.

        With covariates the data rows carry them as trailing columns: x[..., :1] is the
        value and x[..., 1 + j] the j-th covariate, so every row-wise piece of the M-steps
        (sums over rows, shards, chunks) moves an input with its step unchanged."""
        raw = lambdify([self.x, self.s, *self.covariates, *self.param_symbols], expr)
        m = len(self.covariates)
        if not m:
            return raw

        def fn(x, s, *params):
            return raw(x[..., :1], s, *(x[..., 1 + j : 2 + j] for j in range(m)), *params)

        return fn

    # ---- declaration checks ---------------------------------------------------------------
    def _check_declaration(self):
        """The class itself: `parameters` names fd constraints under usable names, `support`
        is known, and `log_density` accepts exactly the declared parameters."""
        family, where = self.family, self.where
        for name, constraint in family.parameters.items():
            if not isinstance(name, str) or not name.isidentifier() or keyword.iskeyword(name):
                raise ModelError(
                    f"{where}: {family.name}.parameters has the name {name!r}, which is not a "
                    f"Python identifier; it is passed to log_density as a keyword argument"
                )
            if name in RESERVED_NAMES or re.fullmatch(r"S\d+", name):
                raise ModelError(
                    f"{where}: parameter {name!r} of {family.name} uses a name the compiler "
                    f"reserves for its own symbols (x the data value, s the state value, c a "
                    f"state's data mean, S0, S1, ... the statistics); rename it"
                )
            if not isinstance(constraint, Constraint):
                known = {"real", "positive", "unit_interval", "simplex"}
                hint = (f"; did you mean fd.{constraint}?"
                        if isinstance(constraint, str) and constraint in known else "")
                raise ModelError(
                    f"{where}: parameter {name!r} of {family.name} is declared with "
                    f"{constraint!r} ({type(constraint).__name__}), which is not an fd "
                    f"constraint; use fd.real, fd.positive, fd.unit_interval or "
                    f"fd.simplex{hint}"
                )
        if family.support not in ("real", "discrete", None):
            raise ModelError(
                f"{where}: {family.name}.support is {family.support!r}; expected 'real', "
                f"'discrete' or None"
            )
        self._check_signature()

    def _check_signature(self):
        family, where = self.family, self.where
        try:
            sig = inspect.signature(family.log_density)
        except (TypeError, ValueError):
            return  # not introspectable: calling it reports any mismatch
        kinds = inspect.Parameter
        args = list(sig.parameters.values())
        shown = f"{family.name}.log_density{sig}"
        declared = list(family.parameters)
        if not args or args[0].kind not in (kinds.POSITIONAL_ONLY, kinds.POSITIONAL_OR_KEYWORD):
            if not any(a.kind == kinds.VAR_POSITIONAL for a in args):
                raise ModelError(
                    f"{where}: {shown} takes no data value; it must be "
                    f"log_density(self, x, {', '.join(declared)})"
                )
            return
        if args[0].name in family.parameters:
            raise ModelError(
                f"{where}: {shown} must take the data value first, then the parameters: "
                f"log_density(self, x, {', '.join(declared)})"
            )
        rest = args[1:]
        if not any(a.kind == kinds.VAR_KEYWORD for a in rest):
            accepted = {a.name for a in rest
                        if a.kind in (kinds.POSITIONAL_OR_KEYWORD, kinds.KEYWORD_ONLY)}
            missing = [n for n in declared if n not in accepted]
            if missing:
                raise ModelError(
                    f"{where}: {family.name}.parameters declares "
                    f"{', '.join(map(repr, missing))}, but {shown} does not accept "
                    f"{'it' if len(missing) == 1 else 'them'}; every declared parameter is "
                    f"passed to log_density by name"
                )
        needed = [a.name for a in rest if a.default is inspect.Parameter.empty
                  and a.kind in (kinds.POSITIONAL_OR_KEYWORD, kinds.KEYWORD_ONLY)
                  and a.name not in family.parameters]
        if needed:
            raise ModelError(
                f"{where}: {shown} requires {', '.join(map(repr, needed))}, which "
                f"{family.name}.parameters does not declare (it declares "
                f"{', '.join(declared) or 'nothing'})"
            )

    def _check_numeric(self, space):
        """sympy must differentiate the log-density, and numpy evaluate it and its gradient
        (an undefined sp.Function, an unevaluated Integral cannot be)."""
        family, expr = self.family, self.expr
        undefined = sorted({str(f.func) for f in expr.atoms(AppliedUndef)})
        if undefined:
            raise ModelError(
                f"{self.where}: the log-density of {family.name}, {expr}, uses the undefined "
                f"function {', '.join(undefined)}; sympy can neither differentiate nor "
                f"evaluate a function made with sp.Function(...): write it with sympy's own "
                f"functions (sp.log, sp.exp, sp.loggamma, sp.besseli, ...)"
            )
        probe_x = np.arange(2.0) if space.discrete else np.array([0.25, 0.75])
        probe = probe_x[:, None, None]
        if self.covariates:  # the inputs ride along as trailing data columns
            probe = np.concatenate([probe] + [np.full_like(probe, 0.5)] * len(self.covariates),
                                   axis=-1)
        args = [probe, np.array([1.0, 2.0])[None, :, None]]
        for p in self.free:
            start = {"positive": 1.0, "unit_interval": 0.5}.get(p.constraint.name, 0.5)
            start = 0.1 if p.coefficient else start
            start = 1.0 / p.size if p.size is not None else start
            args += [np.full((1, 2, 1), start)] * len(p.symbols)
        pieces = [(f"the log-density of {family.name}, {expr},", expr)]
        pieces += [(f"the derivative in {sym} of the log-density of {family.name}, {expr}, "
                    f"which is {d},", d)
                   for sym, d in ((sym, sp.diff(expr, sym)) for sym in self.param_symbols)]
        for what, piece in pieces:
            try:
                fn = self.data_function(piece)
                with np.errstate(all="ignore"):
                    broadcast(fn(*args), (2, 2, 1))
            except Exception as exc:  # a user family's expression: report, never crash
                reason = (str(exc).splitlines() or [""])[0]
                raise ModelError(
                    f"{self.where}: {what} cannot be evaluated with numpy: "
                    f"{type(exc).__name__}: {reason}"
                ) from None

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
            self.free.append(FreeParam(name, constraint, size, symbols,
                                       shared=isinstance(binding, Shared)))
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
            self._register_coefficients(name, entry)
            extra = entry.free_symbols - {self.s} - set(self.input_symbols) - \
                {sym for p in self.free if p.coefficient for sym in p.symbols}
            if extra:
                inputs = ", ".join(map(str, self.input_symbols)) or "none declared"
                raise ModelError(
                    f"{self.where}: parameter {name!r} of {self.family.name} = {binding} uses "
                    f"{sorted(map(str, extra))}; a parameter expression may use the state "
                    f"value {self.s}, declared inputs (model.input; {inputs}) and "
                    f"coefficients declared with fd.coef"
                )
        self.fixed[name] = (value, constraint)
        return value

    def _register_coefficients(self, name, entry):
        """Each `fd.coef` symbol in a parameter expression is a free real per state."""
        known = {sym for p in self.free for sym in p.symbols}
        for sym in sorted(entry.atoms(Coefficient), key=str):
            if sym in known:
                continue
            if str(sym) in RESERVED_NAMES or re.fullmatch(r"S\d+", str(sym)):
                raise ModelError(
                    f"{self.where}: coefficient {sym} in parameter {name!r} of "
                    f"{self.family.name} uses a name the compiler reserves (x, s, c, S0, ...); "
                    f"rename it"
                )
            self.free.append(FreeParam(str(sym), real, None, (sym,), coefficient=True))
            known.add(sym)

    def _log_density(self, args):
        names = [str(sym) for p in self.free for sym in p.symbols]
        clash = sorted({n for n in names if names.count(n) > 1})
        if clash:
            raise ModelError(
                f"{self.where}: the parameters of {self.family.name} give two symbols the "
                f"name {', '.join(clash)} (vector entries are named <name>_0, <name>_1, ...); "
                f"rename one"
            )
        try:
            raw = self.family.log_density(self.x, **args)
        except Exception as exc:  # a user family's code: report, never crash
            raise ModelError(
                f"{self.where}: the log-density of {self.family.name} could not be built: "
                f"{type(exc).__name__}: {exc}"
            ) from None
        # a string would be parsed by sympify into symbols; only numbers are converted
        is_number = isinstance(raw, (int, float, np.number)) and not isinstance(raw, bool)
        expr = sp.sympify(raw) if is_number else raw
        if not isinstance(expr, sp.Expr):
            raise ModelError(
                f"{self.where}: the log-density of {self.family.name} must be a sympy "
                f"expression, got {type(raw).__name__} {raw!r:.80}"
            )
        if expr.has(sp.zoo, sp.nan, sp.oo, -sp.oo):
            raise ModelError(
                f"{self.where}: the log-density of {self.family.name} is not finite: {expr}"
            )
        if expr.has(sp.I):
            raise ModelError(
                f"{self.where}: the log-density of {self.family.name}, {expr}, is complex "
                f"(it contains I); a log-density is real"
            )
        allowed = {self.x, self.s} | {sym for p in self.free for sym in p.symbols} | \
            set(self.input_symbols)
        extra = expr.free_symbols - allowed
        if extra:
            names = sorted(map(str, extra))
            clash = sorted(set(names) & {str(sym) for sym in allowed})
            hint = (f" ({', '.join(clash)} here is a new sp.Symbol, not the argument passed "
                    f"to log_density; use the arguments)" if clash else "")
            raise ModelError(
                f"{self.where}: the log-density of {self.family.name}, {expr}, uses unknown "
                f"symbols {names}; it may use only the data value, the state value and the "
                f"family's parameters{hint}"
            )
        if self.x not in expr.free_symbols:
            raise ModelError(
                f"{self.where}: the log-density of {self.family.name}, {expr}, does not depend "
                f"on the data value"
            )
        unused = [p.name for p in self.free if not set(p.symbols) & expr.free_symbols]
        if unused:
            raise ModelError(
                f"{self.where}: the log-density of {self.family.name}, {expr}, does not depend "
                f"on its free parameter {', '.join(map(repr, unused))}, which could not be "
                f"estimated; use it in log_density, or fix it to a value"
            )
        return expr

    def check_fixed(self, values: np.ndarray) -> None:
        """Fixed parameters must satisfy their constraints at every state value."""
        for name, (value, constraint) in self.fixed.items():
            entries = value if isinstance(value, list) else [value]
            if any(sp.sympify(e).free_symbols - {self.s} for e in entries):
                continue  # of inputs and coefficients: a link such as fd.sigmoid keeps it
            # one vectorised evaluation per entry over all values: a sympy substitution per
            # state took 49 s at K = 100000
            values = np.asarray(values, dtype=float)
            arr = np.stack([np.broadcast_to(np.asarray(
                sp.lambdify(self.s, sp.sympify(e), "numpy")(values), dtype=float),
                values.shape) for e in entries], axis=1)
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
        if self.shared_count:  # the states' objectives no longer separate
            names = ", ".join(p.name for p in self.free if p.shared)
            return JointNumericalMStep(
                self, reason=f"{names} shared across states: one optimisation over all states")
        # with inputs the statistics are sums over the value and the inputs together
        # (sum w u x for a regression): the same derivation, the inputs being data to it
        key = repr((sp.srepr(self.expr), [(p.name, p.constraint.name, p.size) for p in self.free],
                    [str(d) for d in self.input_centres]))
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
        # with inputs, as polynomials (`derive_closed_form`); families without keep the
        # form their cached roots were derived in
        poly = bool(self.covariates)
        try:
            raw = (*derive_closed_form(self.expr, self.free, polynomial=poly), False)
        except NoClosedFormError as exc:
            raw = str(exc)
        if self.family.support != "real":  # centring is exact only for continuous data
            return raw
        try:
            centred = (*derive_closed_form(
                self.expr, self.free, self.x, self.centre, polynomial=poly,
                input_centres=tuple(zip(self.covariates, self.input_centres, strict=True))),
                True)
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
        # evaluated state-major, (K, N, width): numpy's inner loops then run over the N
        # rows, not over K states (with K = 8, a broadcast operation is 6 times faster)
        args = [a[:, None, :] for a in self.symbol_arrays(params)] if self.free else []
        raw = self._logpdf(x[None, :, :], values[:, None, None], *args)
        full = (K, x.shape[0], self.width)
        if not (isinstance(raw, np.ndarray) and raw.shape == full and raw.dtype == float):
            raw = np.array(broadcast(raw, full))  # a constant or a partial shape: made whole
        return (raw[..., 0] if self.width == 1 else raw.sum(axis=-1)).T

    def fit(self, x, weights, values, previous, floor):
        """Weighted MLE per state; weights is (N, K); `previous` None: a moment start."""
        return self.solve(LocalRows(self, x, weights, values), values, previous, floor)

    def solve(self, reduce, values, previous, floor):
        """Weighted MLE per state from the sums ``reduce(name, *args)`` of `partial` over
        the data, wherever they are held."""
        if self.mstep is None:
            return {}
        if previous is None:
            previous = self._moment_start(reduce("moments"), floor)
        return self.mstep.solve(reduce, values, previous, floor)

    def partial(self, name: str, x, weights, values, *args):
        """One part's contribution to a sum `solve` asks for; rows x (N, width)."""
        if name == "moments":  # of the value columns, not the trailing covariates
            x = x[:, : self.width]
            return column_sums(weights), weights.T @ x, weights.T @ (x**2)
        return self.mstep.partial(name, x, weights, values, *args)

    def initial_params(self, x, weights, floor) -> dict[str, np.ndarray]:
        """A moment-based starting point for a numerical M-step."""
        return self._moment_start(self.partial("moments", x, weights, None), floor)

    def _moment_start(self, moments, floor) -> dict[str, np.ndarray]:
        w_sum, wx, wx2 = moments
        total = np.maximum(w_sum, 1e-300)[:, None]
        mean = wx / total
        var = wx2 / total - mean**2
        params = {}
        for p in self.free:
            name = p.constraint.name
            if p.coefficient or (p.size is not None and p.constraint is not simplex):
                # a coefficient (or a real vector such as logits) starts at 0: the
                # weighted GLM it belongs to is then fitted from the null model
                shape = (len(total), self.width if p.size is None else p.size)
                params[p.name] = np.zeros(shape)
            elif p.size is not None:
                params[p.name] = np.full((len(total), p.size), 1.0 / p.size)
            elif name == "positive":
                params[p.name] = np.sqrt(np.maximum(var, floor**2))
            elif name == "unit_interval":
                params[p.name] = np.full_like(mean, 0.5)
            else:
                params[p.name] = mean
        for p in self.free:  # a tied parameter starts at the states' weighted average
            if p.shared:
                share = (w_sum / max(float(np.sum(w_sum)), 1e-300))[:, None]
                pooled = np.sum(share * params[p.name], axis=0, keepdims=True)
                params[p.name] = np.broadcast_to(pooled, params[p.name].shape).copy()
        return params

    def project(self, params, floor):
        """Admissible values: floors on positive parameters keep degenerate states finite."""
        out = {}
        for p in self.free:
            arr = np.asarray(params[p.name], dtype=float)
            if p.constraint is simplex or p.size is not None:
                out[p.name] = p.constraint.project(arr, 0.0)
            else:  # the floor at the parameter's shape (broadcast_to costs where it is not)
                at = floor if np.shape(floor) == arr.shape else np.broadcast_to(floor, arr.shape)
                out[p.name] = p.constraint.project(arr, at)
        return out

    def sample(self, rng: np.random.Generator, values: np.ndarray, rows: dict,
               context=None) -> np.ndarray:
        """One draw per row: state values (n,) and that row's free parameters -> (n, width).

        `context` (the step's other draws) is unused: a plain family depends on the state
        alone."""
        if not self.family.has_sampler():
            raise ModelError(f"{self.where}: {self.family.name} has no sampler; define sample()")
        n = len(values)
        kwargs = {}
        args = [values]
        if self._uses_inputs_or_coefficients:
            inputs = (context or {}).get("inputs", {})
            for key, j in self.covariate_columns:
                if key not in inputs:
                    raise ModelError(f"{self.where}: simulating needs the input {key!r}")
                args.append(np.asarray(inputs[key], dtype=float).reshape(n, -1)[:, j])
            args += [np.asarray(rows[p.name], dtype=float).reshape(n) for p in self.free
                     if p.coefficient]
        for name in self.family.parameters:
            if name in self.fixed:
                is_vector, fns = self._fixed_fns[name]
                cols = [broadcast(fn(*args), (n,)) for fn in fns]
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
        symbols = [self.s]
        if self._uses_inputs_or_coefficients:
            symbols += self.covariates + [p.symbols[0] for p in self.free if p.coefficient]
        for name, (value, _) in self.fixed.items():
            entries = value if isinstance(value, list) else [value]
            out[name] = (isinstance(value, list),
                         [lambdify(symbols, sp.sympify(e)) for e in entries])
        return out

    @property
    def _uses_inputs_or_coefficients(self) -> bool:
        return bool(self.covariates) or any(p.coefficient for p in self.free)

    def describe_count(self) -> str:
        return str(sp.simplify(self.count))

    def describe_lines(self) -> list[str]:
        """What `fabdsl check` prints for this family, below its heading."""
        lines = [f"  log-density: {self.expr}",
                 f"  free parameters per state: {self.describe_count()}"
                 + (f"; shared across states (global): {self.shared_count}"
                    if self.shared_count else ""),
                 f"  M-step: {self.mstep_kind}"]
        if self.mstep is not None and self.mstep.kind == "closed-form":
            if self.mstep.centred:
                lines.append("    (on centred data: x is the value minus c, the state's "
                             "weighted mean"
                             + "".join(f"; {u} is the input minus {d}, its weighted mean"
                                       for u, d in zip(self.covariates, self.input_centres,
                                                       strict=True)) + ")")
            for h, S in zip(self.mstep.stats, self.mstep.S, strict=True):
                lines.append(f"    statistic {S} = sum w * ({h})")
            names = [str(sym) for sym in self.param_symbols]
            for r, root in enumerate(self.mstep.roots):
                sol = "; ".join(f"{n} = {v}" for n, v in zip(names, root, strict=True))
                lines.append(f"    root {r + 1}: {sol}")
        elif self.mstep is not None:
            lines.append(f"    ({self.mstep.reason}; L-BFGS with the sympy gradient)")
        return lines

    def bind(self, x: np.ndarray, mask: np.ndarray, weighted: bool, data=None):
        """This family's emission on data column `x` (n, T, width)."""
        from .emissions import FamilyEmission

        if self.covariates:  # the inputs as trailing columns of the rows (`data_function`)
            x = np.concatenate([x] + [_input_column(data, var, self.where)[..., j : j + 1]
                                      for var, (_, j) in zip(self._covariate_vars,
                                                             self.covariate_columns,
                                                             strict=True)], axis=-1)
        return FamilyEmission(self, x, mask, weighted)

    # ---- parameters as JSON ------------------------------------------------------------
    def complexity(self, params: dict, k: int) -> None:
        """A plain family's complexity is fixed: nothing chosen to report."""
        return None

    def state_to_json(self, params: dict, k: int) -> dict:
        """State k's free parameters: a float, or a list for vector data or parameters."""
        out = {}
        for p in self.free:
            row = np.asarray(params[p.name])[k]
            scalar = p.size is None and self.variable.space.dim is None
            out[p.name] = float(np.ravel(row)[0]) if scalar else [float(v) for v in np.ravel(row)]
        return out

    def state_from_json(self, entries: list[dict], role: str, values, source: str) -> dict:
        """Parameter arrays (K, ...) from one JSON object per state; errors name `source`."""
        from ..errors import FabdslError

        K = len(entries)
        params = {}
        for p in self.free:
            cols = []
            for r, entry in enumerate(entries):
                if p.name not in entry:
                    raise FabdslError(
                        f"{source}: state {r} (value {values[r]:g}) has no {role} parameter "
                        f"{p.name!r}"
                    )
                cols.append(np.atleast_1d(np.asarray(entry[p.name], dtype=float)))
            arr = np.array(cols)
            want = self.width if p.size is None else p.size
            if arr.shape != (K, want):
                raise FabdslError(
                    f"{source}: {role} parameter {p.name!r} needs {want} entries per state"
                )
            if p.shared and not np.allclose(arr, arr[:1]):
                raise FabdslError(
                    f"{source}: {role} parameter {p.name!r} is shared across states "
                    f"(fd.shared) but differs from state to state: {arr.ravel().tolist()}"
                )
            if not np.all(p.constraint.feasible(arr)):
                raise FabdslError(
                    f"{source}: {role} parameter {p.name!r} violates its constraint "
                    f"{p.constraint.name}"
                )
            params[p.name] = arr
        return params


def _input_column(data, var, where: str) -> np.ndarray:
    """The input (or lag) `var` of a data set, (n, T, width).

    A lag is its stream shifted by one step, with the declared start before each
    sequence's first step (a NaN at t - 1 stays NaN: the step is then missing)."""
    if var.role == "lag":
        source = var.source.key
        column = data.observations if source == "observations" else data.streams[source]
        lag = np.empty_like(column)
        lag[:, 0] = var.start
        lag[:, 1:] = column[:, :-1]
        return lag
    key = var.key
    inputs = getattr(data, "inputs", None) or {}
    if key not in inputs:
        from ..errors import DataError

        source = getattr(data, "source", "data")
        raise DataError(f"{source}: {where} uses the input {key!r}, which these data do not "
                        f"hold (a key or table column {key!r})")
    return inputs[key]


def _stable_log_sum_exp(expr: sp.Expr) -> tuple[sp.Expr, dict]:
    """log(sum_j exp(e_j)) (a term 1 is exp(0)) as m + log(sum_j exp(e_j - m)) with
    m = max_j e_j, and {m symbol: Max(e_j)}. exp of an exponent above ~709 overflows
    float64, and the coefficients of a link can get there (a separable data set drives a
    CategoricalLogits' logits to infinity); factored, the largest term is exp(0) and the
    log stays finite and exact. The expression is the same function of the parameters for
    any value of m, so its gradient at m held constant is the exact gradient (and far
    smaller than one through Max's Heaviside steps)."""
    held: dict = {}
    def exponents(arg):
        if not isinstance(arg, sp.Add) or len(arg.args) < 2:
            return None
        out = []
        for term in arg.args:
            if term == 1:
                out.append(sp.Integer(0))
            elif isinstance(term, sp.exp):
                out.append(term.args[0])
            else:
                return None
        return out

    def rewrite(e):
        eta = exponents(e.args[0])
        if eta is None:
            return e
        m = sp.Dummy(f"max{len(held)}")
        held[m] = sp.Max(*eta)
        return m + sp.log(sp.Add(*(sp.exp(x - m) for x in eta), evaluate=False))

    out = expr.replace(lambda e: isinstance(e, sp.log) and exponents(e.args[0]) is not None,
                       rewrite)
    return out, held


def _separate_logs(expr: sp.Expr) -> sp.Expr:
    """log(1 - 1/(1 + e^-z)) as -z - log(1 + e^-z), and the like: each log's argument
    over a common denominator, and the log of the quotient split. A link such as
    fd.sigmoid otherwise rounds 1 - p to 0 in float64 once |z| > 37 (log 0 = -inf); split,
    it stays finite and accurate far beyond."""
    def split(arg):
        return sp.expand_log(sp.log(sp.factor_terms(sp.together(arg))), force=True)

    return expr.replace(lambda e: isinstance(e, sp.log), lambda e: split(e.args[0]))
