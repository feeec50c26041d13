"""The compiler's lambdify: scipy's namespace exactly where an expression needs a scipy
function, and the same values as scipy either way (an array in, an array out)."""

import numpy as np
import pytest
import sympy as sp
from scipy import special

from fabdsl.compiler.symbolic import _needs_scipy, lambdify

x = sp.Symbol("x")
CASES = {
    "erf": (sp.erf(x), special.erf, True),
    "log-gamma": (sp.loggamma(x + 1), lambda v: special.gammaln(v + 1), True),
    "gamma": (sp.gamma(x), special.gamma, True),
    "Bessel I0": (sp.besseli(0, x), lambda v: special.iv(0, v), True),
    "digamma": (sp.digamma(x), special.digamma, True),
    "factorial": (sp.factorial(x), special.factorial, True),
    "a Normal log-density": (-x**2 / 2 - sp.log(2 * sp.pi) / 2,
                             lambda v: -v**2 / 2 - np.log(2 * np.pi) / 2, False),
    "abs and max": (sp.Abs(x) + sp.Max(x, 1), lambda v: np.abs(v) + np.maximum(v, 1), False),
    "a list of both": ([sp.exp(x), sp.erf(x)], lambda v: [np.exp(v), special.erf(v)], True),
}


@pytest.mark.parametrize("name", list(CASES))
def test_scipy_only_where_needed(name):
    expr, reference, needs = CASES[name]
    assert _needs_scipy(expr) is needs
    v = np.array([0.5, 1.5, 3.0, 7.25])
    got = lambdify([x], expr)(v)
    np.testing.assert_allclose(np.asarray(got), np.asarray(reference(v)), rtol=1e-14)
