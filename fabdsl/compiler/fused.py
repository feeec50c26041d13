"""Generate numba scalar functions from a family's sympy expressions, for the fused E-step.

The fused forward-backward (:mod:`fabdsl.engine.fb_fused`) evaluates the emission
log-density inside its passes and reduces the posteriors to the M-step's sufficient
statistics as they are formed, so no (n, T, K) array is written. It knows no family: it
calls two jitted scalar functions generated here from the compiled family,

- ``logpdf(xs, t, coef, k) -> float``: the log-density of row t of a sequence's data xs
  (T, width) for state k, summed over the row's entries;
- ``stats(xs, t0, nb, coef, k, g, K, out)``: ``out[m, w, k] += sum_j g[j K + k]
  h_m(xs[t0 + j, w])`` over a block of nb steps, for every statistic h_m of the
  closed-form M-step (on centred data when the M-step is centred), then the
  log-density's part free of the parameters (all of it for a family without free
  parameters), whose sum completes E_q[log f]. A step of weight 0 is skipped (its row
  may be missing, NaN). The block's sums are held in local variables and added to `out`
  once: accumulated in `out` step by step, each statistic cost a load and a store per
  step and state.

In both, everything that does not depend on the data value (the state value, the free
parameters, the centre, and every subexpression of them alone) is hoisted into per-state
coefficients ``coef[j, w, k]``, (D, width, K), computed once per E-step in numpy from the
same sympy expressions (:meth:`FusedFamily.coefficients`,
:meth:`FusedFamily.stat_coefficients`). The state is the last axis, and the width a
literal of the generated code, so that once the kernel's loop over states has the call
inlined it is a contiguous, vectorised loop (a (K, D, width) layout with a row view per
state measured 1.7x slower on the emission loop, an unknown width 9x). The per-step code
is then a few multiply-adds: for a Normal ``c0 + c1 (x + c2)^2`` instead of a logarithm
and a division per step and state, and special functions of the parameters alone
(``loggamma(alpha)``) need no numba implementation.

On top of the generated functions: `fused_kernel` describes one pass for a family (its
functions and coefficients) for the engine to run, the compiler calling no kernel;
`closed_form_params` hands a pass's sums to the family's own M-step
(``CompiledFamily.solve``) through `FusedSums`; `weighted_means` gives the centres for the
next pass of a centred family.

The generated functions are written as a module under `kernel_dir` (the cache directory's
``kernels``), named by the hash of its text, and jitted there with numba's cache on
(:mod:`fabdsl.engine.fb_modules`): another process loads them, and the engine generates
the fused pass's module beside them, so the whole E-step compiles once per machine. The
engine is handed the functions and finds their module; it does not import the compiler.

numba is optional (the ``fast`` extra); it is imported on the first generation, never at
import. A family that cannot be fused (a numerical M-step, a function numba lacks in a
data-dependent part, a mixture or linear-Gaussian family) raises `NotFusableError`, a
`NotImplementedError`, whose message says why; :func:`try_fused_functions` returns None
instead, for callers that fall back to the numpy path.
"""

from __future__ import annotations

import threading
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import sympy as sp
from sympy.printing.pycode import PythonCodePrinter

from ..engine import fb_modules
from .cache import cache_dir
from .symbolic import broadcast, lambdify

_lock = threading.Lock()
_cache: dict[str, FusedFamily] = {}  # generated functions, by the family's expressions
# the same, by family object: the key (sympy srepr) takes milliseconds, an E-step on small
# data less
_by_family: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


class NotFusableError(NotImplementedError):
    """The family cannot be evaluated by the fused kernel; the message says why."""


@dataclass(frozen=True)
class FusedFamily:
    """The jitted scalar functions of one family and how to build their coefficients.

    Attributes
    ----------
    width : int
        Data entries per row.
    logpdf : numba dispatcher
        ``logpdf(xs, t, coef, k) -> float`` with xs (T, width) and coef (n_coef, width, K)
        C-contiguous float64: state k's log-density of row t.
    stats : numba dispatcher
        ``stats(xs, t0, nb, coef, k, g, K, out)`` adds ``sum_j g[j K + k] h_m(xs[t0 + j])``
        (j < nb, steps of weight 0 skipped) to ``out[m, w, k]`` (out is
        (n_stats, width, K)), coef (n_stat_coef, width, K). Without free parameters its
        one statistic is the log-density (so that the pass gives E_q[log f]).
    n_coef, n_stats, n_stat_coef : int
        Coefficient rows of logpdf, statistics accumulated, coefficient rows of stats.
    n_mstep_stats : int
        The first statistics, the S_m of ``ClosedFormMStep.S`` in order (none without free
        parameters). The next one is
        the log-density's part free of the parameters (``sum q c(x, s)``), so that
        ``E_q[log f]`` at any parameters is the M-step's objective plus it
        (`expected_log_density`).
    centred : bool
        The M-step's statistics are of data centred per state (``ClosedFormMStep.centred``);
        then one more statistic follows those, the data itself (``sum q x``, see
        `weighted_means`).
    source : str
        The generated Python source of both functions.
    """

    width: int
    logpdf: Callable
    stats: Callable
    n_coef: int
    n_stats: int
    n_mstep_stats: int
    n_stat_coef: int
    centred: bool
    source: str
    _coef_fn: Callable
    _stat_coef_fn: Callable

    def coefficients(self, fam, values: np.ndarray, params: dict) -> np.ndarray:
        """Per-state coefficients of `logpdf`.

        Parameters
        ----------
        fam : CompiledFamily
            The family these functions were generated from.
        values : (K,) float
            State values.
        params : dict
            The family's free parameters, arrays with the state first (as
            ``CompiledFamily.symbol_arrays`` takes them); ignored without free parameters.

        Returns
        -------
        (n_coef, width, K) float, C-contiguous.
        """
        values = np.asarray(values, dtype=float)
        K = len(values)
        arrays = fam.symbol_arrays(params) if fam.free else []
        return _evaluate(self._coef_fn, self.n_coef, [values[:, None], *arrays],
                         (K, self.width))

    def stat_coefficients(self, values: np.ndarray, centres: np.ndarray | None = None
                          ) -> np.ndarray:
        """Per-state coefficients of `stats`.

        Parameters
        ----------
        values : (K,) float
            State values.
        centres : (K, width) float, optional
            The centre c_k of each state's data when the statistics are centred (any value
            gives statistics the closed-form roots accept; the state's weighted mean keeps
            them well conditioned). Ignored, and may be None, when they are not.

        Returns
        -------
        (n_stat_coef, width, K) float, C-contiguous.
        """
        values = np.asarray(values, dtype=float)
        K = len(values)
        if centres is None:
            if self.centred:
                raise ValueError("centred statistics need the centres (K, width)")
            centres = np.zeros((K, self.width))
        centres = np.asarray(centres, dtype=float)
        if centres.shape != (K, self.width):
            raise ValueError(f"centres need shape ({K}, {self.width}), got {centres.shape}")
        return _evaluate(self._stat_coef_fn, self.n_stat_coef, [values[:, None], centres],
                         (K, self.width))


def _evaluate(fn, count: int, args: list, shape: tuple[int, int]) -> np.ndarray:
    K, width = shape
    if count == 0:
        return np.zeros((0, width, K))
    with np.errstate(all="ignore"):  # an infeasible parameter gives NaN, as the numpy path
        cols = [broadcast(v, shape).T for v in fn(*args)]
    return np.ascontiguousarray(np.stack(cols), dtype=np.float64)


# --- hoisting: data-free subexpressions become coefficients ---------------------------------


class _Hoister:
    """Replace every maximal subexpression free of the data symbol by a coefficient symbol.

    Terms of a sum and factors of a product that are free of the data are merged into one
    coefficient first, so ``-log(scale) - log(2 pi) / 2`` is one number per state.
    """

    def __init__(self, x: sp.Symbol, prefix: str):
        self.x = x
        self.prefix = prefix
        self.table: dict[sp.Expr, sp.Symbol] = {}

    def coefficient(self, expr: sp.Expr) -> sp.Expr:
        if expr.is_Number:
            return expr
        if expr not in self.table:
            self.table[expr] = sp.Symbol(f"{self.prefix}{len(self.table)}", real=True)
        return self.table[expr]

    def __call__(self, expr):
        if self.x not in expr.free_symbols:
            # conditions stay as they are: the final check reports any left over
            return self.coefficient(expr) if isinstance(expr, sp.Expr) else expr
        if expr == self.x:
            return expr
        if isinstance(expr, (sp.Add, sp.Mul)):
            free = [a for a in expr.args if self.x not in a.free_symbols]
            rest = [self(a) for a in expr.args if self.x in a.free_symbols]
            if free:
                rest.append(self.coefficient(expr.func(*free)))
            return expr.func(*rest)
        return expr.func(*[self(a) for a in expr.args])


def _hoist(exprs: list[sp.Expr], x: sp.Symbol, prefix: str, what: str):
    """(data parts in x and coefficient symbols, coefficient expressions in order)."""
    hoister = _Hoister(x, prefix)
    parts = [hoister(sp.sympify(e)) for e in exprs]
    symbols = list(hoister.table.values())
    allowed = {x, *symbols}
    for p in parts:
        extra = p.free_symbols - allowed
        if extra:
            raise NotFusableError(
                f"{what}: the data-dependent part {p} keeps the symbols "
                f"{sorted(map(str, extra))} inside a condition or construct that cannot be "
                f"evaluated once per state"
            )
    return parts, symbols, list(hoister.table)


# --- code generation ------------------------------------------------------------------------


def _print(printer: PythonCodePrinter, expr, what: str) -> str:
    try:
        return printer.doprint(expr)
    except Exception as exc:  # sympy's printer: an unsupported function
        reason = (str(exc).splitlines() or [""])[0]
        raise NotFusableError(f"{what}: {expr} has no Python math equivalent ({reason})"
                              ) from None


def _cse(exprs: list[sp.Expr]):
    """(printer, cse temporaries, reduced expressions, the symbols they use) of `exprs`."""
    printer = PythonCodePrinter({"strict": True, "fully_qualified_modules": True})
    temps, reduced = sp.cse(exprs, symbols=sp.numbered_symbols("_t"), optimizations="basic")
    used = set().union(*(e.free_symbols for e in reduced),
                       *(v.free_symbols for _, v in temps)) if exprs else set()
    return printer, temps, reduced, used


def _body(exprs: list[sp.Expr], coefs: list[sp.Symbol], targets: list[str], x: sp.Symbol,
          what: str) -> list[str]:
    """Loop body over one data entry w: load x and the coefficients, cse, then `targets`."""
    printer, temps, reduced, used = _cse(exprs)
    lines = [f"        {x.name} = xs[t, w]"]
    lines += [f"        {c.name} = cr[{j}, w, k]" for j, c in enumerate(coefs) if c in used]
    lines += [f"        {t.name} = {_print(printer, v, what)}" for t, v in temps]
    lines += [target.format(_print(printer, e, what))
              for target, e in zip(targets, reduced, strict=True)]
    return lines


def _source(logpdf_parts, logpdf_coefs, stat_parts, stat_coefs, x, width: int,
            where: str) -> str:
    loop = f"    for w in range({width}):"
    lines = ["def logpdf(xs, t, cr, k):", "    total = 0.0", loop]
    lines += _body(logpdf_parts, logpdf_coefs, ["        total += {}"], x,
                   f"{where}: log-density")
    lines += ["    return total", ""]
    if stat_parts is not None:
        lines += ["def stats(xs, t0, nb, cr, k, g, K, out):", loop]
        lines += _block_body(stat_parts, stat_coefs, x, f"{where}: statistics")
        lines += ["    return", ""]
    return "\n".join(lines)


def _block_body(exprs: list[sp.Expr], coefs: list[sp.Symbol], x: sp.Symbol,
                what: str) -> list[str]:
    """The statistics' loop body over one data entry w: the coefficients loaded once, the
    sums over the block's steps in locals ``_a{m}``, then added to ``out``."""
    printer, temps, reduced, used = _cse(exprs)
    lines = [f"        {c.name} = cr[{j}, w, k]" for j, c in enumerate(coefs) if c in used]
    lines += [f"        _a{m} = 0.0" for m in range(len(exprs))]
    lines += ["        for _j in range(nb):", "            _g = g[_j * K + k]",
              "            if _g != 0.0:", f"                {x.name} = xs[t0 + _j, w]"]
    lines += [f"                {t.name} = {_print(printer, v, what)}" for t, v in temps]
    lines += [f"                _a{m} += _g * ({_print(printer, e, what)})"
              for m, e in enumerate(reduced)]
    lines += [f"        out[{m}, w, k] += _a{m}" for m in range(len(exprs))]
    return lines


def _module_text(source: str) -> str:
    """The generated functions as a module that jits them (``_CACHE``: see fb_modules)."""
    jitted = ["logpdf = _jit(logpdf)"]
    if "def stats(" in source:
        jitted.append("stats = _jit(stats)")
    # "contract": fused multiply-adds only (rounding); no assumption of finite values
    return "\n".join(["# fabdsl fused functions, generated by fabdsl.compiler.fused",
                      "import math", "", "import numba", "", source, "",
                      '_jit = numba.njit(nogil=True, cache=_CACHE, fastmath={"contract"})',
                      *jitted, ""])


def kernel_dir() -> Path | None:
    """Where generated kernels are kept for numba's cache: ``cache_dir()/kernels``, or
    None (compiled in memory, once per process) when there is no cache directory."""
    root = cache_dir()
    return None if root is None else Path(root) / "kernels"


def _jit(source: str, width: int, n_coef: int, n_stats: int, n_stat_coef: int, where: str):
    """Load the functions (from the kernel cache when there is one) and compile them now,
    on the kernel's types.

    Compiling here (not at the kernel's first call) turns an expression numba cannot type
    into a `NotFusableError` the caller can act on. With the cache, a second process loads
    them instead, and the driver's entries generated beside them (fb_fused) too.
    """
    module = fb_modules.load(_module_text(source), kernel_dir())
    logpdf = module.logpdf
    stats = getattr(module, "stats", None)
    data = np.zeros((2, width))

    def check():
        logpdf(data, 1, np.ones((n_coef, width, 2)), 1)
        if stats is not None:
            stats(data, 0, 2, np.ones((n_stat_coef, width, 2)), 1, np.full(4, 0.5), 2,
                  np.zeros((n_stats, width, 2)))

    try:
        fb_modules.call(module, check)  # a corrupt cache file is retried without it
    except Exception as exc:  # numba's typing and lowering errors have no common base
        reason = (str(exc).strip().splitlines() or [""])[0]
        raise NotFusableError(
            f"{where}: numba cannot compile the generated code ({type(exc).__name__}: "
            f"{reason})\n{source}"
        ) from None
    return logpdf, stats


def _key(fam) -> str:
    mstep = fam.mstep
    stats = None if mstep is None else (tuple(sp.srepr(h) for h in mstep.stats), mstep.centred)
    return repr((sp.srepr(fam.expr), sp.srepr(fam.x), sp.srepr(fam.s),
                 sp.srepr(fam.centre), [sp.srepr(sym) for sym in fam.param_symbols],
                 fam.width, stats))


def fused_functions(fam) -> FusedFamily:
    """The fused kernel's scalar functions for a compiled plain family.

    Parameters
    ----------
    fam : CompiledFamily
        A plain family with a closed-form M-step, or with no free parameters.

    Returns
    -------
    FusedFamily
        Generated once per distinct family (its expressions) and process, then cached.

    Raises
    ------
    NotFusableError
        The family is not a plain family, its M-step is numerical, numba is not installed,
        or a data-dependent part of its expressions has no numba implementation.
    """
    where = getattr(fam, "where", type(fam).__name__)
    if not all(hasattr(fam, a) for a in ("expr", "x", "s", "param_symbols", "mstep")):
        raise NotFusableError(f"{where}: {type(fam).__name__} is not a plain family")
    mstep = fam.mstep
    if mstep is not None and getattr(mstep, "kind", None) != "closed-form":
        reason = getattr(mstep, "reason", "")
        raise NotFusableError(
            f"{where}: the M-step of {fam.family.name} is {mstep.kind}"
            + (f" ({reason})" if reason else "")
            + "; the fused kernel reduces posteriors to closed-form statistics only"
        )
    if getattr(fam, "covariates", None):
        raise NotFusableError(
            f"{where}: {fam.family.name} uses the inputs "
            f"{', '.join(map(str, fam.covariates))}; the fused kernel reads the value alone")
    known = _by_family.get(fam)
    if known is not None:
        return known
    if not _numba_available():
        raise NotFusableError("the fused kernel needs numba (pip install 'fabdsl[fast]')")
    key = _key(fam)
    with _lock:
        if key not in _cache:
            _cache[key] = _generate(fam, where)
        _by_family[fam] = _cache[key]
        return _cache[key]


def _numba_available() -> bool:
    try:
        import numba  # noqa: F401
    except Exception:  # a broken install (e.g. numpy too new for it) counts as absent
        return False
    return True


def try_fused_functions(fam) -> FusedFamily | None:
    """`fused_functions`, or None where the family cannot be fused."""
    try:
        return fused_functions(fam)
    except NotFusableError:
        return None


def _generate(fam, where: str) -> FusedFamily:
    x, s = fam.x, fam.s
    logpdf_parts, logpdf_coefs, logpdf_exprs = _hoist([fam.expr], x, "_c",
                                                      f"{where}: log-density")
    coef_fn = lambdify([s, *fam.param_symbols], logpdf_exprs)
    mstep = fam.mstep
    # without free parameters the one statistic is the log-density itself, whose sum is
    # E_q[log f] (`expected_log_density`)
    centred = bool(mstep is not None and mstep.centred)
    # centred statistics are of y = x - c: the centre is hoisted like a parameter
    stats = [sp.sympify(h).subs(x, x - fam.centre) if centred else sp.sympify(h)
             for h in [*(mstep.stats if mstep is not None else []),
                       _parameter_free_part(fam, centred)]]
    n_mstep = len(mstep.stats) if mstep is not None else 0
    if centred:
        stats.append(x)  # sum q x: the weighted means, to centre the next pass at
    stat_parts, stat_coefs, stat_exprs = _hoist(stats, x, "_d", f"{where}: statistics")
    stat_fn = lambdify([s, fam.centre], stat_exprs)
    n_stats, n_stat_coef = len(stat_parts), len(stat_coefs)
    source = _source(logpdf_parts, logpdf_coefs, stat_parts, stat_coefs, x, fam.width, where)
    logpdf, stats_jit = _jit(source, fam.width, len(logpdf_coefs), n_stats, n_stat_coef,
                             where)
    return FusedFamily(fam.width, logpdf, stats_jit, len(logpdf_coefs), n_stats, n_mstep,
                       n_stat_coef, centred, source, coef_fn, stat_fn)


def _parameter_free_part(fam, centred: bool) -> sp.Expr:
    """The terms of the log-density (in the M-step's data variable) free of every
    parameter: what the M-step's objective, sum_m g_m(theta) S_m, leaves out."""
    x = fam.x
    expr = fam.expr.subs(x, x + fam.centre) if centred else fam.expr
    params = set(fam.param_symbols) | ({fam.centre} if centred else set())
    expanded = sp.expand(sp.expand_log(expr, force=True))
    return sum((t for t in sp.Add.make_args(expanded) if not t.free_symbols & params),
               sp.Integer(0))


# --- a whole E-step, and the M-step from its sums --------------------------------------------


def fused_kernel(fam, values: np.ndarray, params: dict,
                 centres: np.ndarray | None = None) -> dict:
    """What the engine's fused pass needs of a family at one parameter set.

    The compiler describes; the engine runs: the returned keywords go to
    :func:`fabdsl.engine.fb_fused.fused_forward_backward` with the data and the chain.

    Parameters
    ----------
    fam : CompiledFamily
        The emission's family (see `fused_functions` for which can be fused).
    values : (K,) float
        State values.
    params : dict
        The family's free parameters (arrays with the state first).
    centres : (K, width) float, optional
        Required when the M-step is centred: where to centre each state's statistics. Any
        value is exact; near the state's weighted mean they are well conditioned (the
        previous pass's, `weighted_means`, or a location parameter).

    Returns
    -------
    dict
        ``logpdf`` and ``coef``; with M-step statistics also ``stats``, ``stat_coef`` and
        ``n_stats``: the pass's ``stats[m]`` for m < ``n_mstep_stats`` is then S_m of
        ``fam.mstep.S``, taken at `centres` if centred, and (centred only) the weighted
        data sums follow.
    """
    fused = fused_functions(fam)
    kernel = {"logpdf": fused.logpdf, "coef": fused.coefficients(fam, values, params)}
    if fused.stats is not None:
        if fused.centred and centres is None:
            raise ValueError(f"{fam.where}: the statistics are centred; pass the centres")
        kernel.update(stats=fused.stats, stat_coef=fused.stat_coefficients(values, centres),
                      n_stats=fused.n_stats)
    return kernel


def weighted_means(fam, result, fallback: np.ndarray) -> np.ndarray:
    """(K, width) posterior-weighted data means of a centred family's fused pass.

    States without observed weight get `fallback`'s rows. These are the centres
    ``ClosedFormMStep`` would use for this pass's posterior; for the next pass they are
    one iteration old, which changes nothing but the conditioning.
    """
    fused = fused_functions(fam)
    if not fused.centred:
        raise ValueError(f"{fam.where}: the statistics are not centred")
    total = result.observed_occupancy[:, None]
    sums = result.stats[fused.n_mstep_stats + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(total > 0, sums / np.where(total > 0, total, 1.0), fallback)


class FusedSums:
    """``reduce(name, *args)`` for ``CompiledFamily.solve``, from one fused pass.

    `solve` asks for the sums of the family's ``partial``: "centres" (each state's weight
    and weighted data sum, whose ratio is where the statistics are centred) and then
    "statistics" at those centres. The pass took its statistics at centres fixed before
    it, so "centres" returns sums whose ratio is those centres (any centre gives the exact
    M-step; see `fused_kernel`), and "statistics" checks that it is asked for them.
    """

    def __init__(self, fam, result, centres: np.ndarray | None):
        self.fused = fused_functions(fam)
        self.result = result
        K = len(result.occupancy)
        self.centres = np.zeros((K, fam.width)) if centres is None else np.asarray(centres)
        self.where = fam.where

    def __call__(self, name: str, *args):
        total = self.result.observed_occupancy
        if name == "centres":
            return total, total[:, None] * self.centres
        if name == "statistics":
            asked = np.asarray(args[0]) if args else np.zeros_like(self.centres)
            used = np.broadcast_to(total[:, None] > 1e-250, asked.shape)
            scale = np.maximum(np.abs(self.centres), 1.0)
            if self.fused.centred and np.any(np.abs(asked - self.centres)[used]
                                             > 1e-12 * scale[used]):
                raise ValueError(f"{self.where}: statistics asked for at other centres than "
                                 f"the fused pass took them at")
            return list(self.result.stats[: self.fused.n_mstep_stats])
        raise ValueError(
            f"{self.where}: the fused pass has no sum {name!r} (the M-step from fused "
            f"statistics needs the previous parameters)"
        )


def expected_log_density(fam, result, values: np.ndarray, centres: np.ndarray | None,
                         params: dict) -> float:
    """sum_{i,t,k} q log f(x_{i,t} | state k) at `params`, with q the posterior of the
    fused pass `result`: the M-step's objective on its statistics plus the
    parameter-free statistic; no pass over the data."""
    fused = fused_functions(fam)
    mstep = fam.mstep
    free = float(np.sum(result.stats[fused.n_mstep_stats]))
    if mstep is None:  # the log-density is its parameter-free part
        return free
    K = len(values)
    stats = list(result.stats[: fused.n_mstep_stats])
    if centres is None:
        centres = np.zeros((K, fam.width))
    with np.errstate(all="ignore"):
        objective = broadcast(mstep._objective_fn(*stats, np.asarray(values, float)[:, None],
                                                  centres, *fam.symbol_arrays(params)),
                              (K, fam.width))
    return float(np.sum(objective) + free)


def closed_form_params(fam, result, values: np.ndarray, centres: np.ndarray | None,
                       previous: dict, floor) -> dict:
    """The family's own M-step (``CompiledFamily.solve``) on the sums of one fused pass.

    Parameters
    ----------
    fam : CompiledFamily
        A family with a closed-form M-step (or none: then ``{}``).
    result : FusedResult
        Of a fused pass (`fused_kernel`) on this family.
    values : (K,) float
        State values.
    centres : (K, width) float or None
        The centres passed to `fused_kernel` (None if the statistics are not centred).
    previous : dict
        The current parameters, kept where a state has no usable root.
    floor : float or (width,) float
        Floor of positive parameters (``FamilyEmission.floor``).

    Returns
    -------
    dict
        The new free parameters, arrays with the state first: what ``fam.fit`` returns for
        the same posterior.
    """
    if fam.mstep is None:
        return {}
    if previous is None:
        raise ValueError(f"{fam.where}: the M-step from fused statistics needs the previous "
                         f"parameters")
    return fam.solve(FusedSums(fam, result, centres), np.asarray(values, dtype=float),
                     previous, floor)
