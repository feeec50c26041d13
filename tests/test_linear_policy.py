"""Linear-Gaussian feature policies with l0 feature selection per state (eq. 14, §4b)."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy.optimize import minimize
from scipy.stats import norm

import fabdsl as fd
from fabdsl.compiler.model import compile_model
from fabdsl.engine.fabps import Engine, FitOptions
from fabdsl.io.data import dataset_from_arrays
from fabdsl.io.params import params_from_json, params_to_json

SLOPES = (1.0, -1.0, 0.6)  # on feature f0, per state
INTERCEPTS = (0.0, 2.0, -1.0)


def linear_model(select="auto", K_max=4):
    m = fd.Model("linear", states=fd.States(max=K_max), discount=0.9)
    s = m.state
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    f = m.features(fd.Real(2))
    m.observe(o, fd.Normal(loc=s, scale=1))
    # Candidates unrelated to the state: the observation, which is, also predicts the action
    # within a state's soft-weighted steps (through the steps of other states it weighs).
    m.act(a, fd.LinearGaussian(features=[f[0], f[1], f[0] * f[1]], select=select))
    m.transition(fd.Tabular())
    m.reward(-(a**2) / 10)
    return compile_model(m)


def simulated(seed, n=100, T=30):
    """3 sticky states; a = b_k + beta_k f0 + N(0, 0.5^2); o ~ N(s, 1); f0, f1 ~ N(0, 1).

    Written with plain numpy, independently of fabdsl's simulator."""
    rng = np.random.default_rng(seed)
    A = np.full((3, 3), 0.1) + 0.7 * np.eye(3)
    s = np.zeros((n, T), dtype=int)
    s[:, 0] = rng.integers(3, size=n)
    for t in range(1, T):
        u = rng.random(n)
        s[:, t] = (u[:, None] > np.cumsum(A[s[:, t - 1]], axis=1)).sum(axis=1)
    feats = rng.normal(size=(n, T, 2))
    obs = rng.normal(s + 1.0, 1.0)
    acts = (np.take(INTERCEPTS, s) + np.take(SLOPES, s) * feats[..., 0]
            + rng.normal(0, 0.5, size=(n, T)))
    return {"observations": obs, "actions": acts, "features": feats, "states": s}


def selected(result):
    return [sorted(row["policy"]["coef"]) for row in result.parameters()["states"]]


@pytest.mark.parametrize("seed", [1, 2, 3])
@pytest.mark.parametrize("criterion", ["fic", "wfic"])
def test_the_true_feature_is_selected(seed, criterion):
    """The true mean uses f0 only: f0 is selected in every state, f1 and f0*f1 in none."""
    data = simulated(seed)
    res = fd.fit(linear_model(), data, criterion=criterion, restarts=1, seed=0)
    assert res.n_states == 3
    assert selected(res) == [["f0"]] * 3
    if criterion == "fic":
        rows = sorted(res.parameters()["states"], key=lambda r: r["policy"]["coef"]["f0"])
        got = [r["policy"]["coef"]["f0"] for r in rows]
        np.testing.assert_allclose(got, sorted(SLOPES), atol=0.1)


def test_greedy_search_agrees_with_exhaustive():
    data = simulated(4)
    ex = fd.fit(linear_model("exhaustive"), data, criterion="fic", restarts=1, seed=0)
    gr = fd.fit(linear_model("greedy"), data, criterion="fic", restarts=1, seed=0)
    assert selected(gr) == selected(ex) == [["f0"]] * 3
    assert gr.wfic == pytest.approx(ex.wfic, rel=1e-9)


def engine_and_weights(seed=5, criterion="fic"):
    cm = linear_model()
    arrays = simulated(seed, n=30, T=20)
    data = dataset_from_arrays(cm, {k: arrays[k] for k in ("observations", "actions",
                                                            "features")})
    engine = Engine(cm.bind(data), FitOptions(criterion=criterion))
    rng = np.random.default_rng(seed)
    q = rng.dirichlet(np.ones(3), size=data.mask.shape) * data.mask[..., None]
    return cm, data, arrays, engine, q


def test_mstep_maximises_the_penalised_objective_over_subsets():
    """For each state: every subset's weighted least squares against scipy.optimize, and
    the chosen subset the argmax of  sum w q log N - (D / 2) log W_k  by enumeration."""
    cm, data, arrays, engine, q = engine_and_weights()
    e = engine.p.emissions[1]
    new = e.mstep(q, cm.values[:3], None, penalise=True)
    m = data.mask
    y = arrays["actions"][m]
    f = arrays["features"][m]
    X = np.column_stack([f, f[:, 0] * f[:, 1]])
    for k in range(3):
        w = q[m][:, k]
        W = w.sum()
        best, best_score = None, -np.inf
        for subset in itertools.product([0, 1], repeat=3):
            cols = [i for i in range(3) if subset[i]]
            Z = np.column_stack([np.ones(len(y)), X[:, cols]])

            def nll(theta, Z=Z, w=w):
                return -np.sum(w * norm.logpdf(y, Z @ theta[:-1], np.exp(theta[-1])))

            opt = minimize(nll, np.zeros(Z.shape[1] + 1), method="BFGS",
                           options={"gtol": 1e-8})
            score = -opt.fun - 0.5 * (len(cols) + 2) * np.log(W)
            if score > best_score:
                best, best_score, theta = subset, score, opt.x
        np.testing.assert_array_equal(new["selected"][k], best)
        cols = np.flatnonzero(best)
        np.testing.assert_allclose(new["coef"][k, cols], theta[1:-1], atol=1e-5)
        assert new["intercept"][k, 0] == pytest.approx(theta[0], abs=1e-5)
        assert new["scale"][k, 0] == pytest.approx(np.exp(theta[-1]), rel=1e-5)
        np.testing.assert_array_equal(new["coef"][k, np.flatnonzero(1 - np.array(best))], 0)
    dims = e.state_dims(new, 3)
    np.testing.assert_array_equal(dims, new["selected"].sum(axis=1) + 2)


def test_ml_uses_every_feature():
    cm, data, arrays, engine, q = engine_and_weights()
    new = engine.p.emissions[1].mstep(q, cm.values[:3], None, penalise=False)
    assert np.all(new["selected"] == 1)


def test_log_density_and_json_round_trip():
    cm, data, arrays, engine, q = engine_and_weights()
    e = engine.p.emissions[1]
    params = e.mstep(q, cm.values[:3], None)
    f = arrays["features"]
    phi = np.concatenate([f, f[..., :1] * f[..., 1:]], axis=-1)
    mean = params["intercept"][:, 0] + np.einsum("ntp,kp->ntk", phi,
                                                 params["coef"] * params["selected"])
    expected = norm.logpdf(arrays["actions"][..., None], mean, params["scale"][:, 0])
    np.testing.assert_allclose(e.log_density(params, cm.values[:3]), expected, rtol=1e-12)
    start = engine.start(np.random.default_rng(0))
    full = dict(start.params, emissions=[{}, params])
    obj = params_to_json(cm, start.states[:3], {**full, "transition": engine.p.transition.restrict(
        start.params["transition"], np.arange(3)), "initial": engine.p.initial.restrict(
        start.params["initial"], np.arange(3))})
    _, back = params_from_json(cm, obj, "round trip")
    for key in ("coef", "intercept", "scale", "selected"):
        np.testing.assert_allclose(back["emissions"][1][key], params[key], rtol=1e-12)


def test_declaration_errors():
    m = fd.Model("bad", states=2)
    a = m.action(fd.Real())
    m.observation(fd.Real())
    other = fd.Real()
    with pytest.raises(fd.ModelError, match="at least one candidate"):
        fd.LinearGaussian(features=[])
    with pytest.raises(fd.ModelError, match="constant"):
        fd.LinearGaussian(features=[1])
    with pytest.raises(fd.ModelError, match="select"):
        fd.LinearGaussian(features=[a], select="best")
    import sympy as sp

    z = sp.Symbol("z")
    m.act(a, fd.LinearGaussian(features=[z]))
    m.observe(m.variables["observation"].symbol, fd.Normal(loc=m.state, scale=1))
    with pytest.raises(fd.ModelError, match=r"feature z uses \['z'\]"):
        compile_model(m)
    assert other.dim is None


def test_missing_feature_key_is_a_data_error():
    cm = linear_model()
    arrays = simulated(1, n=5, T=4)
    del arrays["features"]
    with pytest.raises(fd.DataError, match="key 'features' is missing"):
        dataset_from_arrays(cm, arrays)
    arrays = simulated(1, n=5, T=4)
    arrays["features"][2, 1, 0] = np.nan
    with pytest.raises(fd.DataError, match="'features' has NaN or infinity at sequence 2, step 1"):
        dataset_from_arrays(cm, arrays)
