"""`fd.Stationary()`: the initial distribution is the stationary vector of the transition.

Checked against an eigenvector computation (the left eigenvector of eigenvalue 1), in the
fitted result and in simulation; the criterion stays monotone with the coupled M-step.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_monotonic import assert_rising_path, fic_path

import fabdsl as fd
from fabdsl.compiler.dynamics import stationary_vector
from fabdsl.compiler.model import compile_model
from fabdsl.errors import ModelError

TRUTH = json.load(open("examples/stationary_hmm.truth.json"))


def eigen_stationary(A):
    """The left eigenvector of A for the eigenvalue nearest 1, normalised to sum 1."""
    vals, vecs = np.linalg.eig(A.T)
    v = np.real(vecs[:, np.argmin(np.abs(vals - 1))])
    return v / v.sum()


@settings(max_examples=60, deadline=None)
@given(st.integers(2, 6), st.integers(0, 2**31 - 1))
def test_the_stationary_vector_is_the_unit_eigenvector(K, seed):
    rng = np.random.default_rng(seed)
    A = rng.dirichlet(np.full(K, 0.7), size=K) * 0.98 + 0.02 / K  # irreducible
    pi = stationary_vector(A)
    np.testing.assert_allclose(pi, eigen_stationary(A), atol=1e-10)
    np.testing.assert_allclose(pi @ A, pi, atol=1e-12)


def test_the_fitted_initial_is_the_stationary_vector_of_the_fitted_transition():
    m = fd.load_model("models/stationary_hmm.py")
    assert m.counts()["global initial"] == 0
    data = fd.simulate(m, TRUTH, n=40, T=50, seed=1)
    # simulation starts from the stationary vector of the truth, (2/3, 1/3)
    share = np.mean(data["states"][:, 0] == 0)
    assert abs(share - 2 / 3) < 0.2
    r = fd.fit(m, data, criterion="fic", seed=0, restarts=2)
    params = r.parameters()
    A = np.array(params["transition"]["probs"])
    p0 = np.array(params["initial"]["probs"])
    np.testing.assert_allclose(p0, eigen_stationary(A), atol=1e-8)
    assert r.n_states == 2
    order = np.argsort([s["observation"]["loc"] for s in params["states"]])
    np.testing.assert_allclose(A[np.ix_(order, order)], TRUTH["transition"]["probs"],
                               atol=0.06)
    np.testing.assert_allclose(p0[order], [2 / 3, 1 / 3], atol=0.1)


def test_the_criterion_never_decreases_with_a_stationary_start():
    cm = fd.load_model("models/stationary_hmm.py")
    state = fic_path(cm, fd.simulate(cm, TRUTH, n=30, T=12, seed=4), 30)
    assert state.K == 4
    assert_rising_path(state, 30)
    A = state.params["transition"]["probs"][0]
    np.testing.assert_allclose(state.params["initial"]["probs"], eigen_stationary(A),
                               atol=1e-8)


@pytest.mark.parametrize("transition", ["by_action", "softmax"])
def test_stationary_needs_one_tabular_matrix(transition):
    m = fd.Model("bad", states=2)
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=fd.free(), scale=1))
    if transition == "by_action":
        a = m.action(fd.Discrete(2))
        m.act(a, fd.Categorical())
        m.transition(fd.Tabular(by_action=True))
    else:
        u = m.input("u", fd.Real())
        m.transition(fd.Softmax(features=[u]))
    m.initial(fd.Stationary())
    with pytest.raises(ModelError, match=r"fd.Stationary\(\).*needs fd.Tabular\(\)"):
        compile_model(m)
