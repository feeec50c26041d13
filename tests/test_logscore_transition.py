"""A user-declared transition by its log-probability, `fd.LogScore(score)`.

Checked against a brute-force sum over every state path (likelihood), scipy.optimize on
the expected transition log-likelihood written directly (M-step), the count by hand, and
recovery of the sharpness of a simulated distance-decay transition.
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
from fabdsl.errors import ModelError
from fabdsl.io.data import dataset_from_arrays
from fabdsl.io.params import params_from_json
from fabdsl.result import model_log_likelihood

TRUTH = json.load(open("examples/distance_transition.truth.json"))
VALUES = np.array([1.0, 2.0, 3.0, 4.0])


def log_matrix(lam, a, values):
    """log p(j | i) = -lam (v_j - v_i - a)^2, normalised over j, written directly."""
    g = -lam * (values[None, :] - values[:, None] - a) ** 2
    return log_softmax(g, axis=1)


def test_the_likelihood_is_the_sum_over_every_state_path():
    cm = fd.load_model("models/distance_transition.py")
    states, params = params_from_json(cm, TRUTH, "truth")
    values = VALUES[states]
    rng = np.random.default_rng(0)
    T = 5
    arrays = {"observations": rng.normal(2, 1, (2, T)), "actions": rng.normal(0, 1, (2, T))}
    got = model_log_likelihood(cm, dataset_from_arrays(cm, arrays), states, params)
    pol = [(1.0, 0.5), (0.0, 0.5), (-1.5, 0.5)]
    want = 0.0
    for i in range(2):
        o, a = arrays["observations"][i], arrays["actions"][i]
        emit = np.array([[stats.norm.logpdf(o[t], v, 0.5) + stats.norm.logpdf(a[t], *pol[k])
                          for k, v in enumerate(values)] for t in range(T)])
        paths = []
        for path in itertools.product(range(3), repeat=T):
            lp = np.log(1 / 3) + emit[0, path[0]]
            for t in range(1, T):
                lp += log_matrix(1.5, a[t - 1], values)[path[t - 1], path[t]] + emit[t, path[t]]
            paths.append(lp)
        want += np.logaddexp.reduce(paths)
    assert got == pytest.approx(want, rel=1e-10)


def test_the_mstep_matches_an_optimiser():
    cm = fd.load_model("models/distance_transition.py")
    rng = np.random.default_rng(1)
    n, T, K = 3, 20, 3
    arrays = {"observations": rng.normal(size=(n, T)), "actions": rng.normal(size=(n, T))}
    trans = cm.bind(dataset_from_arrays(cm, arrays)).transition
    counts = rng.gamma(0.5, size=(n * T, K, K))
    got = trans.mstep(counts, VALUES[:K])["coef"][0]
    prev = np.zeros((n, T))
    prev[:, 1:] = arrays["actions"][:, :-1]
    prev = prev.reshape(-1)

    def nll(lam):
        return -sum(np.sum(counts[m] * log_matrix(lam[0], prev[m], VALUES[:K]))
                    for m in np.flatnonzero(trans.valid))

    ref = optimize.minimize(nll, [0.5], method="Nelder-Mead",
                            options={"xatol": 1e-10, "fatol": 1e-12}).x[0]
    assert got == pytest.approx(ref, rel=1e-5)
    params = {"coef": np.array([got]), "values": VALUES[:K]}
    assert trans.expected_loglik(counts, params) == pytest.approx(-nll([got]), rel=1e-10)


def test_the_count_is_one_global_group_of_the_coefficients():
    cm = fd.load_model("models/distance_transition.py")
    counts = cm.counts()
    assert counts["transition"] == 0 and counts["global transition"] == 1
    arrays = fd.simulate(cm, TRUTH, n=3, T=10, seed=0)
    bound = cm.bind(dataset_from_arrays(cm, arrays))
    assert bound.transition.global_groups(3) == [(1, 3 * 9.0)]  # one per transition


def test_the_sharpness_is_recovered():
    m = fd.load_model("models/distance_transition.py")
    data = fd.simulate(m, TRUTH, n=30, T=40, seed=0)
    r = fd.fit(m, data, criterion="fic", seed=0, restarts=1)
    assert r.n_states == 3
    assert r.parameters()["transition"]["coef"]["lam"] == pytest.approx(1.5, abs=0.2)


def test_the_criterion_never_decreases_with_a_log_score_transition():
    cm = fd.load_model("models/distance_transition.py")
    state = fic_path(cm, fd.simulate(cm, TRUTH, n=10, T=30, seed=2), 20)
    assert state.K == 4
    assert_rising_path(state, 20)


@pytest.mark.parametrize("score, message", [
    ("z", r"LogScore\(.*\) uses \['z'\]"),
    ("prev_only", r"does not depend on fd.s_next"),
    ("fixed", r"has no fd.coef coefficient"),
])
def test_mistakes_are_named(score, message):
    import sympy as sp

    m = fd.Model("bad", states=2)
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=fd.free(), scale=1))
    lam = fd.coef("lam")
    expr = {"z": lam * sp.Symbol("z") * fd.s_next, "prev_only": lam * fd.s_prev,
            "fixed": -(fd.s_next - fd.s_prev) ** 2}[score]
    m.transition(fd.LogScore(expr))
    from fabdsl.compiler.model import compile_model

    with pytest.raises(ModelError, match=message):
        compile_model(m)
