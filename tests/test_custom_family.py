"""A family declared by a user: `examples/custom_family.py` (Student-t policy, df fixed).

Every derived piece is compared with an independent computation: the count with the
declaration's free bindings, the log-density with scipy.stats.t, the numerical M-step with
scipy.optimize.minimize on a weighted likelihood written with scipy.stats.t, the fit with
the parameters the data were simulated from. Malformed declarations must give a
`fd.ModelError` naming the family and what is wrong.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import re
from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from scipy.optimize import minimize
from scipy.stats import t as student_t

import fabdsl as fd
from fabdsl import cli

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "custom_family.py"


@pytest.fixture(scope="module", autouse=True)
def _one_blas_thread():
    """L-BFGS-B makes tiny BLAS calls; when the cores are busy a multi-threaded OpenBLAS
    makes each one pay for thread hand-offs (measured: a fit took 28-44 s instead of
    3-4 s on 2 cores). Results do not depend on it."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        limits = contextlib.nullcontext()
    else:
        limits = threadpool_limits(limits=1, user_api="blas")
    with limits:
        yield


@pytest.fixture(scope="module")
def example():
    spec = importlib.util.spec_from_file_location("custom_family_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def compiled(example):
    return fd.load_model(example.model)


def _declared_free(family) -> list[str]:
    return [name for name, b in family.bindings.items() if isinstance(b, fd.Free)]


def _student_logpdf(x, loc, scale, df):
    return student_t.logpdf(x, df, loc=loc, scale=scale)


# ---- what the compiler derives ------------------------------------------------------------
def test_count_per_state_is_the_free_parameters(example, compiled, capsys):
    declared = _declared_free(example.model.variables["action"].family)
    assert declared == ["loc", "scale"]
    assert int(compiled.counts()["policy"]) == len(declared) == 2
    assert cli.main(["check", str(EXAMPLE)]) == 0
    out = capsys.readouterr().out
    policy = out[out.index("policy:"):]
    shown = re.search(r"free parameters per state: (\S+)", policy).group(1)
    assert shown == str(len(declared))
    # leaving df out makes it free under its declared constraint: one more per state
    free_df = example.StudentT(loc=fd.free(), scale=fd.free())
    m = _model_with_policy(free_df)
    assert int(fd.load_model(m).counts()["policy"]) == len(_declared_free(free_df)) == 3


def test_log_density_equals_scipy(compiled):
    rng = np.random.default_rng(7)
    fam = compiled.policy
    K = 5
    values = compiled.values[:K]
    loc = rng.normal(0, 2, size=(K, 1))
    scale = rng.uniform(0.2, 3.0, size=(K, 1))
    x = np.concatenate([rng.normal(0, 3, 200), [-60.0, -1e-9, 0.0, 45.0]])[:, None]
    got = fam.log_density(x, values, {"loc": loc, "scale": scale})
    df = fam.family.bindings["df"]
    want = _student_logpdf(x, loc[:, 0][None], scale[:, 0][None], df)
    assert got.shape == (len(x), K)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)


def test_log_density_with_free_df_equals_scipy(example):
    fam = fd.load_model(_model_with_policy(example.StudentT())).policy
    rng = np.random.default_rng(8)
    K = 4
    params = {"loc": rng.normal(size=(K, 1)), "scale": rng.uniform(0.3, 2, size=(K, 1)),
              "df": rng.uniform(0.5, 30, size=(K, 1))}
    x = rng.normal(0, 4, size=(100, 1))
    got = fam.log_density(x, np.arange(1.0, K + 1), params)
    want = _student_logpdf(x, *(params[n][:, 0][None] for n in ("loc", "scale", "df")))
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-10)


def test_mstep_is_numerical_and_matches_scipy_minimize(compiled):
    fam = compiled.policy
    assert fam.mstep_kind == fam.mstep.kind == "numerical"
    rng = np.random.default_rng(11)
    N, centres = 400, np.array([-1.0, 0.5, 2.0, 3.5])
    K = len(centres)
    x = (1.0 + 0.8 * rng.standard_t(4, size=N))[:, None]
    weights = rng.gamma(2.0, 1.0, size=(N, K)) * np.exp(-(x - centres) ** 2 / 8)
    weights[rng.random((N, K)) < 0.2] = 0.0  # steps a state does not explain
    values = compiled.values[:K]
    previous = {"loc": np.zeros((K, 1)), "scale": np.ones((K, 1))}
    floor = np.array([1e-3 * x.std()])
    df = float(fam.family.bindings["df"])
    got = fam.fit(x, weights, values, previous, floor)

    for k in range(K):
        w = weights[:, k]

        def nll(theta, w=w):
            return -np.sum(w * _student_logpdf(x[:, 0], theta[0], np.exp(theta[1]), df))

        mean = np.average(x[:, 0], weights=w)
        start = [mean, np.log(np.sqrt(np.average((x[:, 0] - mean) ** 2, weights=w)))]
        ref = minimize(lambda th, nll=nll, w=w: nll(th) / w.sum(), start,
                       method="Nelder-Mead",
                       options={"xatol": 1e-11, "fatol": 1e-15, "maxiter": 20000})
        assert ref.success
        want = np.array([ref.x[0], np.exp(ref.x[1])])
        fitted = np.array([got["loc"][k, 0], got["scale"][k, 0]])
        np.testing.assert_allclose(fitted, want, rtol=0, atol=1e-5)
        f_fab, f_ref = nll([fitted[0], np.log(fitted[1])]), nll(ref.x)
        assert abs(f_fab - f_ref) <= 1e-8 * abs(f_ref)
    # the optima differ between states: the weights really are per state
    assert np.ptp(got["loc"]) > 0.5


@pytest.fixture(scope="module")
def main_run(example):
    """`main()` on 50 sequences of 30 steps: one fit per criterion, and what it printed."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        results = example.main(n=50, T=30, seed=1, criteria=("fic", "wfic"))
    return results, out.getvalue()


@pytest.mark.parametrize("criterion", ["fic", "wfic"])
def test_fit_recovers_the_simulated_states(example, main_run, criterion):
    truth = {row["value"]: row["policy"] for row in example.TRUTH["states"]}
    result = main_run[0][criterion]
    assert result.criterion == criterion and result.seed == 1
    assert result.options["restarts"] == 1 and result.data_info["n_steps"] == 50 * 30
    assert result.n_states == len(truth)
    rows = result.parameters()["states"]
    assert sorted(r["value"] for r in rows) == sorted(truth)
    for row in rows:
        for name in ("loc", "scale"):
            assert abs(row["policy"][name] - truth[row["value"]][name]) < 0.35


def test_main_prints_k_and_the_fitted_parameters(main_run):
    results, out = main_run
    printed = [int(k) for k in re.findall(r"selected K = (\d+)", out)]
    assert printed == [results[c].n_states for c in ("fic", "wfic")]
    for result in results.values():
        for row in result.parameters()["states"]:
            assert f"{row['value']:6g} {row['policy']['loc']:7.3f}" in out


def test_docs_walk_through_agrees_with_the_example(compiled):
    docs = (EXAMPLE.parents[1] / "docs" / "extending.md").read_text(encoding="utf-8")
    section = docs[docs.index("## Example: a Student-t"):docs.index("### Any other family")]
    blocks = re.findall(r"```(\w*)\n(.*?)```", section, flags=re.S)
    code = next(body for lang, body in blocks if lang == "python")
    assert code.strip() in EXAMPLE.read_text(encoding="utf-8")
    check = next(body for _, body in blocks if body.startswith("$ fabdsl check"))
    assert check.split("\n", 1)[1].strip() == compiled.describe()


# ---- malformed declarations ---------------------------------------------------------------
def _model_with_policy(family):
    m = fd.Model("custom", states=fd.States(max=3))
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=m.state, scale=1))
    m.act(a, family)
    m.transition(fd.NearestRank(target=m.state + a))
    return m


def _family(name, parameters, log_density):
    return type(name, (fd.Family,), {"parameters": parameters, "log_density": log_density})


X, LOC, SCALE = (sp.Symbol(n, real=True) for n in ("x", "loc", "scale"))
NORMAL = {"loc": fd.real, "scale": fd.positive}


def _normal(x, loc, scale):
    return -sp.log(scale) - (x - loc) ** 2 / (2 * scale**2)


def _normal_method(self, x, loc, scale):
    return _normal(x, loc, scale)


def _raise(exc):
    raise exc


MALFORMED = {
    # (a) not a sympy expression, or raising
    "returns a string": (
        _family("StrReturn", NORMAL, lambda self, x, loc, scale: "x - loc"),
        ["StrReturn", "must be a sympy expression", "got str", "'x - loc'"]),
    "returns a list": (
        _family("ListReturn", NORMAL, lambda self, x, loc, scale: [_normal(x, loc, scale)]),
        ["ListReturn", "must be a sympy expression", "got list"]),
    "raises": (
        _family("Raising", NORMAL,
                lambda self, x, loc, scale: _raise(ValueError("scale must be known"))),
        ["Raising", "could not be built", "ValueError: scale must be known"]),
    "uses numpy": (
        _family("NumpyLog", NORMAL, lambda self, x, loc, scale: -np.log(scale) - (x - loc)**2),
        ["NumpyLog", "could not be built", "TypeError"]),
    # (b) a symbol that is neither the data value nor a parameter
    "unknown symbol": (
        _family("ExtraSymbol", NORMAL,
                lambda self, x, loc, scale: _normal(x, loc + sp.Symbol("b"), scale)),
        ["ExtraSymbol", str(_normal(X, LOC + sp.Symbol("b"), SCALE)), "unknown symbols ['b']"]),
    "a new symbol named x": (
        _family("NewX", NORMAL, lambda self, x, loc, scale: _normal(sp.Symbol("x"), loc, scale)),
        ["NewX", "unknown symbols ['x']", "not the argument passed to log_density"]),
    # (c) a constraint that is not an fd constraint
    "constraint given as a string": (
        _family("StrConstraint", {"loc": fd.real, "scale": "positive"}, _normal_method),
        ["StrConstraint", "parameter 'scale'", "'positive' (str)", "not an fd constraint",
         "did you mean fd.positive"]),
    "constraint given as a number": (
        _family("NumberConstraint", {"loc": 0.0, "scale": fd.positive}, _normal_method),
        ["NumberConstraint", "parameter 'loc'", "0.0 (float)", "not an fd constraint"]),
    # (d) parameters and log_density's arguments disagree
    "declared parameter not accepted": (
        _family("ExtraParam", {**NORMAL, "df": fd.positive}, _normal_method),
        ["ExtraParam", "declares 'df'", "log_density(x, loc, scale) does not accept it"]),
    "argument not declared": (
        _family("MissingParam", {"loc": fd.real}, _normal_method),
        ["MissingParam", "requires 'scale'", "does not declare"]),
    "free parameter unused": (
        _family("Unused", NORMAL, lambda self, x, **p: -(x - p["loc"]) ** 2),
        ["Unused", str(-(X - LOC) ** 2), "does not depend on its free parameter 'scale'"]),
    "data value not first": (
        _family("NoData", NORMAL, lambda self, loc, scale: -sp.log(scale)),
        ["NoData", "must take the data value first"]),
    # (e) sympy cannot differentiate or numpy cannot evaluate it
    "undefined function": (
        _family("Undefined", NORMAL,
                lambda self, x, loc, scale: -sp.log(scale) - sp.Function("g")((x - loc) / scale)),
        ["Undefined", str(-sp.log(SCALE) - sp.Function("g")((X - LOC) / SCALE)),
         "undefined function g", "can neither differentiate nor evaluate"]),
    "unevaluated integral": (
        _family("Integrated", NORMAL, lambda self, x, loc, scale: -sp.log(scale) - sp.Integral(
            sp.exp(-sp.Symbol("u", real=True) ** 2 / scale),
            (sp.Symbol("u", real=True), 0, x - loc))),
        ["Integrated", "Integral(", "cannot be evaluated with numpy"]),
    # names the compiler uses for its own symbols
    "reserved name": (
        _family("Reserved", {"c": fd.real, "scale": fd.positive},
                lambda self, x, c, scale: _normal(x, c, scale)),
        ["Reserved", "parameter 'c'", "reserves"]),
}


@pytest.mark.parametrize("case", list(MALFORMED))
def test_malformed_family_is_a_clear_model_error(case):
    cls, expected = MALFORMED[case]
    with pytest.raises(fd.ModelError) as info:
        fd.load_model(_model_with_policy(cls()))
    message = str(info.value)
    assert message.startswith("model: policy: ")
    for part in expected:
        assert part in message, (part, message)


def test_parameters_not_a_dict_is_a_model_error():
    cls = _family("ListParams", ["loc", "scale"], _normal_method)
    with pytest.raises(fd.ModelError, match=r"ListParams\.parameters must be a dict.*got list"):
        cls()


def test_malformed_family_in_a_model_file_is_reported_by_check(tmp_path, capsys):
    path = tmp_path / "bad.py"
    path.write_text(
        "import sympy as sp\nimport fabdsl as fd\n\n"
        "class Bad(fd.Family):\n"
        "    parameters = {'loc': fd.real}\n"
        "    def log_density(self, x, loc):\n"
        "        return sp.Function('h')(x - loc)\n\n"
        "model = fd.Model('bad', states=fd.States(max=2))\n"
        "a = model.action(fd.Real())\n"
        "o = model.observation(fd.Real())\n"
        "model.observe(o, fd.Normal(loc=model.state, scale=1))\n"
        "model.act(a, Bad())\n"
    )
    assert cli.main(["check", str(path)]) == 2
    err = capsys.readouterr().err
    assert f"model file {path}: policy: the log-density of Bad, h(-loc + x)" in err
    assert "undefined function h" in err and "Traceback" not in err
