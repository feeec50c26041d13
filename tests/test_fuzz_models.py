"""Property-based tests (hypothesis) over random valid *models* and data.

`tests/test_fuzz.py` fuzzes data and corrupted files on two fixed models; here the
declaration itself is random: the number of states (or explicit state values), one or two
observation streams of any built-in family, an optional action with its policy (Normal,
Categorical, a Normal mixture, a linear-Gaussian policy on feature columns), a transition
(tabular, tabular by action, nearest rank, softmax on an input and the action, log-score),
an initial distribution (uniform, learned, fixed, stationary), an optional reward with its
discount and weights. Every such combination is valid by docs/modeling-language.md and
docs/families.md, so it must compile, and then on random data in each family's support
(ragged lengths, missing observations) every fit must either succeed with finite numbers
or refuse with a `FabdslError`; the same seed must give the same result; FIC must not
exceed the log-likelihood; decoding the training data must give the fit's log-likelihood;
a saved and reloaded result must decode to the same numbers; and two jobs must give the
serial fit bit for bit.

Bounded like `tests/test_fuzz.py` (derandomized, few examples); for a longer random run::

    FABDSL_FUZZ=long python -m pytest tests/test_fuzz_models.py     # 10x the examples
    FABDSL_FUZZ_EXAMPLES=300 python -m pytest tests/test_fuzz_models.py

``FABDSL_FUZZ_TALLY=path.json`` writes the counts of cases tried and their outcomes.
"""

from __future__ import annotations

import collections
import functools
import json
import math
import pickle
from typing import NamedTuple

import numpy as np
import pytest

hypothesis = pytest.importorskip("hypothesis")
from fuzzing import fuzz_settings, tally_fixture  # noqa: E402
from hypothesis import given  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import fabdsl as fd  # noqa: E402
from fabdsl.errors import FabdslError  # noqa: E402

TALLY: collections.Counter = collections.Counter()
tally = tally_fixture(TALLY)


# ---- random valid declarations ------------------------------------------------------------------

# observation families: name -> the space they are declared on
STREAM_FAMILIES = ("normal", "normal_known", "laplace", "poisson", "bernoulli", "gamma",
                   "lognormal", "mvn", "multinomial", "categorical",
                   # and variants: a scale tied across states, a diagonal Normal on a vector,
                   # Laplace about the state value, Gamma with its shape known, AR(1)
                   "normal_shared", "normal_vector", "laplace_known_loc", "gamma_rate",
                   "autoregressive")
# families that also need an input (a regression on u), drawn only when one is declared
INPUT_FAMILIES = ("normal_regression", "bernoulli_logistic", "poisson_regression",
                  "categorical_logits")
# a further stream takes a plain family (docs/modeling-language.md), so only the first
FIRST_ONLY = ("mixture",)
# real scalar streams: the current observation may be a linear-Gaussian policy's feature
REAL_SCALAR = ("normal", "normal_known", "laplace", "normal_regression", "normal_shared",
               "laplace_known_loc", "autoregressive", "mixture")


class Spec(NamedTuple):
    """A declaration as plain data (hashable, so a compiled model is made once per spec)."""

    K: int
    values: tuple | None          # explicit state values, or None for 1..K
    streams: tuple                # ((family, n categories or width), ...), 1 or 2
    has_input: bool
    action: str | None            # None, "real" or "discrete"
    n_actions: int                # categories of a discrete action
    policy: str | None            # "normal", "categorical", "mixture", "linear"
    components: int               # max_components of a mixture policy
    transition: str               # tabular, tabular_by_action, nearest_rank, softmax, log_score
    initial: str                  # uniform, learned, fixed, stationary
    fixed_probs: tuple | None
    reward: str | None            # None, "state_action", "action", "recorded"
    discount: float
    weights: str                  # shift, exp, raw


@st.composite
def declarations(draw) -> Spec:
    """A random declaration that docs/modeling-language.md and docs/families.md call valid."""
    K = draw(st.integers(1, 3))
    values = None
    if draw(st.booleans()):
        values = tuple(sorted(draw(st.lists(st.sampled_from([-2.0, -1.0, 0.0, 0.5, 1.0, 3.0,
                                                             10.0]),
                                            min_size=K, max_size=K, unique=True))))
    has_input = draw(st.booleans())
    pool = STREAM_FAMILIES + (INPUT_FAMILIES if has_input else ())
    streams = []
    for i in range(draw(st.integers(1, 2))):
        family = draw(st.sampled_from(pool + (FIRST_ONLY if i == 0 else ())))
        size = draw(st.integers(2, 3)) if family in ("categorical", "multinomial",
                                                      "categorical_logits", "mixture") else 0
        streams.append((family, size))
    action = draw(st.sampled_from(["real", None, "discrete"]))
    n_actions = draw(st.integers(2, 3)) if action == "discrete" else 0
    policy, components = None, 0
    if action == "real":
        policy = draw(st.sampled_from(["normal", "mixture", "linear"]))
        components = draw(st.integers(2, 3)) if policy == "mixture" else 0
    elif action == "discrete":
        policy = "categorical"
    transitions = ["tabular", "log_score"]
    if action == "discrete":
        transitions.append("tabular_by_action")
    if action == "real":
        transitions.append("nearest_rank")
    if has_input:
        transitions.append("softmax")
    transition = draw(st.sampled_from(transitions))
    initials = ["uniform", "learned", "fixed"] + (["stationary"] if transition == "tabular"
                                                   else [])
    initial = draw(st.sampled_from(initials))
    fixed_probs = None
    if initial == "fixed":
        fixed_probs = tuple(draw(st.lists(st.sampled_from([0.0, 0.25, 1.0, 2.0]), min_size=K,
                                          max_size=K)))
        if sum(fixed_probs) == 0:
            fixed_probs = (1.0,) * K
    reward = draw(st.sampled_from([None, "state_action", "action", "recorded"])) \
        if action else None
    discount = draw(st.sampled_from([0.0, 0.5, 0.9]))
    weights = draw(st.sampled_from(["shift", "exp", "raw"]))
    return Spec(K, values, tuple(streams), has_input, action, n_actions, policy, components,
                transition, initial, fixed_probs, reward, discount, weights)


def _family(name: str, size: int, s, u, lag, i: int):
    """The family object of stream `i` (its coefficients named after it)."""
    free, pos = fd.free, fd.positive
    if name == "normal":
        return fd.Normal(loc=free(), scale=free(pos))
    if name == "normal_known":
        return fd.Normal(loc=s, scale=1)
    if name == "laplace":
        return fd.Laplace(loc=free(), scale=free(pos))
    if name == "poisson":
        return fd.Poisson(rate=free(pos))
    if name == "bernoulli":
        return fd.Bernoulli(p=free())
    if name == "gamma":
        return fd.Gamma(shape=free(pos), rate=free(pos))
    if name == "lognormal":
        return fd.LogNormal(loc=free(), scale=free(pos))
    if name == "mvn":
        return fd.MultivariateNormal()
    if name == "multinomial":
        return fd.Multinomial()
    if name == "categorical":
        return fd.Categorical()
    if name == "normal_shared":
        return fd.Normal(loc=free(), scale=fd.shared(pos))
    if name == "normal_vector":
        return fd.Normal(loc=free(), scale=free())
    if name == "laplace_known_loc":
        return fd.Laplace(loc=s, scale=free(pos))
    if name == "gamma_rate":
        return fd.Gamma(shape=2, rate=free(pos))
    if name == "mixture":
        return fd.Mixture(fd.Normal(loc=free(), scale=free(pos)), max_components=size)
    b0, b1 = fd.coef(f"b0_{i} b1_{i}")
    if name == "autoregressive":
        return fd.Normal(loc=b0 + b1 * lag, scale=free(pos))
    if name == "normal_regression":
        return fd.Normal(loc=b0 + b1 * u, scale=free(pos))
    if name == "bernoulli_logistic":
        return fd.Bernoulli(p=fd.sigmoid(b0 + b1 * u))
    if name == "poisson_regression":
        return fd.Poisson(rate=fd.exp(b0 + b1 * u))
    if name == "categorical_logits":
        logits = [fd.coef(f"g{j}_{i}") * u + fd.coef(f"h{j}_{i}") for j in range(1, size)]
        return fd.CategoricalLogits(logits=logits)
    raise AssertionError(name)


def _space(family: str, size: int):
    if family in ("mvn", "normal_vector"):
        return fd.Real(dim=2)
    if family == "multinomial":
        return fd.Real(dim=size)
    if family in ("categorical", "categorical_logits"):
        return fd.Discrete(size)
    if family in ("bernoulli", "bernoulli_logistic"):
        return fd.Discrete(2)
    return fd.Real()


def stream_names(spec: Spec) -> list[str]:
    """The data key of each stream: 'observations', then its own name."""
    return ["observations"] + [f"stream{i}" for i in range(1, len(spec.streams))]


def build_model(spec: Spec) -> fd.Model:
    """The `fd.Model` of a spec."""
    states = fd.States(max=spec.K, values=spec.values)
    weights = fd.Weights(transform=spec.weights)
    model = fd.Model("random", states=states, discount=spec.discount, weights=weights)
    s = model.state
    u = model.input("u", fd.Real()) if spec.has_input else None
    a = None
    if spec.action == "real":
        a = model.action(fd.Real())
    elif spec.action == "discrete":
        a = model.action(fd.Discrete(spec.n_actions))
    first = None
    for i, ((family, size), key) in enumerate(zip(spec.streams, stream_names(spec),
                                                   strict=True)):
        name = "o" if key == "observations" else key
        o = model.observation(_space(family, size), name=name)
        first = o if first is None else first
        lag = model.lag(o, start=0.0) if family == "autoregressive" else None
        model.observe(o, _family(family, size, s, u, lag, i))
    if spec.policy == "normal":
        model.act(a, fd.Normal(loc=fd.free(), scale=fd.free(fd.positive)))
    elif spec.policy == "categorical":
        model.act(a, fd.Categorical())
    elif spec.policy == "mixture":
        component = fd.Normal(loc=fd.free(), scale=fd.free(fd.positive))
        model.act(a, fd.Mixture(component, max_components=spec.components))
    elif spec.policy == "linear":
        f = model.features(fd.Real(2))
        candidates = [f[0], f[1]]
        if spec.streams[0][0] in REAL_SCALAR:
            candidates.append(first)  # the current observation, a real scalar
        model.act(a, fd.LinearGaussian(features=candidates))
    if spec.transition == "tabular":
        model.transition(fd.Tabular())
    elif spec.transition == "tabular_by_action":
        model.transition(fd.Tabular(by_action=True))
    elif spec.transition == "nearest_rank":
        model.transition(fd.NearestRank(target=s + a))
    elif spec.transition == "softmax":
        model.transition(fd.Softmax(features=[u] if a is None else [u, a]))
    elif spec.transition == "log_score":
        lam = fd.coef("lam")
        step = fd.s_next - fd.s_prev - (a if spec.action == "real" else 0)
        model.transition(fd.LogScore(-lam * step**2))
    if spec.initial == "learned":
        model.initial(fd.Learned())
    elif spec.initial == "fixed":
        model.initial(fd.FixedInitial(spec.fixed_probs))
    elif spec.initial == "stationary":
        model.initial(fd.Stationary())
    if spec.reward == "state_action":
        model.reward(-(s - a) ** 2)
    elif spec.reward == "action":
        model.reward(-(a**2) + 1)
    elif spec.reward == "recorded":
        model.reward("recorded")
    return model


@functools.cache
def compiled(spec: Spec):
    """The compiled model of a spec; a `FabdslError` here is a finding (the spec is valid)."""
    return fd.load_model(build_model(spec))


# ---- random data in each family's support -------------------------------------------------------

def _stream_data(rng, family: str, size: int, n: int, T: int, constant: bool) -> np.ndarray:
    """Values in the family's support; `constant`: one value repeated (a degenerate column,
    where a fitted scale meets its floor)."""
    shape = (n, T)
    if family in ("normal", "laplace", "normal_regression", "normal_shared", "mixture",
                  "autoregressive", "laplace_known_loc", "normal_known"):
        scale = 10.0 ** rng.integers(-3, 4)
        values = rng.normal(rng.normal(0, 3) * scale, scale, shape)
    elif family == "normal_vector":
        values = rng.normal(0, 10.0 ** rng.integers(-3, 4, 2), (n, T, 2))
    elif family in ("poisson", "poisson_regression"):
        values = rng.poisson(rng.uniform(0, 5), shape).astype(float)
    elif family in ("bernoulli", "bernoulli_logistic"):
        values = (rng.random(shape) < rng.uniform(0, 1)).astype(float)
    elif family in ("gamma", "lognormal", "gamma_rate"):
        values = rng.lognormal(rng.normal(0, 3), rng.uniform(0.01, 2), shape)
    elif family == "mvn":
        z = rng.normal(0, 1, (n, T, 2))
        values = z @ np.array([[1.0, 0.0], [rng.uniform(-1, 1), rng.uniform(0.1, 1)]])
    elif family == "multinomial":
        values = rng.poisson(rng.uniform(0, 4, size), (n, T, size)).astype(float)
    elif family in ("categorical", "categorical_logits"):
        values = rng.integers(0, size, shape).astype(float)
    else:
        raise AssertionError(family)
    if constant:
        values[...] = values.reshape(n * T, -1)[0].reshape(values.shape[2:])
    return values


@st.composite
def datasets(draw, spec: Spec) -> dict:
    """Arrays for `spec` as `fd.load_data` takes them: n 1..4, T 1..15, sometimes ragged
    lengths and missing observations (NaN, up to every one), values in each family's
    support, sometimes a constant column.

    Drawn directly rather than by `fd.simulate`: simulating needs a parameter set for each
    family and transition, and would never give the degenerate data (a constant column,
    nothing observed, separable classes) where most of the bugs this file found were."""
    n = draw(st.integers(1, 4))
    T = draw(st.integers(1, 15))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    arrays = {}
    missing = draw(st.sampled_from([0.0, 0.0, 0.2, 1.0]))
    constant = draw(st.integers(0, 5)) == 0
    for (family, size), key in zip(spec.streams, stream_names(spec), strict=True):
        values = _stream_data(rng, family, size, n, T, constant)
        gone = rng.random((n, T)) < missing
        values[gone] = np.nan  # a NaN entry of a vector step makes the whole step missing
        arrays[key] = values
    if spec.has_input:
        arrays["u"] = rng.normal(0, 1, (n, T))
    if spec.action == "real":
        arrays["actions"] = rng.normal(rng.normal(0, 2), 10.0 ** rng.integers(-1, 2), (n, T))
        if constant:
            arrays["actions"][...] = arrays["actions"][0, 0]
    elif spec.action == "discrete":
        arrays["actions"] = rng.integers(0, spec.n_actions, (n, T))
    if spec.policy == "linear":
        arrays["features"] = rng.normal(0, 1, (n, T, 2))
    if spec.reward == "recorded" or (spec.action and draw(st.integers(0, 4)) == 0):
        arrays["rewards"] = rng.normal(0, 1, (n, T))  # recorded rewards take precedence
    if draw(st.booleans()):
        arrays["lengths"] = rng.integers(1, T + 1, n)
    return arrays


class Case(NamedTuple):
    spec: Spec
    arrays: dict
    criterion: str
    seed: int


@st.composite
def cases(draw) -> Case:
    spec = draw(declarations())
    arrays = draw(datasets(spec))
    criterion = draw(st.sampled_from(["wfic", "fic", "ml"]))
    return Case(spec, arrays, criterion, draw(st.integers(0, 2**16)))


def _fit(case: Case, criterion: str | None = None):
    return fd.fit(compiled(case.spec), case.arrays, criterion=criterion or case.criterion,
                  restarts=1, max_iter=10, seed=case.seed)


def _count_coverage(spec: Spec, what: str) -> None:
    """What the drawn declaration holds, counted in the tally (the strategy's coverage)."""
    parts = [f"K={spec.K}", "values" if spec.values else "values 1..K",
             f"{len(spec.streams)} stream(s)", f"action {spec.action}",
             f"policy {spec.policy}", f"transition {spec.transition}",
             f"initial {spec.initial}", f"reward {spec.reward}", f"weights {spec.weights}"]
    parts += [f"family {family}" for family, _ in spec.streams]
    parts += ["input u"] if spec.has_input else []
    for part in parts:
        TALLY[f"{what}: drew {part}"] += 1


def _fit_or_refusal(case: Case, what: str, criterion: str | None = None):
    """The fit, or None after a clean refusal (a `FabdslError`), counted in the tally."""
    TALLY[f"{what}: tried"] += 1
    _count_coverage(case.spec, what)
    try:
        result = _fit(case, criterion)
    except FabdslError as error:
        TALLY[f"{what}: refused with a FabdslError"] += 1
        TALLY[f"{what}: refusal: {_reason(error)}"] += 1
        return None
    TALLY[f"{what}: fitted"] += 1
    return result


def _reason(error: FabdslError) -> str:
    """A refusal's message without its numbers and names, to group the tally."""
    text = str(error)
    for cut in (" at sequence", ":", "("):
        if cut in text[12:]:
            text = text[:12 + text[12:].index(cut)]
    return text[:80]


# ---- properties ---------------------------------------------------------------------------------

# tiny random data sets are meant: the warning that the asymptotics do not hold is expected
pytestmark = pytest.mark.filterwarnings("ignore:data too small for the asymptotics")

@fuzz_settings(30)
@given(spec=declarations())
def test_every_valid_declaration_compiles(spec):
    TALLY["compile: tried"] += 1
    _count_coverage(spec, "compile")
    cm = compiled(spec)
    assert cm.describe().startswith("model 'random'")
    TALLY["compile: compiled"] += 1


@fuzz_settings(25)
@given(case=cases())
def test_a_fit_succeeds_with_finite_numbers_or_refuses_cleanly(case):
    result = _fit_or_refusal(case, "fit")
    if result is None:
        return
    assert math.isfinite(result.wfic) and math.isfinite(result.train_log_likelihood)
    text = json.dumps(result.to_dict(), allow_nan=False)  # NaN/Infinity would raise
    assert "NaN" not in text and "Infinity" not in text
    assert ": null" not in json.dumps(result.parameters(), allow_nan=False)


@fuzz_settings(8)
@given(case=cases())
def test_the_same_seed_gives_the_same_result(case):
    result = _fit_or_refusal(case, "same seed")
    if result is None:
        return
    again = _fit(case)
    assert json.dumps(result.to_dict(reproducible=True)) == \
        json.dumps(again.to_dict(reproducible=True))


@fuzz_settings(12)
@given(case=cases())
def test_fic_is_at_most_the_log_likelihood(case):
    result = _fit_or_refusal(case, "fic <= log-likelihood", criterion="fic")
    if result is None:
        return
    ll = result.train_log_likelihood
    assert result.wfic <= ll + 1e-6 * max(1.0, abs(ll))


@fuzz_settings(15)
@given(case=cases())
def test_decoding_the_training_data_gives_the_fits_log_likelihood(case):
    result = _fit_or_refusal(case, "decode")
    if result is None:
        return
    decoding = result.decode(case.arrays)
    ll = result.train_log_likelihood
    assert decoding.log_likelihood.shape == (len(next(iter(case.arrays.values()))),)
    assert math.isclose(decoding.log_likelihood.sum(), ll, rel_tol=1e-8, abs_tol=1e-8)
    assert math.isclose(result.log_likelihood(case.arrays), ll, rel_tol=1e-8, abs_tol=1e-8)
    mask = fd.load_data(case.arrays, result.model).mask
    np.testing.assert_allclose(decoding.smoothed.sum(axis=2), mask.astype(float), atol=1e-9)
    np.testing.assert_allclose(decoding.filtered.sum(axis=2), mask.astype(float), atol=1e-9)
    assert np.all(decoding.map_log_prob <= decoding.log_likelihood + 1e-9)


@fuzz_settings(10)
@given(case=cases())
def test_a_saved_and_reloaded_fit_decodes_to_the_same_numbers(case, tmp_path_factory):
    result = _fit_or_refusal(case, "save and load")
    if result is None:
        return
    first = result.decode(case.arrays).arrays()
    path = tmp_path_factory.mktemp("saved") / "result.json"
    result.save(path)
    loaded = fd.load_result(path, compiled(case.spec))
    unpickled = pickle.loads(pickle.dumps(result))
    for again in (loaded, unpickled):
        second = again.decode(case.arrays).arrays()
        assert sorted(second) == sorted(first)
        for key, value in first.items():
            np.testing.assert_allclose(second[key], value, rtol=1e-12, atol=0, err_msg=key)


@fuzz_settings(4)
@given(case=cases(), restarts=st.integers(1, 2))
def test_two_jobs_give_the_serial_fit_bit_for_bit(case, restarts):
    """restarts = 2 runs the restarts on two processes, restarts = 1 the move candidates."""
    serial = _fit_or_refusal(case, "jobs=2")
    if serial is None:
        return
    kw = {"criterion": case.criterion, "max_iter": 10, "seed": case.seed}
    serial = fd.fit(compiled(case.spec), case.arrays, restarts=restarts, jobs=1, **kw)
    parallel = fd.fit(compiled(case.spec), case.arrays, restarts=restarts, jobs=2, **kw)
    assert json.dumps(serial.to_dict(reproducible=True)) == \
        json.dumps(parallel.to_dict(reproducible=True))
