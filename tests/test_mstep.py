"""Weighted M-steps of the built-in families against scipy.optimize.

The objective is sum_n sum_k w_nk log f(x_n; theta_k), written here with scipy.stats; the
reference maximiser is scipy.optimize.minimize on each state's share of it.
"""

from __future__ import annotations

import numpy as np
import pytest
import sympy as sp
from scipy.optimize import minimize
from scipy.stats import norm

import fabdsl as fd
from fabdsl.compiler.family import CompiledFamily
from fabdsl.language.model import Variable

S = sp.Symbol("s", real=True)
VALUES = np.array([0.5, 1.7, 3.2])
FLOOR = 1e-3


def compile_family(family, space=None):
    """A family compiled on an action column of `space` (default scalar real)."""
    space = space or fd.Real()
    if space.dim is None:
        symbols = (sp.Symbol("a", real=True),)
    else:
        symbols = tuple(sp.Symbol(f"a{j}", real=True) for j in range(space.dim))
    return CompiledFamily(family, Variable("action", "actions", space, symbols), S, "test")


# ---- reference log-densities of one state: x (N, width), parameters of that state --------
def normal_free(x, v, p):
    return norm.logpdf(x, loc=p["loc"], scale=p["scale"]).sum(axis=1)


def normal_at_state(x, v, p):
    return norm.logpdf(x, loc=v, scale=p["scale"]).sum(axis=1)


def _laplace_logpdf(x, loc, scale):
    """Written out: scipy.stats.laplace.logpdf underflows to -inf for |x - loc| >> scale."""
    return -np.log(2 * scale) - np.abs(x - loc) / scale


def laplace_at_state(x, v, p):
    return _laplace_logpdf(x, v, p["scale"]).sum(axis=1)


def laplace_free(x, v, p):
    return _laplace_logpdf(x, p["loc"], p["scale"]).sum(axis=1)


def categorical(x, v, p):
    return np.log(p["probs"][x[:, 0].astype(int)])


def objective(ref_logpdf, x, weights, values, params):
    """Per-state weighted log-likelihood sum_n w_nk log f(x_n; theta_k): (K,)."""
    K = weights.shape[1]
    out = np.empty(K)
    for k in range(K):
        pk = {name: arr[k] for name, arr in params.items()}
        with np.errstate(divide="ignore", invalid="ignore"):
            f = ref_logpdf(x, values[k], pk)
        out[k] = np.sum(np.where(weights[:, k] > 0, weights[:, k] * f, 0.0))
    return out


# ---- unconstrained coordinates for scipy -------------------------------------------------
def unpack(kind, u, width):
    if kind == "normal_free" or kind == "laplace_free":
        return {"loc": u[:width], "scale": np.exp(u[width:])}
    if kind in ("normal_at_state", "laplace_at_state"):
        return {"scale": np.exp(u)}
    if kind == "categorical":
        logits = np.concatenate([u, [0.0]])
        e = np.exp(logits - logits.max())
        return {"probs": e / e.sum()}
    raise ValueError(kind)


def start(kind, x, wk, v):
    """A deliberately rough start: moments of the unweighted data."""
    width = x.shape[1]
    if kind in ("normal_free", "laplace_free"):
        return np.concatenate([x.mean(axis=0) + 0.3, np.log(x.std(axis=0) * 1.5)])
    if kind in ("normal_at_state", "laplace_at_state"):
        return np.log(np.full(width, x.std() * 1.5))
    return np.zeros(3)


def reference_fit(kind, ref_logpdf, x, weights, values):
    """scipy.optimize.minimize of each state's negative weighted log-likelihood."""
    width = x.shape[1]
    K = weights.shape[1]
    rows = []
    for k in range(K):
        wk = weights[:, k]
        total = wk.sum()

        def f(u, wk=wk, total=total, k=k):
            return -np.sum(wk * ref_logpdf(x, values[k], unpack(kind, u, width))) / total

        res = minimize(f, start(kind, x, wk, values[k]), method="Nelder-Mead",
                       options={"xatol": 1e-11, "fatol": 1e-15, "maxiter": 40000,
                                "maxfev": 40000})
        if kind != "laplace_free":  # smooth: polish with a gradient method
            res = minimize(f, res.x, method="BFGS", options={"gtol": 1e-12})
        rows.append(unpack(kind, res.x, width))
    return {name: np.array([r[name] for r in rows]) for name in rows[0]}


def data_for(kind, rng, N=400):
    """Actions and weights (N, K) shaped like w * q: positive, different per state."""
    K = len(VALUES)
    width = 2 if kind == "normal_dim2" else 1
    if kind == "categorical":
        x = rng.choice(4, size=(N, 1), p=[0.1, 0.2, 0.3, 0.4]).astype(float)
    else:
        lab = rng.integers(0, K, size=N)
        x = rng.normal(loc=VALUES[lab, None] + 0.2, scale=0.4 + 0.3 * lab[:, None],
                       size=(N, width))
        if kind.startswith("laplace"):
            x = VALUES[lab, None] + rng.laplace(scale=0.5 + 0.2 * lab[:, None], size=(N, width))
    q = rng.dirichlet(np.full(K, 0.3), size=N)
    w = rng.gamma(2.0, size=(N, 1))
    return x, q * w


CLOSED = {
    "normal_free": (lambda: compile_family(fd.Normal(loc=fd.free(), scale=fd.free(fd.positive))),
                    normal_free),
    "normal_at_state": (lambda: compile_family(fd.Normal(loc=S, scale=fd.free(fd.positive))),
                        normal_at_state),
    "laplace_at_state": (lambda: compile_family(fd.Laplace(loc=S, scale=fd.free(fd.positive))),
                         laplace_at_state),
    "categorical": (lambda: compile_family(fd.Categorical(), fd.Discrete(4)), categorical),
    "normal_dim2": (lambda: compile_family(fd.Normal(), fd.Real(dim=2)), normal_free),
}


@pytest.fixture(scope="module")
def families():
    return {name: make() for name, (make, _) in CLOSED.items()}


@pytest.mark.parametrize("kind", list(CLOSED))
def test_closed_form_matches_scipy(kind, families):
    """Closed-form weighted MLE equals the numerical maximiser: parameters and objective."""
    fam = families[kind]
    ref_logpdf = CLOSED[kind][1]
    assert fam.mstep.kind == "closed-form"
    rng = np.random.default_rng(sum(map(ord, kind)))
    x, weights = data_for(kind, rng)
    prev = fam.initial_params(x, weights, FLOOR)
    got = fam.fit(x, weights, VALUES, prev, FLOOR)
    ref_kind = "normal_free" if kind == "normal_dim2" else kind
    ref = reference_fit(ref_kind, ref_logpdf, x, weights, VALUES)
    assert set(got) == set(ref)
    for name in ref:
        assert np.shape(got[name]) == ref[name].shape
        np.testing.assert_allclose(got[name], ref[name], rtol=1e-5, atol=1e-6, err_msg=name)
    obj_got = objective(ref_logpdf, x, weights, VALUES, got)
    obj_ref = objective(ref_logpdf, x, weights, VALUES, ref)
    # the closed form is the exact maximiser: never below the numerical one
    assert np.all(obj_got >= obj_ref - 1e-9 * np.abs(obj_ref))
    np.testing.assert_allclose(obj_got, obj_ref, rtol=1e-9)
    # and the compiled log-density is the scipy one
    dens = fam.log_density(x, VALUES, got)
    want = np.stack([ref_logpdf(x, VALUES[k], {n: np.asarray(a)[k] for n, a in got.items()})
                     for k in range(len(VALUES))], axis=1)
    np.testing.assert_allclose(dens, want, rtol=1e-12, atol=1e-12)


def test_closed_form_normal_offset_data(families):
    """Data far from zero (mean 1e3, sd 0.1): the closed-form scale keeps ~1e-6 accuracy."""
    fam = families["normal_free"]
    rng = np.random.default_rng(21)
    x = 1e3 + 0.1 * rng.normal(size=(300, 1))
    weights = rng.gamma(2.0, size=(300, 1))
    got = fam.fit(x, weights, VALUES[:1], fam.initial_params(x, weights, FLOOR), FLOOR)
    w = weights[:, 0]
    mean = np.sum(w * x[:, 0]) / w.sum()
    sd = np.sqrt(np.sum(w * (x[:, 0] - mean) ** 2) / w.sum())  # centred two-pass form
    assert got["loc"][0, 0] == pytest.approx(mean, rel=1e-12)
    assert got["scale"][0, 0] == pytest.approx(sd, rel=1e-6)


def test_numerical_laplace_matches_scipy():
    """Laplace with free loc and scale has no closed form; L-BFGS reaches the optimum."""
    fam = compile_family(fd.Laplace(loc=fd.free(), scale=fd.free(fd.positive)))
    assert fam.mstep.kind == "numerical"
    rng = np.random.default_rng(5)
    x, weights = data_for("laplace_free", rng)
    got = fam.fit(x, weights, VALUES, fam.initial_params(x, weights, FLOOR), FLOOR)
    ref = reference_fit("laplace_free", laplace_free, x, weights, VALUES)
    obj_got = objective(laplace_free, x, weights, VALUES, got)
    obj_ref = objective(laplace_free, x, weights, VALUES, ref)
    # the exact optimum: loc at a data point (weighted median), scale the mean |deviation|
    exact = np.empty(len(VALUES))
    for k in range(len(VALUES)):
        wk = weights[:, k]
        dev = np.abs(x[:, 0][None, :] - x[:, 0][:, None]) @ wk  # sum_n w |x_n - c| per c
        scale = dev / wk.sum()
        exact[k] = np.max(-wk.sum() * (np.log(2 * scale) + 1))
    best = np.maximum(obj_ref, exact)
    assert np.all(obj_got >= best - 1e-6 * np.abs(best)), (obj_got, best)
    assert np.all(np.asarray(got["scale"]) >= FLOOR)


# ---- degenerate states ---------------------------------------------------------------
DEGENERATE = {
    **CLOSED,
    "laplace_free": (lambda: compile_family(fd.Laplace(loc=fd.free(), scale=fd.free(fd.positive))),
                     laplace_free),
}
# 0.5 is VALUES[0]: zero spread around the state value for the loc=s families
REPEATED = [0.0, 0.5, 0.1, 7.7]
CASES = [(kind, r) for kind in DEGENERATE if kind != "categorical" for r in REPEATED]
CASES += [("categorical", 0.0), ("categorical", 3.0)]


def degenerate_fit(kind, repeated, families):
    """Fit with state 0 all on one repeated action, state 1 ordinary, state 2 no weight,
    from a stale previous fit far from this data (as after an earlier iteration)."""
    fam = families[kind] if kind in families else DEGENERATE[kind][0]()
    rng = np.random.default_rng(77)
    N = 60
    width = 2 if kind == "normal_dim2" else 1
    if kind == "categorical":
        x = rng.integers(0, 4, size=(N, 1)).astype(float)
    else:
        x = rng.normal(size=(N, width)) + 1.0
    x[:20] = repeated
    weights = np.zeros((N, 3))
    weights[:20, 0] = rng.uniform(0.2, 2.0, size=20)
    weights[20:, 1] = rng.uniform(0.2, 2.0, size=N - 20)
    prev = fam.initial_params(x, weights, FLOOR)
    for name in prev:
        if name == "loc":
            prev[name] = np.full_like(prev[name], 5.0)
        elif name == "scale":
            prev[name] = np.full_like(prev[name], 3.0)
    with np.errstate(all="ignore"):
        got = fam.fit(x, weights, VALUES, prev, FLOOR)
    return fam, x, weights, got


@pytest.mark.parametrize("kind,repeated", CASES)
def test_degenerate_state_is_finite(kind, repeated, families):
    """Identical actions or zero total weight: finite parameters, scales at least the floor."""
    fam, x, weights, got = degenerate_fit(kind, repeated, families)
    assert set(got) == {p.name for p in fam.free}
    for name, arr in got.items():
        assert np.all(np.isfinite(arr)), (name, arr)
    if "scale" in got:
        assert np.all(np.asarray(got["scale"]) >= FLOOR)
    if "probs" in got:
        p = np.asarray(got["probs"])
        assert np.all(p >= 0) and np.allclose(p.sum(axis=1), 1.0)
    dens = fam.log_density(x, VALUES, got)
    assert np.all(np.isfinite(dens))


@pytest.mark.parametrize("kind,repeated", CASES)
def test_degenerate_state_fit_is_constrained_maximiser(kind, repeated, families):
    """The state whose weight sits on one repeated action gets the best admissible fit:
    location at that value, scale at the floor (or |value - loc| for loc=s), all mass on
    that category; not the stale previous parameters."""
    fam, x, weights, got = degenerate_fit(kind, repeated, families)
    ref_logpdf = DEGENERATE[kind][1]
    width = x.shape[1]
    best = {}
    if "loc" in got:
        best["loc"] = np.full((1, width), repeated)
    if "scale" in got:
        loc0 = repeated if "loc" in got else VALUES[0]
        # RMS (Normal) and mean absolute (Laplace) deviation of a repeated value: |r - loc|
        best["scale"] = np.full((1, width), max(abs(repeated - loc0), FLOOR))
    if "probs" in got:
        pb = np.full((1, 4), 1e-12)
        pb[0, int(repeated)] = 1.0
        best["probs"] = pb / pb.sum()
    first = {n: np.asarray(a)[:1] for n, a in got.items()}
    if fam.mstep.kind == "numerical":  # an iterative optimum: compare the parameters
        for name in best:
            np.testing.assert_allclose(first[name], best[name], rtol=1e-6, atol=1e-6)
        return
    obj = objective(ref_logpdf, x, weights[:, :1], VALUES[:1], first)
    obj_best = objective(ref_logpdf, x, weights[:, :1], VALUES[:1], best)
    assert obj[0] >= obj_best[0] - 1e-9 * abs(obj_best[0]), (first, best)


def test_categorical_category_absent_from_data(families):
    """A declared category that no step uses: the MLE is the weighted frequencies
    (zero for the absent category), not the previous (initial uniform) probabilities."""
    fam = families["categorical"]
    rng = np.random.default_rng(0)
    x = rng.integers(0, 3, size=(100, 1)).astype(float)  # category 3 never occurs
    weights = rng.uniform(size=(100, 3))
    got = fam.fit(x, weights, VALUES, fam.initial_params(x, weights, FLOOR), FLOOR)
    freq = np.stack([np.bincount(x[:, 0].astype(int), weights=weights[:, k], minlength=4)
                     for k in range(3)]) / weights.sum(axis=0)[:, None]
    np.testing.assert_allclose(got["probs"], freq, atol=1e-9)


def test_closed_form_normal_is_accurate_far_from_zero():
    """Centred statistics: a state at mean 1e4 with sd 1e-2 keeps its scale to 1e-9."""
    rng = np.random.default_rng(9)
    x = (1e4 + 1e-2 * rng.standard_normal(2000))[:, None]
    w = rng.random((2000, 2))
    s = sp.Symbol("s", real=True)
    fam = CompiledFamily(fd.Normal(), Variable("action", "actions", fd.Real(),
                                               (sp.Symbol("a", real=True),)), s, "t")
    got = fam.fit(x, w, np.array([1.0, 2.0]), fam.initial_params(x, w, 1e-9), 1e-9)
    for k in range(2):
        mean = np.sum(w[:, k] * x[:, 0]) / w[:, k].sum()
        sd = np.sqrt(np.sum(w[:, k] * (x[:, 0] - mean) ** 2) / w[:, k].sum())
        assert got["loc"][k, 0] == pytest.approx(mean, rel=1e-12)
        assert got["scale"][k, 0] == pytest.approx(sd, rel=1e-9)


@pytest.mark.parametrize("kind", ["normal_free", "normal_at_state", "normal_dim2"])
@pytest.mark.parametrize("layout", ["C", "F"])
def test_statistics_equal_their_sums_written_out(kind, layout, families):
    """Each closed-form statistic S_m[k] = sum_n w_nk h_m(x_n - c_k, v_k), summed here one
    state and row at a time; over blocks of rows (`chunk`) too, and with the weights in
    either layout (a mixture's are the transpose of a state-major array). With
    ``data_free=False`` the statistics without the data are left to `solve` (None)."""
    fam = families[kind]
    ms = fam.mstep
    rng = np.random.default_rng(sum(map(ord, kind + layout)))
    x, weights = data_for(kind, rng)
    weights = np.asarray(weights, order=layout)
    centres = rng.normal(size=(len(VALUES), fam.width)) if ms.centred else None
    c = centres if ms.centred else np.zeros((len(VALUES), fam.width))
    want = []
    for fn, _, _ in ms._stat_fns:
        S = np.zeros((len(VALUES), fam.width))
        for k, v in enumerate(VALUES):
            for n in range(len(x)):
                h = np.broadcast_to(np.asarray(fn(x[n] - c[k], v), dtype=float), (fam.width,))
                S[k] += weights[n, k] * h
        want.append(S)
    for chunk in (2**16, 7):
        got = ms.statistics(x, weights, VALUES, centres, chunk=chunk)
        for S, ref in zip(got, want, strict=True):
            np.testing.assert_allclose(S, ref, rtol=1e-12, atol=1e-12)
        sparse = ms.statistics(x, weights, VALUES, centres, False, chunk=chunk)
        for S, ref, (_, _, uses_data) in zip(sparse, want, ms._stat_fns, strict=True):
            if uses_data:
                np.testing.assert_allclose(S, ref, rtol=1e-12, atol=1e-12)
            else:
                assert S is None


def test_a_numerical_mstep_on_one_data_point_stops_at_the_scale_floor():
    """Found by tests/test_fuzz_models.py: a state holding one observation (weight ~1,
    the others ~0) pulled a free Laplace's log-scale down without bound (|x - loc| = 0);
    at exp(-371) the gradient overflowed and L-BFGS stepped to NaN, which the projection
    onto the floor did not repair for loc, and the fit was refused as non-finite. The
    search is now bounded below by the floor, 1e-3 of the column's spread."""
    model = fd.Model("laplace-one-point", states=3)
    o = model.observation(fd.Real())
    u = model.input("u", fd.Real())
    a = model.action(fd.Discrete(2))
    model.observe(o, fd.Laplace(loc=fd.free(), scale=fd.free(fd.positive)))
    model.act(a, fd.Categorical())
    model.transition(fd.Softmax(features=[u, a]))
    x = np.array([[-0.16089495, -0.42361689, -0.22829497]])
    data = {"observations": x, "u": np.array([[-0.2239614, -0.01087788, 0.45401055]]),
            "actions": np.array([[1, 0, 1]])}
    result = fd.fit(model, data, criterion="ml", restarts=1, max_iter=10, seed=2247)
    scales = [st["observation"]["scale"] for st in result.parameters()["states"]]
    locs = [st["observation"]["loc"] for st in result.parameters()["states"]]
    assert np.all(np.isfinite(locs)) and np.isfinite(result.wfic)
    assert min(scales) == pytest.approx(1e-3 * np.std(x), rel=1e-9)
