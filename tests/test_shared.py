"""Parameters tied across states, `fd.shared(constraint)`: one value for every state,
counted once in the global penalty group, fitted by one optimisation over all states.

Checked against the pooled closed form (a Normal with a shared scale), scipy.optimize on
the same weighted objective written with scipy.stats (a Gamma with a shared shape), a hand
count of the penalty, and recovery of a simulated Markov-switching regression.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from recovery import assert_observations_recovered
from scipy import optimize, stats
from test_monotonic import assert_rising_path, fic_path

import fabdsl as fd
from fabdsl.compiler.model import compile_model
from fabdsl.engine.fabps import Engine, FitOptions
from fabdsl.errors import FabdslError, ModelError
from fabdsl.io.data import dataset_from_arrays

TRUTH = json.load(open("examples/switching_regression.truth.json"))


def normal_shared_scale(K=3):
    m = fd.Model("tied", states=K)
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=fd.free(), scale=fd.shared(fd.positive)))
    return m


def weights(rng, N, K):
    return rng.dirichlet(np.ones(K), size=N) * rng.uniform(0.3, 1.2, size=(N, 1))


def test_a_shared_scale_is_the_pooled_weighted_sd():
    fam = compile_model(normal_shared_scale()).observation
    rng = np.random.default_rng(0)
    N, K = 400, 3
    x = np.concatenate([rng.normal(m, 0.8, N // 4) for m in (-2, 0, 1, 3)])[:, None]
    w = weights(rng, len(x), K)
    got = fam.fit(x, w, np.arange(1.0, K + 1), None, np.full(1, 1e-3))
    mu = (w.T @ x[:, 0]) / w.sum(axis=0)
    sd = np.sqrt(np.sum(w * (x - mu[None, :]) ** 2) / w.sum())
    np.testing.assert_allclose(got["loc"][:, 0], mu, rtol=1e-6)
    np.testing.assert_allclose(got["scale"][:, 0], sd, rtol=1e-6)


def test_a_shared_gamma_shape_matches_an_optimiser():
    m = fd.Model("gamma-tied", states=2)
    o = m.observation(fd.Real())
    m.observe(o, fd.Gamma(shape=fd.shared(), rate=fd.free()))
    fam = compile_model(m).observation
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.gamma(2.0, 1.0, 200), rng.gamma(2.0, 0.25, 200)])
    w = weights(rng, len(x), 2)
    got = fam.fit(x[:, None], w, np.array([1.0, 2.0]), None, np.full(1, 1e-3))

    def nll(t):  # log shape, log rate_1, log rate_2
        a, r = np.exp(t[0]), np.exp(t[1:])
        return -sum(np.sum(w[:, k] * stats.gamma.logpdf(x, a, scale=1 / r[k]))
                    for k in range(2))

    ref = np.exp(optimize.minimize(nll, np.zeros(3), method="Nelder-Mead",
                                   options={"xatol": 1e-10, "fatol": 1e-12,
                                            "maxiter": 20000}).x)
    assert np.all(got["shape"] == got["shape"][0])
    np.testing.assert_allclose([got["shape"][0, 0], *got["rate"][:, 0]], ref, rtol=1e-5)


def test_the_shared_parameter_is_counted_once_in_the_global_group():
    cm = fd.load_model("models/switching_regression.py")
    counts = cm.counts()
    assert counts["observation"] == 2  # b0, b1 per state
    assert counts["global observation"] == 1  # the one scale
    arrays = fd.simulate(cm, TRUTH, n=4, T=30, seed=0)
    arrays["observations"][0, 3] = np.nan  # a missing step explains nothing
    engine = Engine(cm.bind(dataset_from_arrays(cm, arrays)), FitOptions(criterion="fic"))
    # (D / 2) log N with N the observed steps; the tabular transition and uniform p0 add 0
    assert engine.global_penalty(2) == pytest.approx(0.5 * np.log(4 * 30 - 1), rel=1e-12)
    assert [e.n_free() for e in engine.p.emissions] == [2]


def test_switching_regression_recovers_the_regimes_and_the_shared_scale():
    m = fd.load_model("models/switching_regression.py")
    data = fd.simulate(m, TRUTH, n=10, T=100, seed=0)
    r = fd.fit(m, data, criterion="fic", seed=0, restarts=1, max_states=3)
    assert r.n_states == 2
    rows = assert_observations_recovered(r, TRUTH, "b0", ["b0", "b1"], atol=0.1)
    assert rows[0]["scale"] == rows[1]["scale"]
    assert rows[0]["scale"] == pytest.approx(0.5, abs=0.05)


def test_the_criterion_never_decreases_with_a_shared_parameter():
    cm = compile_model(normal_shared_scale(4))
    rng = np.random.default_rng(3)
    obs = np.where(rng.random((8, 40)) < 0.5, rng.normal(-1, 0.7, (8, 40)),
                   rng.normal(1.5, 0.7, (8, 40)))
    state = fic_path(cm, {"observations": obs}, 25)
    assert state.K == 4
    assert_rising_path(state, 25)
    scale = state.params["emissions"][0]["scale"]
    assert np.all(scale == scale[0])


def test_mistakes_are_named():
    with pytest.raises(ModelError, match=r"fd.shared\(\) takes a constraint"):
        fd.shared("positive")
    cm = fd.load_model("models/switching_regression.py")
    bad = json.loads(json.dumps(TRUTH))
    bad["states"][1]["observation"]["scale"] = 0.7
    with pytest.raises(FabdslError, match=r"'scale' is shared across states.*differs"):
        fd.simulate(cm, bad, n=1, T=5, seed=0)
