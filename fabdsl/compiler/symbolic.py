"""Sympy helpers: vectorised code generation and the split of a log-density into
sufficient statistics (data part x parameter part)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import sympy as sp


class NoClosedFormError(Exception):
    """The log-density does not split into data x parameter terms, or its stationary
    equations have no usable solution; the reason is the message."""


def lambdify(args: Sequence[sp.Symbol], expr):
    """Lambdify with common-subexpression elimination; returns a numpy function.

    scipy's namespace only where the expression needs a special function from it
    (``loggamma``, ``besseli``, ...): importing scipy.special takes about 0.3 s, a third
    of the time to load a model without one. A constant expression comes back from
    sympy as a bare scalar; callers broadcast.
    """
    modules = ["scipy", "numpy"] if _needs_scipy(expr) else ["numpy"]
    return sp.lambdify(list(args), expr, modules=modules, cse=True)


def _needs_scipy(expr) -> bool:
    """Whether scipy's printer writes any of `expr` (an expression, or nested sequences
    and matrices of them) with a scipy function; its constants (``pi``) are numpy's too."""
    if isinstance(expr, (list, tuple, sp.MatrixBase)):
        return any(_needs_scipy(e) for e in expr)
    from sympy.printing.numpy import SciPyPrinter

    code = SciPyPrinter({"strict": False}).doprint(sp.sympify(expr))
    return "scipy." in code.replace("scipy.constants.", "")


def split_statistics(expr: sp.Expr, params: Sequence[sp.Symbol]):
    """Write ``expr = const + sum_m g_m(params) * h_m(data)``.

    Returns ``(stats, coefs)``: the distinct data parts h_m (any expression free of the
    parameters) and their parameter coefficients g_m. Raises `NoClosedFormError` when a term
    mixes data and parameters inside one factor (``|x - loc|``, say).
    """
    params = set(params)
    expanded = sp.expand(sp.expand_log(expr, force=True))
    grouped: dict[sp.Expr, sp.Expr] = {}
    for term in sp.Add.make_args(expanded):
        if not (term.free_symbols & params):
            continue  # constant for the M-step
        param_part, data_part = sp.Integer(1), sp.Integer(1)
        for factor in sp.Mul.make_args(term):
            has_param = bool(factor.free_symbols & params)
            has_data = bool(factor.free_symbols - params)
            if has_param and has_data:
                raise NoClosedFormError(f"the factor {factor} mixes data and parameters")
            if has_param or factor.is_number:
                param_part *= factor
            else:
                data_part *= factor
        grouped[data_part] = grouped.get(data_part, sp.Integer(0)) + param_part
    stats = list(grouped)
    return stats, [grouped[h] for h in stats]


def broadcast(value, shape) -> np.ndarray:
    """A lambdified result at the full shape (a constant expression returns a scalar), to
    be read only: a float array of that shape already is returned as it is, without
    numpy's broadcast_to (a few us a call, a dozen calls an M-step)."""
    if type(value) is np.ndarray and value.shape == shape and value.dtype == np.float64:
        return value
    return np.broadcast_to(np.asarray(value, dtype=float), shape)
