"""Autoregressive observations: `model.lag(o)` (o_{t-1}) inside a family's parameters.

Checked against a hand-written AR(1) likelihood with scipy.stats.norm, the M-step against
ordinary least squares on the lagged series, simulation against the AR(1)
autocorrelation, and recovery of a simulated two-regime AR(1)-HMM.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from recovery import assert_observations_recovered
from scipy import stats
from test_monotonic import assert_rising_path, fic_path

import fabdsl as fd
from fabdsl.compiler.model import compile_model
from fabdsl.errors import ModelError
from fabdsl.io.data import dataset_from_arrays
from fabdsl.io.params import params_from_json
from fabdsl.result import model_log_likelihood

TRUTH = json.load(open("examples/ar_hmm.truth.json"))


def ar1(K=1, start=0.5):
    m = fd.Model("ar1", states=K)
    o = m.observation(fd.Real())
    prev = m.lag(o, start=start)
    b, phi = fd.coef("b phi")
    m.observe(o, fd.Normal(loc=b + phi * prev, scale=fd.free(fd.positive)))
    return m


def test_the_likelihood_is_the_ar1_likelihood_with_the_declared_start():
    cm = compile_model(ar1())
    rng = np.random.default_rng(0)
    obs = rng.normal(size=(3, 8))
    obs[1, 4] = np.nan  # missing: its own step and the next (whose lag it is) drop out
    lengths = np.array([8, 8, 5])
    truth = {"states": [{"value": 1, "observation": {"b": 0.3, "phi": 0.6, "scale": 0.9}}],
             "transition": {"probs": [[1.0]]}}
    states, params = params_from_json(cm, truth, "truth")
    got = model_log_likelihood(cm, dataset_from_arrays(cm, {"observations": obs,
                                                             "lengths": lengths}),
                               states, params)
    want = 0.0
    for i, L in enumerate(lengths):
        prev = 0.5
        for t in range(L):
            x = obs[i, t]
            if np.isfinite(x) and np.isfinite(prev):
                want += stats.norm.logpdf(x, 0.3 + 0.6 * prev, 0.9)
            prev = x
    assert got == pytest.approx(want, rel=1e-12)


def test_the_mstep_is_least_squares_on_the_lagged_series():
    cm = compile_model(ar1())
    rng = np.random.default_rng(1)
    T = 300
    y = np.zeros(T)
    for t in range(1, T):
        y[t] = 0.5 + 0.7 * y[t - 1] + rng.normal(scale=0.4)
    bound = cm.bind(dataset_from_arrays(cm, {"observations": y[None]}))
    e = bound.emissions[0]
    got = e.mstep(np.ones((1, T, 1)), np.array([1.0]), None)
    lag = np.concatenate([[0.5], y[:-1]])
    Z = np.c_[np.ones(T), lag]
    beta, *_ = np.linalg.lstsq(Z, y, rcond=None)
    sd = np.sqrt(np.mean((y - Z @ beta) ** 2))
    np.testing.assert_allclose([got["b"][0, 0], got["phi"][0, 0], got["scale"][0, 0]],
                               [*beta, sd], rtol=1e-6)


def test_simulate_generates_the_series_step_by_step():
    cm = compile_model(ar1(start=0.0))
    truth = {"states": [{"value": 1, "observation": {"b": 0.0, "phi": 0.8, "scale": 1.0}}],
             "transition": {"probs": [[1.0]]}}
    y = fd.simulate(cm, truth, n=20, T=400, seed=0)["observations"]
    # an AR(1) with phi = 0.8: lag-1 autocorrelation 0.8, variance 1 / (1 - 0.64)
    r1 = np.mean([np.corrcoef(s[1:], s[:-1])[0, 1] for s in y[:, 50:]])
    assert r1 == pytest.approx(0.8, abs=0.03)
    assert np.var(y[:, 50:]) == pytest.approx(1 / 0.36, rel=0.15)


def test_ar_hmm_recovers_both_regimes():
    m = fd.load_model("models/ar_hmm.py")
    data = fd.simulate(m, TRUTH, n=20, T=100, seed=4)
    r = fd.fit(m, data, criterion="fic", seed=0, restarts=1, max_states=3)
    assert r.n_states == 2
    assert_observations_recovered(r, TRUTH, "phi", ["b", "phi", "scale"], atol=0.1)


def test_the_criterion_never_decreases_with_a_lag():
    cm = fd.load_model("models/ar_hmm.py")
    state = fic_path(cm, fd.simulate(cm, TRUTH, n=5, T=40, seed=5), 15)
    assert state.K == 4
    assert_rising_path(state, 15)


def test_mistakes_are_named():
    m = fd.Model("bad", states=2)
    a = m.action(fd.Real())
    v = m.observation(fd.Real(2))
    with pytest.raises(ModelError, match=r"model.lag\(a\) needs a declared scalar observation"):
        m.lag(a)
    with pytest.raises(ModelError, match=r"needs a declared scalar observation"):
        m.lag(v[0])
    m2 = fd.Model("bad2", states=2)
    o = m2.observation(fd.Real())
    with pytest.raises(ModelError, match=r"start=nan\) must be finite"):
        m2.lag(o, start=float("nan"))
