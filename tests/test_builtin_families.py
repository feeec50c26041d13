"""Built-in families of issue 13 against scipy (log-density) and a numerical optimiser
(M-step), and their free-parameter counts against a hand count."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import optimize, stats

import fabdsl as fd


def compiled_observation(family, space=None):
    m = fd.Model("one", states=fd.States(max=3))
    o = m.observation(space or fd.Real())
    m.observe(o, family)
    return fd.load_model(m).observation


def test_poisson_log_density_matches_scipy():
    fam = compiled_observation(fd.Poisson(rate=fd.free()))
    x = np.arange(0, 40, dtype=float)[:, None]
    rates = np.array([[0.5], [7.0], [31.0]])
    got = fam.log_density(x, np.arange(1.0, 4.0), {"rate": rates})
    want = stats.poisson.logpmf(x, rates[:, 0][None, :])
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)
    assert int(fam.count) == 1  # one rate per state


def test_poisson_mstep_matches_a_numerical_optimiser():
    rng = np.random.default_rng(4)
    fam = compiled_observation(fd.Poisson(rate=fd.free()))
    x = rng.poisson(9.0, size=(400, 1)).astype(float)
    w = rng.dirichlet(np.ones(3), size=400)
    fitted = fam.fit(x, w, np.arange(1.0, 4.0), None, np.full(1, 1e-3))["rate"][:, 0]
    for k in range(3):
        def negative(log_rate, k=k):
            return -np.sum(w[:, k] * stats.poisson.logpmf(x[:, 0], np.exp(log_rate[0])))
        best = optimize.minimize(negative, [0.0], method="BFGS").x[0]
        assert fitted[k] == pytest.approx(np.exp(best), rel=1e-5)
