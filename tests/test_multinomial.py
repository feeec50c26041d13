"""`fd.Multinomial`, counts of d categories per step (issue 13): log-density against
scipy, the M-step against a numerical optimiser, the count d - 1, recovery."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import optimize, stats

import fabdsl as fd
from fabdsl.errors import DataError, ModelError


def counts_model(d=3, max_states=5, trials=30):
    m = fd.Model("counts", states=fd.States(max=max_states))
    o = m.observation(fd.Real(d))
    m.observe(o, fd.Multinomial(trials=trials))
    m.transition(fd.Tabular())
    m.initial(fd.Learned())
    return fd.load_model(m)


def test_log_density_matches_scipy_and_the_count_is_d_minus_1():
    rng = np.random.default_rng(0)
    c = counts_model(4, 3)
    assert c.observation.count == 3
    x = np.stack([rng.multinomial(n, [0.1, 0.2, 0.3, 0.4]) for n in rng.integers(0, 25, 12)])
    x = x.reshape(2, 6, 4).astype(float)
    em = c.bind(fd.load_data({"observations": x}, c)).emissions[0]
    assert em.n_free() == 3
    probs = rng.dirichlet(np.ones(4), size=3)
    got = em.log_density({"probs": probs}, np.arange(3.0))
    rows = x.reshape(-1, 4)
    for k in range(3):
        want = stats.multinomial.logpmf(rows, rows.sum(axis=1), probs[k])
        np.testing.assert_allclose(got[..., k].ravel(), want, rtol=1e-10)


def test_mstep_matches_a_numerical_optimiser():
    rng = np.random.default_rng(1)
    c = counts_model(3, 2)
    x = np.stack([rng.multinomial(n, [0.2, 0.5, 0.3]) for n in rng.integers(1, 40, 200)])
    x = x[None].astype(float)
    em = c.bind(fd.load_data({"observations": x}, c)).emissions[0]
    w = rng.dirichlet(np.ones(2), size=(1, 200))
    fitted = em.mstep(w, np.arange(2.0), None)["probs"]
    for k in range(2):
        def negative(u, k=k):
            p = np.exp(np.append(u, 0.0))
            p /= p.sum()
            return -np.sum(w[0, :, k] * stats.multinomial.logpmf(x[0], x[0].sum(axis=1), p))
        u = optimize.minimize(negative, np.zeros(2), method="BFGS", options={"gtol": 1e-9}).x
        p = np.exp(np.append(u, 0.0))
        np.testing.assert_allclose(fitted[k], p / p.sum(), atol=1e-5)


def test_states_of_count_profiles_are_recovered():
    c = counts_model(3)
    truth = {"states": [{"value": 1, "observation": {"probs": [0.6, 0.3, 0.1]}},
                        {"value": 2, "observation": {"probs": [0.2, 0.3, 0.5]}}],
             "transition": {"probs": [[0.9, 0.1], [0.1, 0.9]]}, "initial": {"probs": [0.5, 0.5]}}
    arrays = fd.simulate(c, truth, n=10, T=40, seed=0)
    assert np.all(arrays["observations"].sum(axis=-1) == 30)
    result = fd.fit(c, arrays, criterion="fic", seed=0)
    assert result.n_states == 2
    probs = sorted((s["observation"]["probs"] for s in result.parameters()["states"]),
                   key=lambda p: -p[0])
    np.testing.assert_allclose(probs, [[0.6, 0.3, 0.1], [0.2, 0.3, 0.5]], atol=0.03)


def test_bad_declarations_and_counts_are_named():
    m = fd.Model("bad", states=2)
    o = m.observation(fd.Real())
    m.observe(o, fd.Multinomial())
    with pytest.raises(ModelError, match="Multinomial needs fd.Real\\(d\\) with d >= 2"):
        fd.load_model(m)
    c = counts_model(3, 2)
    x = np.ones((1, 3, 3))
    x[0, 1, 2] = 1.5
    with pytest.raises(DataError, match="at sequence 0, step 1 is 1.5; the declared "
                                        "Multinomial family needs counts"):
        fd.load_data({"observations": x}, c)
