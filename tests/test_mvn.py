"""`fd.MultivariateNormal`, the full-covariance Normal on Real(d) (issue 13): log-density
against scipy, the closed-form M-step against a numerical optimiser, D = d + d(d+1)/2,
and recovery of states that differ only in their correlation."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import optimize, stats

import fabdsl as fd
from fabdsl.errors import ModelError


def mvn_model(d=2, max_states=5):
    m = fd.Model("mvn", states=fd.States(max=max_states))
    o = m.observation(fd.Real(d))
    m.observe(o, fd.MultivariateNormal())
    m.transition(fd.Tabular())
    m.initial(fd.Learned())
    return fd.load_model(m)


def spd(rng, d):
    a = rng.normal(size=(d, d))
    return a @ a.T + 0.5 * np.eye(d)


@pytest.mark.parametrize("d", [2, 3, 5])
def test_the_count_is_d_plus_d_d_plus_1_over_2(d):
    c = mvn_model(d)
    assert c.observation.count == d + d * (d + 1) // 2
    data = fd.load_data({"observations": np.zeros((1, 4, d))}, c)
    assert c.bind(data).emissions[0].n_free() == {2: 5, 3: 9, 5: 20}[d]


def test_log_density_matches_scipy():
    rng = np.random.default_rng(0)
    c = mvn_model(3, 3)
    x = rng.normal(size=(2, 7, 3))
    em = c.bind(fd.load_data({"observations": x}, c)).emissions[0]
    loc = rng.normal(size=(3, 3))
    cov = np.stack([spd(rng, 3) for _ in range(3)])
    got = em.log_density({"loc": loc, "cov": cov}, np.arange(3.0))
    for k in range(3):
        want = stats.multivariate_normal(loc[k], cov[k]).logpdf(x.reshape(-1, 3))
        np.testing.assert_allclose(got[..., k].ravel(), want, rtol=1e-10)


def test_mstep_matches_a_numerical_optimiser():
    rng = np.random.default_rng(1)
    c = mvn_model(2, 2)
    x = rng.multivariate_normal([1.0, -2.0], [[2.0, 0.7], [0.7, 0.5]], size=(1, 300))
    em = c.bind(fd.load_data({"observations": x}, c)).emissions[0]
    w = rng.dirichlet(np.ones(2), size=(1, 300))
    fitted = em.mstep(w, np.arange(2.0), None)
    for k in range(2):
        def negative(u, k=k):  # loc and a Cholesky factor with a log diagonal
            L = np.array([[np.exp(u[2]), 0.0], [u[3], np.exp(u[4])]])
            return -np.sum(w[0, :, k] * stats.multivariate_normal(u[:2], L @ L.T)
                           .logpdf(x[0]))
        u = optimize.minimize(negative, np.zeros(5), method="BFGS", options={"gtol": 1e-9}).x
        L = np.array([[np.exp(u[2]), 0.0], [u[3], np.exp(u[4])]])
        np.testing.assert_allclose(fitted["loc"][k], u[:2], atol=1e-4)
        np.testing.assert_allclose(fitted["cov"][k], L @ L.T, atol=1e-4)


def test_states_that_differ_only_in_correlation_are_recovered():
    c = mvn_model(2)
    truth = {"states": [
        {"value": 1, "observation": {"loc": [0, 0], "cov": [[1, 0.8], [0.8, 1]]}},
        {"value": 2, "observation": {"loc": [0, 0], "cov": [[1, -0.8], [-0.8, 1]]}}],
        "transition": {"probs": [[0.9, 0.1], [0.1, 0.9]]}, "initial": {"probs": [0.5, 0.5]}}
    arrays = fd.simulate(c, truth, n=20, T=50, seed=0)
    result = fd.fit(c, arrays, criterion="fic", seed=0)
    assert result.n_states == 2
    corr = sorted(s["observation"]["cov"][0][1] for s in result.parameters()["states"])
    np.testing.assert_allclose(corr, [-0.8, 0.8], atol=0.1)
    # a diagonal Normal needs more states (it tiles each correlated cloud) and loses
    m = fd.Model("diag", states=fd.States(max=5))
    o = m.observation(fd.Real(2))
    m.observe(o, fd.Normal())
    m.transition(fd.Tabular())
    m.initial(fd.Learned())
    diagonal = fd.fit(m, {"observations": arrays["observations"]}, criterion="fic", seed=0)
    assert diagonal.n_states > 2 and diagonal.wfic < result.wfic


def test_a_scalar_space_and_a_bad_covariance_are_named():
    m = fd.Model("bad", states=2)
    o = m.observation(fd.Real())
    m.observe(o, fd.MultivariateNormal())
    with pytest.raises(ModelError, match="MultivariateNormal needs a real vector space"):
        fd.load_model(m)
    c = mvn_model(2, 2)
    bad = {"states": [{"value": 1, "observation": {"loc": [0, 0], "cov": [[1, 2], [2, 1]]}}],
           "transition": {"probs": [[1.0]]}, "initial": {"probs": [1.0]}}
    with pytest.raises(fd.FabdslError, match="symmetric positive-definite 2 x 2"):
        fd.simulate(c, bad, n=1, T=2)


def test_a_constant_column_still_gives_a_positive_definite_covariance():
    """Found by tests/test_fuzz_models.py: on identical rows the data's spread is rounding
    noise (~1e-17), the eigenvalue floor from it ~1e-40, below the rounding of the
    rebuilt covariance, and Cholesky raised LinAlgError inside the fit. Every eigenvalue
    is now also at least 1e-10 of the largest."""
    from fabdsl.compiler.mvn import _floored

    model = fd.Model("mvn-constant", states=2)
    o = model.observation(fd.Real(dim=2))
    model.observe(o, fd.MultivariateNormal())
    x = np.tile([1.200338, 0.177259], (4, 2, 1))
    for criterion in ("ml", "fic"):
        result = fd.fit(model, {"observations": x}, criterion=criterion, restarts=1,
                        max_iter=5)
        assert np.isfinite(result.train_log_likelihood)
    rng = np.random.default_rng(0)
    a = rng.normal(size=(3, 2, 2)) * 1e-9
    cov = _floored(np.einsum("kij,klj->kil", a, a) + np.diag([1.0, 0.0]), 1e-40)
    vals = np.linalg.eigvalsh(cov)
    assert np.all(vals >= 0.99e-10 * vals[:, -1:])
    np.linalg.cholesky(cov)  # positive definite
