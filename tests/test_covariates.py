"""Inputs (covariates) in family parameter expressions: `model.input`, `fd.coef`,
`fd.sigmoid` and the built-in `fd.CategoricalLogits`.

Every formula is checked against an independent computation: scipy's densities for the
log-density, scipy.optimize on the same weighted log-likelihood (written with scipy.stats,
not with the compiled code) for the numerical M-step, a hand count for the penalty, and a
GLM-HMM simulated from known coefficients for recovery.
"""

from __future__ import annotations

import functools
import json

import numpy as np
import pytest
from fuzzing import fuzz_settings
from hypothesis import given
from hypothesis import strategies as st
from scipy import optimize, stats
from scipy.special import expit, log_softmax
from test_monotonic import assert_rising_path, fic_path

import fabdsl as fd
from fabdsl.compiler.model import compile_model
from fabdsl.errors import DataError, ModelError
from fabdsl.io.data import dataset_from_arrays

TRUTH = json.load(open("examples/glm_hmm.truth.json"))


def bernoulli_model(max_states=3):
    m = fd.Model("glm", states=max_states)
    o = m.observation(fd.Discrete(2))
    u = m.input("u", fd.Real(), draw=fd.Normal(loc=0, scale=1))
    b0, b1 = fd.coef("b0 b1")
    m.observe(o, fd.Bernoulli(p=fd.sigmoid(b0 + b1 * u)))
    return m


def logits_model():
    """Categorical on Discrete(3) with logits (against category 0) linear in two inputs."""
    m = fd.Model("mlogit", states=2)
    o = m.observation(fd.Discrete(3))
    u = m.input("u", fd.Real(), draw=fd.Normal(loc=0, scale=1))
    v = m.input("v", fd.Real(), draw=fd.Normal(loc=0, scale=1))
    a0, a1, c0, c1, c2 = fd.coef("a0 a1 c0 c1 c2")
    m.observe(o, fd.CategoricalLogits(logits=[a0 + a1 * u, c0 + c1 * u + c2 * v]))
    return m


def regression_model():
    """A Markov-switching regression: Normal with loc b0 + b1 u and a free scale."""
    m = fd.Model("msreg", states=2)
    y = m.observation(fd.Real())
    u = m.input("u", fd.Real(), draw=fd.Normal(loc=0, scale=1))
    b0, b1 = fd.coef("b0 b1")
    m.observe(y, fd.Normal(loc=b0 + b1 * u, scale=fd.free(fd.positive)))
    return m


def poisson_model():
    m = fd.Model("poisreg", states=2)
    y = m.observation(fd.Real())
    u = m.input("u", fd.Real())
    w = m.input("w", fd.Real(2))
    b0, b1, b2 = fd.coef("b0 b1 b2")
    m.observe(y, fd.Poisson(rate=fd.exp(b0 + b1 * u + b2 * w[1])))
    return m


# ---- log-density against scipy -----------------------------------------------------------
def test_bernoulli_on_a_sigmoid_matches_scipy():
    fam = compile_model(bernoulli_model(2)).observation
    rng = np.random.default_rng(0)
    x = rng.integers(0, 2, 50).astype(float)
    u = rng.normal(size=50)
    params = {"b0": np.array([[0.3], [-1.2]]), "b1": np.array([[2.0], [0.4]])}
    got = fam.log_density(np.c_[x, u], np.array([1.0, 2.0]), params)
    want = np.stack([stats.bernoulli.logpmf(x, expit(params["b0"][k, 0]
                                                     + params["b1"][k, 0] * u))
                     for k in range(2)], axis=1)
    np.testing.assert_allclose(got, want, rtol=1e-10)


def test_categorical_on_logits_matches_a_softmax():
    fam = compile_model(logits_model()).observation
    rng = np.random.default_rng(1)
    N = 60
    x = rng.integers(0, 3, N).astype(float)
    u, v = rng.normal(size=(2, N))
    theta = rng.normal(size=(2, 5))
    params = {n: theta[:, i : i + 1] for i, n in enumerate(["a0", "a1", "c0", "c1", "c2"])}
    got = fam.log_density(np.c_[x, u, v], np.array([1.0, 2.0]), params)
    for k in range(2):
        a0, a1, c0, c1, c2 = theta[k]
        eta = np.stack([np.zeros(N), a0 + a1 * u, c0 + c1 * u + c2 * v], axis=1)
        probs = np.exp(log_softmax(eta, axis=1))
        want = stats.multinomial.logpmf(np.eye(3)[x.astype(int)], 1, probs)
        np.testing.assert_allclose(got[:, k], want, rtol=1e-10)


def test_categorical_on_logits_is_finite_and_exact_at_large_logits():
    """Logits beyond ~709 overflowed exp in log sum_j exp(eta_j): the log-density came out
    -inf or NaN where it is finite. A separable data set drives the coefficients there (a
    fit of tests/test_fuzz_models.py reached 747 u - 444 and was refused as non-finite)."""
    fam = compile_model(logits_model()).observation
    rng = np.random.default_rng(3)
    N = 40
    x = rng.integers(0, 3, N).astype(float)
    u, v = rng.normal(size=(2, N))
    theta = 400.0 * rng.normal(size=(2, 5))
    params = {n: theta[:, i : i + 1] for i, n in enumerate(["a0", "a1", "c0", "c1", "c2"])}
    got = fam.log_density(np.c_[x, u, v], np.array([1.0, 2.0]), params)
    for k in range(2):
        a0, a1, c0, c1, c2 = theta[k]
        eta = np.stack([np.zeros(N), a0 + a1 * u, c0 + c1 * u + c2 * v], axis=1)
        want = log_softmax(eta, axis=1)[np.arange(N), x.astype(int)]
        assert np.all(np.isfinite(want))
        np.testing.assert_allclose(got[:, k], want, rtol=1e-10, atol=1e-12)
    # a sigmoid's log(1 + e^-z) the same way: finite far beyond |z| = 709
    fam = compile_model(bernoulli_model(2)).observation
    x = np.array([0.0, 1.0, 0.0, 1.0])
    u = np.array([-1.0, -1.0, 1.0, 1.0])
    params = {"b0": np.array([[0.0], [5.0]]), "b1": np.array([[1000.0], [-2000.0]])}
    got = fam.log_density(np.c_[x, u], np.array([1.0, 2.0]), params)
    for k in range(2):
        z = params["b0"][k, 0] + params["b1"][k, 0] * u
        want = np.where(x == 1, -np.logaddexp(0, -z), -np.logaddexp(0, z))
        np.testing.assert_allclose(got[:, k], want, rtol=1e-12)


def test_poisson_with_a_log_link_on_a_vector_input_matches_scipy():
    fam = compile_model(poisson_model()).observation
    rng = np.random.default_rng(2)
    u, w1 = rng.normal(size=(2, 40))
    x = rng.poisson(2.0, 40).astype(float)
    # the covariates the expression uses, in declaration order: u, then w1
    assert [str(s) for s in fam.covariates] == ["u", "w1"]
    params = {"b0": np.array([[0.5], [1.0]]), "b1": np.array([[0.3], [-0.2]]),
              "b2": np.array([[0.1], [0.7]])}
    got = fam.log_density(np.c_[x, u, w1], np.array([1.0, 2.0]), params)
    for k in range(2):
        rate = np.exp(params["b0"][k, 0] + params["b1"][k, 0] * u + params["b2"][k, 0] * w1)
        np.testing.assert_allclose(got[:, k], stats.poisson.logpmf(x, rate), rtol=1e-10)


# ---- the numerical M-step against scipy.optimize -------------------------------------------
def _weighted(rng, N, K=2):
    return rng.dirichlet(np.ones(K), size=N) * rng.uniform(0.2, 1.5, size=(N, 1))


def test_bernoulli_mstep_is_the_weighted_logistic_regression():
    fam = compile_model(bernoulli_model(2)).observation
    rng = np.random.default_rng(3)
    N = 400
    u = rng.normal(size=N)
    x = (rng.random(N) < expit(0.5 + 1.5 * u)).astype(float)
    w = _weighted(rng, N)
    got = fam.fit(np.c_[x, u], w, np.array([1.0, 2.0]), None, np.ones(1))
    for k in range(2):
        def nll(b, k=k):
            return -np.sum(w[:, k] * stats.bernoulli.logpmf(x, expit(b[0] + b[1] * u)))
        ref = optimize.minimize(nll, np.zeros(2), method="Nelder-Mead",
                                options={"xatol": 1e-10, "fatol": 1e-12, "maxiter": 5000}).x
        np.testing.assert_allclose([got["b0"][k, 0], got["b1"][k, 0]], ref, atol=1e-5)


def test_categorical_logits_mstep_matches_an_optimiser():
    fam = compile_model(logits_model()).observation
    rng = np.random.default_rng(4)
    N = 500
    u, v = rng.normal(size=(2, N))
    eta = np.stack([np.zeros(N), 0.5 + u, -0.5 + 0.5 * u - v], axis=1)
    p = np.exp(log_softmax(eta, axis=1))
    x = (rng.random(N)[:, None] > np.cumsum(p, axis=1)).sum(axis=1).astype(float)
    w = _weighted(rng, N)
    got = fam.fit(np.c_[x, u, v], w, np.array([1.0, 2.0]), None, np.ones(1))
    onehot = np.eye(3)[x.astype(int)]
    for k in range(2):
        def nll(t, k=k):
            e = np.stack([np.zeros(N), t[0] + t[1] * u, t[2] + t[3] * u + t[4] * v], axis=1)
            return -np.sum(w[:, k] * stats.multinomial.logpmf(onehot, 1,
                                                              np.exp(log_softmax(e, axis=1))))
        ref = optimize.minimize(nll, np.zeros(5), method="BFGS", options={"gtol": 1e-9}).x
        mine = [got[n][k, 0] for n in ["a0", "a1", "c0", "c1", "c2"]]
        np.testing.assert_allclose(mine, ref, atol=1e-4)


def test_regression_mstep_is_weighted_least_squares():
    """Normal(loc=b0 + b1 u, scale): the weighted MLE has a closed form to compare with."""
    fam = compile_model(regression_model()).observation
    rng = np.random.default_rng(5)
    N = 300
    u = rng.normal(size=N)
    y = 1.0 - 2.0 * u + rng.normal(scale=0.7, size=N)
    w = _weighted(rng, N)
    got = fam.fit(np.c_[y, u], w, np.array([1.0, 2.0]), None, np.full(1, 1e-3))
    Z = np.c_[np.ones(N), u]
    for k in range(2):
        beta = np.linalg.solve(Z.T @ (w[:, k, None] * Z), Z.T @ (w[:, k] * y))
        sd = np.sqrt(np.sum(w[:, k] * (y - Z @ beta) ** 2) / w[:, k].sum())
        np.testing.assert_allclose([got["b0"][k, 0], got["b1"][k, 0], got["scale"][k, 0]],
                                   [*beta, sd], rtol=1e-6)



def test_a_regression_on_inputs_has_a_closed_form_mstep():
    """sympy solves a Normal whose loc is linear in the coefficients, the inputs being data
    to it (it was L-BFGS: the fits of models/ar_hmm.py took 7 to 12 times longer); a
    logistic or a log-linear rate stays numerical, and the fused kernel, which reads the
    value alone, refuses a family with inputs."""
    from fabdsl.compiler.fused import NotFusableError, fused_functions

    fam = compile_model(regression_model()).observation
    assert fam.mstep.kind == "closed-form" and fam.mstep.centred
    assert any("u is the input minus c_u" in line for line in fam.describe_lines())
    assert compile_model(bernoulli_model()).observation.mstep.kind == "numerical"
    assert compile_model(poisson_model()).observation.mstep.kind == "numerical"
    with pytest.raises(NotFusableError, match="uses the inputs u"):
        fused_functions(fam)



def test_a_polynomial_regression_is_solved_block_by_block():
    """loc = b0 + b1 u + b2 u^2: the coefficients' equations (free of the scale) are solved
    first, then the scale's; the roots are weighted least squares on [1, u, u^2]."""
    m = fd.Model("quadratic", states=2)
    y = m.observation(fd.Real())
    u = m.input("u", fd.Real())
    b0, b1, b2 = fd.coef("b0 b1 b2")
    m.observe(y, fd.Normal(loc=b0 + b1 * u + b2 * u**2, scale=fd.free(fd.positive)))
    fam = compile_model(m).observation
    assert fam.mstep.kind == "closed-form"
    rng = np.random.default_rng(7)
    N = 200
    uu = rng.normal(2.0, 1.5, size=N)
    yy = 0.5 - uu + 0.3 * uu**2 + rng.normal(scale=0.4, size=N)
    w = _weighted(rng, N)
    got = fam.fit(np.c_[yy, uu], w, np.array([1.0, 2.0]), None, np.full(1, 1e-6))
    Z = np.c_[np.ones(N), uu, uu**2]
    for k in range(2):
        beta = np.linalg.solve(Z.T @ (w[:, k, None] * Z), Z.T @ (w[:, k] * yy))
        sd = np.sqrt(np.sum(w[:, k] * (yy - Z @ beta) ** 2) / w[:, k].sum())
        np.testing.assert_allclose([got[n][k, 0] for n in ("b0", "b1", "b2", "scale")],
                                   [*beta, sd], rtol=1e-8)



def test_an_input_constant_within_a_state_falls_back_to_lbfgs():
    """A constant input makes the regression's design singular: every root is 0 / 0. The
    state then gets the L-BFGS M-step (which reaches a point of the ridge: the weighted
    mean and sd), not its previous parameters, which the closed form kept: a fit on such
    data stayed at its start (criterion -81.41 against -75.63)."""
    fam = compile_model(regression_model()).observation
    rng = np.random.default_rng(0)
    N = 100
    y = 2.0 + rng.normal(scale=0.5, size=N)
    w = _weighted(rng, N)
    start = {"b0": np.zeros((2, 1)), "b1": np.zeros((2, 1)), "scale": np.ones((2, 1))}
    got = fam.fit(np.c_[y, np.full(N, 5.0)], w, np.array([1.0, 2.0]), start, np.full(1, 1e-6))
    for k in range(2):
        mean = np.sum(w[:, k] * y) / w[:, k].sum()
        sd = np.sqrt(np.sum(w[:, k] * (y - mean) ** 2) / w[:, k].sum())
        np.testing.assert_allclose(got["b0"][k, 0] + 5.0 * got["b1"][k, 0], mean, rtol=1e-7)
        np.testing.assert_allclose(got["scale"][k, 0], sd, rtol=1e-7)


@functools.cache
def _regression_family():
    return compile_model(regression_model()).observation  # once: 1 s, not per example


@fuzz_settings(40)
@given(offset=st.sampled_from([0.0, 3.0, 1e2, 1e4, 1e6]), spread=st.floats(0.05, 20),
       slope=st.floats(-5, 5), noise=st.floats(0.05, 5), N=st.integers(6, 300),
       seed=st.integers(0, 2**16))
def test_the_closed_form_regression_is_weighted_least_squares_at_any_offset(
        offset, spread, slope, noise, N, seed):
    """Against least squares on inputs centred at their weighted mean, and at least as high
    a weighted likelihood as the L-BFGS M-step reaches. The roots centre the value and
    the input per state: on raw sums of the input, the slope was off by 4e-8 relative at
    an offset of 10^4 times its spread and by 4e-5 at 10^6; a root at the scale's floor
    won at 10^6 before roots inside the constraints were preferred."""
    from fabdsl.compiler.family import LocalRows
    from fabdsl.compiler.mstep import NumericalMStep

    fam = _regression_family()
    rng = np.random.default_rng(seed)
    u = rng.normal(offset, spread, size=N)
    y = offset + 1.0 + slope * (u - offset) + rng.normal(scale=noise, size=N)
    w = _weighted(rng, N)
    values, floor = np.array([1.0, 2.0]), np.full(1, 1e-6)
    got = fam.fit(np.c_[y, u], w, values, None, floor)
    num = NumericalMStep(fam, "reference")
    start = {"b0": np.zeros((2, 1)), "b1": np.zeros((2, 1)), "scale": np.ones((2, 1))}
    lbfgs = num.solve(LocalRows(num, np.c_[y, u], w, values), values, start, floor)
    for k in range(2):
        d = np.sum(w[:, k] * u) / w[:, k].sum()
        Z = np.c_[np.ones(N), u - d]
        beta = np.linalg.solve(Z.T @ (w[:, k, None] * Z), Z.T @ (w[:, k] * y))
        sd = np.sqrt(np.sum(w[:, k] * (y - Z @ beta) ** 2) / w[:, k].sum())
        np.testing.assert_allclose(got["b1"][k, 0], beta[1], rtol=1e-7, atol=1e-9 * noise)
        np.testing.assert_allclose(got["b0"][k, 0] + got["b1"][k, 0] * d, beta[0],
                                   rtol=1e-9, atol=1e-9 * noise)
        np.testing.assert_allclose(got["scale"][k, 0], sd, rtol=1e-7)

        def loglik(p, k=k):
            loc = p["b0"][k, 0] + p["b1"][k, 0] * u
            return np.sum(w[:, k] * stats.norm.logpdf(y, loc, p["scale"][k, 0]))

        assert loglik(got) >= loglik(lbfgs) - 1e-9 * abs(loglik(lbfgs))


# ---- penalties against a hand count ----------------------------------------------------------
def test_penalties_count_each_coefficient_once_per_state():
    assert compile_model(bernoulli_model()).counts()["observation"] == 2  # b0, b1
    assert compile_model(logits_model()).counts()["observation"] == 5  # a0 a1 c0 c1 c2
    assert compile_model(regression_model()).counts()["observation"] == 3  # b0 b1 scale
    assert compile_model(poisson_model()).counts()["observation"] == 3
    # CategoricalLogits left free is a Categorical: n - 1 free logits
    m = fd.Model("cat", states=2)
    o = m.observation(fd.Discrete(4))
    m.observe(o, fd.CategoricalLogits())
    assert compile_model(m).counts()["observation"] == 3
    # a coefficient used in two parameters is one parameter
    m = fd.Model("shared-coef", states=2)
    y = m.observation(fd.Real())
    u = m.input("u", fd.Real())
    b0, b1 = fd.coef("b0 b1")
    m.observe(y, fd.Normal(loc=b0 + b1 * u, scale=fd.exp(b1)))
    assert compile_model(m).counts()["observation"] == 2


def test_the_bound_emission_reports_the_count_to_the_engine():
    cm = compile_model(logits_model())
    arrays = fd.simulate(cm, {"states": [{"value": v, "observation": dict.fromkeys(
        ["a0", "a1", "c0", "c1", "c2"], 0.1 * v)} for v in (1, 2)],
        "transition": {"probs": [[0.9, 0.1], [0.1, 0.9]]}}, n=2, T=10, seed=0)
    bound = cm.bind(dataset_from_arrays(cm, arrays))
    assert [e.n_free() for e in bound.emissions] == [5]


# ---- data, simulation and a recovered GLM-HMM ------------------------------------------------
def test_simulate_draws_the_inputs_and_the_fit_reads_them():
    m = bernoulli_model()
    data = fd.simulate(m, TRUTH, n=3, T=500, seed=1)
    assert data["u"].shape == (3, 500)
    assert abs(data["u"].mean()) < 0.1 and abs(data["u"].std() - 1) < 0.1  # N(0, 1) draws
    # in state 1 (b1 = 4) the choice follows the stimulus
    s1 = data["states"] == 0
    agree = np.mean((data["observations"][s1] == 1) == (data["u"][s1] > 0))
    assert agree > 0.8
    again = fd.simulate(m, TRUTH, n=3, T=500, seed=1)
    np.testing.assert_array_equal(again["u"], data["u"])  # seeded


def test_a_table_reads_the_input_from_its_column():
    pd = pytest.importorskip("pandas")
    m = bernoulli_model()
    rng = np.random.default_rng(0)
    df = pd.DataFrame({"seq": np.repeat([0, 1], 5), "t": np.tile(np.arange(5), 2),
                       "o": rng.integers(0, 2, 10), "u": rng.normal(size=10)})
    data = fd.load_data(df, m, sequence="seq", order="t")
    np.testing.assert_allclose(data.inputs["u"][1, :, 0], df["u"].to_numpy()[5:])


def test_glm_hmm_recovers_its_states_and_coefficients():
    """The shipped example: K = 3 and each state's (b0, b1) within 0.6 of the truth."""
    m = fd.load_model("models/glm_hmm.py")
    data = fd.simulate(m, TRUTH, n=30, T=100, seed=5)
    r = fd.fit(m, data, criterion="fic", max_states=4, restarts=2, seed=0)
    assert r.n_states == 3
    fitted = sorted((s["observation"]["b1"], s["observation"]["b0"])
                    for s in r.parameters()["states"])
    truth = sorted((s["observation"]["b1"], s["observation"]["b0"]) for s in TRUTH["states"])
    # the two biased states share b1 = 0.5: match them by their intercept
    fitted = sorted(fitted[:2], key=lambda t: t[1]) + fitted[2:]
    truth = sorted(truth[:2], key=lambda t: t[1]) + truth[2:]
    np.testing.assert_allclose(np.array(fitted), np.array(truth), atol=0.6)


def test_the_criterion_never_decreases_with_inputs():
    cm = compile_model(bernoulli_model(4))
    state = fic_path(cm, fd.simulate(cm, TRUTH, n=10, T=60, seed=2), 25)
    assert state.K == 4
    assert_rising_path(state, 25)


# ---- mistakes are named ----------------------------------------------------------------------
def test_an_undeclared_symbol_in_a_parameter_names_it():
    import sympy as sp

    m = fd.Model("bad", states=2)
    o = m.observation(fd.Discrete(2))
    b0 = fd.coef("b0")
    m.observe(o, fd.Bernoulli(p=fd.sigmoid(b0 + sp.Symbol("z"))))
    with pytest.raises(ModelError, match=r"observation.*parameter 'p' of Bernoulli.*\['z'\]"):
        compile_model(m)


def test_inputs_need_a_scalar_family_and_a_name_of_their_own():
    m = fd.Model("bad", states=2)
    o = m.observation(fd.Real(2))
    u = m.input("u", fd.Real())
    b0 = fd.coef("b0")
    m.observe(o, fd.Normal(loc=b0 * u, scale=1))
    with pytest.raises(ModelError, match=r"observation: Normal on the vector space.*inputs u"):
        compile_model(m)
    with pytest.raises(ModelError, match=r"model.input\('u', \.\.\.\) needs a name of its own"):
        m.input("u", fd.Real())
    with pytest.raises(ModelError, match=r"draw=.*parameter 'loc' of Normal must be a number"):
        m.input("v", fd.Real(), draw=fd.Normal(loc=m.state, scale=1))
    with pytest.raises(ModelError, match="fd.coef"):
        fd.coef("1b")


def test_simulate_without_a_draw_and_data_without_the_input_are_named():
    m = fd.Model("nodraw", states=2)
    o = m.observation(fd.Discrete(2))
    u = m.input("u", fd.Real())
    b0, b1 = fd.coef("b0 b1")
    m.observe(o, fd.Bernoulli(p=fd.sigmoid(b0 + b1 * u)))
    truth = {"states": TRUTH["states"][:2], "transition": {"probs": [[0.9, 0.1], [0.1, 0.9]]}}
    with pytest.raises(ModelError, match=r"input 'u'.*draw="):
        fd.simulate(m, truth, n=2, T=5, seed=0)
    obs = np.zeros((2, 5))
    with pytest.raises(DataError, match=r"key 'u' is missing.*the input 'u'"):
        dataset_from_arrays(m, {"observations": obs})
    bad = np.zeros((2, 5))
    bad[1, 3] = np.nan
    with pytest.raises(DataError, match=r"'u'.*NaN or infinity at sequence 1, step 3"):
        dataset_from_arrays(m, {"observations": obs, "u": bad})


def test_a_sigmoid_link_stays_exact_at_extreme_logits():
    """log(1 - sigmoid(z)) is rewritten as -z - log(1 + e^-z): finite and exact where
    1 - sigmoid(z) rounds to 0 (z > 37)."""
    from scipy.special import log_expit

    fam = compile_model(bernoulli_model(1)).observation
    z = np.array([-300.0, -40.0, -5.0, 0.0, 5.0, 40.0, 300.0])
    params = {"b0": np.zeros((1, 1)), "b1": np.ones((1, 1))}
    for x, want in ((1.0, log_expit(z)), (0.0, log_expit(-z))):
        got = fam.log_density(np.c_[np.full_like(z, x), z], np.array([1.0]), params)[:, 0]
        np.testing.assert_allclose(got, want, rtol=1e-13, atol=1e-15)


def test_recorded_propensities_of_a_policy_on_inputs_are_the_logger_probabilities():
    """`simulate` records π_{s_t}(a_t | u_t) for a policy that reads an input: the input
    column rides along as the fit's data does, and each value is the logistic choice
    probability at the step's true state and stimulus."""
    m = fd.Model("glm-policy", states=fd.States(max=2))
    a = m.action(fd.Discrete(2))
    o = m.observation(fd.Real())
    u = m.input("u", fd.Real(), draw=fd.Normal(loc=0, scale=1))
    b0, b1 = fd.coef("b0 b1")
    m.observe(o, fd.Normal(loc=m.state, scale=1))
    m.act(a, fd.Bernoulli(p=fd.sigmoid(b0 + b1 * u)))
    m.transition(fd.Tabular())
    truth = {"states": [{"value": 1, "observation": {}, "policy": {"b0": -1.0, "b1": 2.0}},
                        {"value": 2, "observation": {}, "policy": {"b0": 1.0, "b1": -2.0}}],
             "transition": {"probs": [[0.9, 0.1], [0.1, 0.9]]}}
    d = fd.simulate(m, truth, n=300, T=5, seed=0, record_propensities=True)
    s = d["states"]
    z = np.array([-1.0, 1.0])[s] + np.array([2.0, -2.0])[s] * d["u"]
    p1 = 1 / (1 + np.exp(-z))
    np.testing.assert_allclose(d["propensities"], np.where(d["actions"] == 1, p1, 1 - p1),
                               rtol=1e-12)
