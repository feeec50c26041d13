"""The multinomial-logit (softmax) transition `fd.Softmax(features=[...])` of an IOHMM.

Checked against independent computations: the likelihood against a brute-force sum over
every state path, the M-step against scipy.optimize on the same weighted objective written
with scipy.special.log_softmax, the count by hand, and an IOHMM simulated from known
coefficients for recovery.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from scipy import optimize, stats
from scipy.special import log_softmax
from test_monotonic import assert_rising_path, fic_path

import fabdsl as fd
from fabdsl.compiler.family import K_SYMBOL
from fabdsl.compiler.model import compile_model
from fabdsl.errors import FabdslError, ModelError
from fabdsl.io.data import dataset_from_arrays
from fabdsl.io.params import params_from_json
from fabdsl.result import model_log_likelihood

TRUTH = json.load(open("examples/iohmm.truth.json"))


def action_model():
    """A POMDP whose transition uses the input at the step entered and the previous action."""
    m = fd.Model("io-pomdp", states=3)
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    u = m.input("u", fd.Real(), draw=fd.Normal(loc=0, scale=1))
    m.observe(o, fd.Normal(loc=m.state, scale=0.8))
    m.act(a, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    m.transition(fd.Softmax(features=[u, a]))
    return m


def softmax_matrix(coef, z):
    """(K, K) p(j | i) = softmax_j(coef[i, j] . z), written directly."""
    return np.exp(log_softmax(coef @ z, axis=1))


def random_coef(rng, K, P):
    coef = rng.normal(scale=1.0, size=(K, K, P))
    coef[np.arange(K), np.arange(K)] = 0.0
    return coef


def test_the_likelihood_is_the_sum_over_every_state_path():
    cm = compile_model(action_model())
    rng = np.random.default_rng(0)
    K, T = 3, 5
    coef = random_coef(rng, K, 3)
    truth = {"states": [{"value": v, "policy": {"loc": 0.5 * v, "scale": 1.0 + 0.2 * v}}
                        for v in (1, 2, 3)],
             "transition": {"coef": coef.tolist()}}
    states, params = params_from_json(cm, truth, "truth")
    arrays = {"observations": rng.normal(2, 1, (2, T)), "actions": rng.normal(1, 1, (2, T)),
              "u": rng.normal(size=(2, T)), "lengths": np.array([T, 3])}
    data = dataset_from_arrays(cm, arrays)
    got = model_log_likelihood(cm, data, states, params)
    want = 0.0
    for i, L in enumerate(arrays["lengths"]):
        o, a, u = (arrays[k][i] for k in ("observations", "actions", "u"))
        emit = np.array([[stats.norm.logpdf(o[t], v, 0.8)
                          + stats.norm.logpdf(a[t], 0.5 * v, 1.0 + 0.2 * v)
                          for v in (1, 2, 3)] for t in range(L)])
        total = []
        for path in itertools.product(range(K), repeat=L):
            lp = np.log(1 / K) + emit[0, path[0]]
            for t in range(1, L):
                A = softmax_matrix(coef, np.array([1.0, u[t], a[t - 1]]))
                lp += np.log(A[path[t - 1], path[t]]) + emit[t, path[t]]
            total.append(lp)
        want += np.logaddexp.reduce(total)
    assert got == pytest.approx(want, rel=1e-10)


def test_the_mstep_matches_an_optimiser_on_weighted_pair_counts():
    cm = compile_model(action_model())
    rng = np.random.default_rng(1)
    K, n, T = 3, 4, 30
    arrays = {"observations": rng.normal(size=(n, T)), "actions": rng.normal(size=(n, T)),
              "u": rng.normal(size=(n, T))}
    trans = cm.bind(dataset_from_arrays(cm, arrays)).transition
    stats_ = rng.gamma(0.5, size=(n * T, K, K))  # expected pair counts of each step
    got = trans.mstep(stats_, np.arange(1.0, K + 1))["coef"]
    Z = trans.Z[trans.valid]
    c = stats_[trans.valid]
    for i in range(K):
        others = [j for j in range(K) if j != i]

        def nll(x, i=i, others=others):
            w = np.zeros((K, 3))
            w[others] = x.reshape(K - 1, 3)
            return -np.sum(c[:, i, :] * log_softmax(Z @ w.T, axis=1))

        ref = optimize.minimize(nll, np.zeros(2 * 3), method="BFGS",
                                options={"gtol": 1e-10}).x
        np.testing.assert_allclose(got[i, others].ravel(), ref, atol=1e-5)
        assert np.all(got[i, i] == 0)
    # the M-step's objective is the expected log-likelihood it reports
    direct = sum(np.sum(c[t] * np.log(softmax_matrix(got, Z[t]))) for t in range(len(Z)))
    assert trans.expected_loglik(stats_, {"coef": got}) == pytest.approx(direct, rel=1e-10)


def test_the_count_is_per_from_state():
    counts = compile_model(action_model()).counts()
    assert counts["transition"] == 3 * (K_SYMBOL - 1)  # intercept, u and a, per to-state
    assert counts["global transition"] == 0
    assert fd.load_model("models/iohmm.py").counts()["transition"] == 2 * (K_SYMBOL - 1)


def test_restricting_states_keeps_the_kept_rows_exact():
    cm = compile_model(action_model())
    rng = np.random.default_rng(2)
    trans = cm.transition_piece()
    coef = random_coef(rng, 3, 3)
    keep = np.array([0, 2])
    small = trans.restrict({"coef": coef}, keep)
    prev_a, inputs = np.array([[0.3]]), {"u": np.array([[-0.7]])}
    full = trans.step_matrices({"coef": coef}, None, prev_a, inputs)[0][np.ix_(keep, keep)]
    got = trans.step_matrices(small, None, prev_a, inputs)[0]
    np.testing.assert_allclose(got, full / full.sum(axis=1, keepdims=True), rtol=1e-12)


@pytest.mark.slow
def test_iohmm_recovers_two_states_and_the_coefficients_slow():
    """The shipped example with three restarts from K = 4 (about 15 s)."""
    m = fd.load_model("models/iohmm.py")
    data = fd.simulate(m, TRUTH, n=20, T=150, seed=2)
    r = fd.fit(m, data, criterion="fic", seed=0)
    assert r.n_states == 2
    coef = np.array(r.parameters()["transition"]["coef"])
    order = np.argsort([s["observation"]["loc"] for s in r.parameters()["states"]])
    np.testing.assert_allclose(coef[np.ix_(order, order)], np.array(TRUTH["transition"]["coef"]),
                               atol=0.35)


def test_iohmm_recovers_two_states_and_the_coefficients():
    m = fd.load_model("models/iohmm.py")
    data = fd.simulate(m, TRUTH, n=20, T=150, seed=2)
    r = fd.fit(m, data, criterion="fic", seed=0, restarts=1, max_states=3)
    assert r.n_states == 2
    coef = np.array(r.parameters()["transition"]["coef"])
    order = np.argsort([s["observation"]["loc"] for s in r.parameters()["states"]])
    np.testing.assert_allclose(coef[np.ix_(order, order)], np.array(TRUTH["transition"]["coef"]),
                               atol=0.35)


def test_the_criterion_never_decreases_with_a_softmax_transition():
    cm = fd.load_model("models/iohmm.py")
    state = fic_path(cm, fd.simulate(cm, TRUTH, n=8, T=60, seed=3), 25)
    assert state.K == 4
    assert_rising_path(state, 25)


def test_mistakes_are_named():
    import sympy as sp

    m = fd.Model("bad", states=2)
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=fd.free(), scale=1))
    m.transition(fd.Softmax(features=[sp.Symbol("z")]))
    with pytest.raises(ModelError, match=r"transition Softmax feature z uses \['z'\].*"
                                         r"none declared"):
        compile_model(m)
    cm = fd.load_model("models/iohmm.py")
    bad = json.loads(json.dumps(TRUTH))
    bad["transition"]["coef"][0][0] = [0.5, 0.0]
    with pytest.raises(FabdslError, match="from a state to itself must be 0"):
        fd.simulate(cm, bad, n=1, T=5, seed=0)
    bad["transition"]["coef"] = [[0.0]]
    with pytest.raises(FabdslError, match=r"'coef' needs 2 x 2 x 2"):
        fd.simulate(cm, bad, n=1, T=5, seed=0)
