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


# ---- Bernoulli, Gamma, LogNormal: log-density, M-step, count ----------------------------

CASES = {
    "bernoulli": (lambda: fd.Bernoulli(p=fd.free()), fd.Discrete(2), ("p",),
                  lambda x, p: stats.bernoulli.logpmf(x, p[0]),
                  lambda rng, n: (rng.random(n) < 0.3).astype(float)),
    "gamma": (lambda: fd.Gamma(), fd.Real(), ("shape", "rate"),
              lambda x, p: stats.gamma.logpdf(x, p[0], scale=1 / p[1]),
              lambda rng, n: rng.gamma(2.5, 1 / 1.5, n)),
    "lognormal": (lambda: fd.LogNormal(), fd.Real(), ("loc", "scale"),
                  lambda x, p: stats.lognorm.logpdf(x, p[1], scale=np.exp(p[0])),
                  lambda rng, n: rng.lognormal(0.4, 0.7, n)),
}
PARAMS = {"bernoulli": [[0.2], [0.5], [0.9]],
          "gamma": [[0.7, 2.0], [2.5, 1.5], [9.0, 0.3]],
          "lognormal": [[-1.0, 0.3], [0.4, 0.7], [2.0, 1.5]]}


@pytest.mark.parametrize("name", sorted(CASES))
def test_log_density_matches_scipy(name):
    make, space, names, scipy_logpdf, draw = CASES[name]
    fam = compiled_observation(make(), space)
    x = draw(np.random.default_rng(0), 50)[:, None]
    table = np.array(PARAMS[name])
    params = {n: table[:, [j]] for j, n in enumerate(names)}
    got = fam.log_density(x, np.arange(1.0, 4.0), params)
    for k in range(3):
        np.testing.assert_allclose(got[:, k], scipy_logpdf(x[:, 0], table[k]), rtol=1e-10,
                                   atol=1e-12)
    assert int(fam.count) == len(names)  # every parameter free: one each per state


@pytest.mark.parametrize("name", sorted(CASES))
def test_mstep_matches_a_numerical_optimiser(name):
    make, space, names, scipy_logpdf, draw = CASES[name]
    rng = np.random.default_rng(7)
    fam = compiled_observation(make(), space)
    x = draw(rng, 300)[:, None]
    w = rng.dirichlet(np.ones(3), size=300)
    fitted = fam.fit(x, w, np.arange(1.0, 4.0), None, np.full(1, 1e-6))
    # unconstrained coordinates: logit p; log shape, log rate; loc, log scale
    to_params = {"bernoulli": lambda u: [1 / (1 + np.exp(-u[0]))],
                 "gamma": lambda u: np.exp(u), "lognormal": lambda u: [u[0], np.exp(u[1])]}
    for k in range(3):
        def negative(u, k=k):
            return -np.sum(w[:, k] * scipy_logpdf(x[:, 0], to_params[name](u)))
        best = to_params[name](optimize.minimize(negative, np.zeros(len(names)),
                                                 method="Nelder-Mead",
                                                 options={"xatol": 1e-9, "fatol": 1e-12,
                                                          "maxiter": 20000}).x)
        got = [float(np.ravel(fitted[n])[k]) for n in names]
        np.testing.assert_allclose(got, best, rtol=1e-3)


@pytest.mark.parametrize("family, value, needs", [
    (lambda: fd.Poisson(), 2.5, "counts"), (lambda: fd.Gamma(), 0.0, "positive"),
    (lambda: fd.LogNormal(), -1.0, "positive"), (lambda: fd.Bernoulli(), 2.0, "0 or 1")])
def test_a_value_outside_the_familys_domain_is_named(family, value, needs):
    m = fd.Model("one", states=2)
    o = m.observation(fd.Real())
    m.observe(o, family())
    x = np.ones((2, 3))
    x[1, 2] = value
    with pytest.raises(fd.DataError, match=rf"'observations' at sequence 1, step 2 is "
                                           rf"{value:g}; the declared \w+ family needs {needs}"):
        fd.load_data({"observations": x}, m)


def test_a_gamma_hmm_recovers_its_states():
    m = fd.Model("gamma-hmm", states=fd.States(max=4))
    o = m.observation(fd.Real())
    m.observe(o, fd.Gamma())
    m.transition(fd.Tabular())
    truth = {"states": [{"value": 1, "observation": {"shape": 2.0, "rate": 2.0}},
                        {"value": 2, "observation": {"shape": 8.0, "rate": 1.0}}],
             "transition": {"probs": [[0.9, 0.1], [0.1, 0.9]]}}
    arrays = fd.simulate(m, truth, n=10, T=50, seed=0)
    result = fd.fit(m, arrays, criterion="fic", seed=0)
    assert result.n_states == 2
    shapes = sorted(float(s["observation"]["shape"]) for s in result.parameters()["states"])
    np.testing.assert_allclose(shapes, [2.0, 8.0], rtol=0.25)
