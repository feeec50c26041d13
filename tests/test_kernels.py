"""The compiled forward-backward kernel in the engine: same posteriors, statistics and fits
as the numpy path, for every transition family; nearest-rank patterns as direct ranks."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import fabdsl as fd
from fabdsl.compiler.dynamics import nearest_ranks
from fabdsl.engine.fabps import Engine, FitOptions

pytest.importorskip("numba")

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "examples" / "paper_synthetic.npz"


def discrete_model():
    m = fd.Model("discrete", states=fd.States(max=3, values=(-1, 0, 1)))
    a = m.action(fd.Discrete(3))
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=m.state, scale=fd.free(fd.positive)))
    m.act(a, fd.Categorical())
    m.transition(fd.Tabular(by_action=True))
    return m


def discrete_data(seed=0, n=12, T=15):
    rng = np.random.default_rng(seed)
    lengths = rng.integers(1, T + 1, size=n)
    return {"observations": rng.normal(size=(n, T)), "actions": rng.integers(3, size=(n, T)),
            "lengths": lengths}


CASES = {
    "nearest-rank": lambda: (fd.load_model(ROOT / "models" / "paper_synthetic.py"), DATA),
    "mixture": lambda: (fd.load_model(ROOT / "models" / "paper_synthetic_mixture.py"), DATA),
    "tabular by action": lambda: (discrete_model(), discrete_data()),
    "hmm": lambda: (fd.load_model(ROOT / "models" / "gaussian_hmm.py"),
                    fd.simulate(ROOT / "models" / "gaussian_hmm.py",
                                ROOT / "examples" / "gaussian_hmm.truth.json", n=10, T=40)),
}


def engines(case, criterion="wfic"):
    model, data = CASES[case]()
    bound = fd.load_model(model).bind(fd.load_data(data, model))
    return [Engine(bound, FitOptions(criterion=criterion, kernel=k)) for k in ("numpy",
                                                                              "compiled")]


@pytest.mark.parametrize("case", list(CASES))
def test_estep_agrees_with_numpy(case):
    numpy_engine, compiled_engine = engines(case)
    state = numpy_engine.start(np.random.default_rng(0))
    w = numpy_engine.weights(state.states, state.q)
    logs = numpy_engine.estep_logs(state.states, state.params)
    a = numpy_engine.estep(state.states, state.params, logs, w, state.q)
    b = compiled_engine.estep(state.states, state.params, logs, w, state.q)
    np.testing.assert_allclose(compiled_engine.posterior_array(b.q),
                               numpy_engine.posterior_array(a.q), rtol=0, atol=1e-10)
    np.testing.assert_allclose(b.trans_stats, a.trans_stats, rtol=1e-10, atol=1e-9)
    assert b.entropy == pytest.approx(a.entropy, rel=1e-10)
    assert b.log_z == pytest.approx(a.log_z, rel=1e-12)


@pytest.mark.parametrize("case", ["nearest-rank", "tabular by action"])
def test_fits_agree_with_numpy(case):
    model, data = CASES[case]()
    fits = [fd.fit(model, data, restarts=1, seed=0, kernel=k, criterion="fic")
            for k in ("numpy", "compiled")]
    assert fits[0].n_states == fits[1].n_states
    assert fits[1].wfic == pytest.approx(fits[0].wfic, rel=1e-9)
    assert fits[1].log_likelihood() == pytest.approx(fits[0].log_likelihood(), rel=1e-9)


def test_nearest_rank_patterns_equal_direct_ranks():
    """Steps share a small stack of rank matrices; each step's is its own ranks, ties
    (actions at half-integers with integer values) included."""
    numpy_engine, _ = engines("nearest-rank")
    trans = numpy_engine.p.transition
    rng = np.random.default_rng(3)
    n, T = trans.prev_actions.shape[:2]
    trans.prev_actions = np.round(rng.normal(0, 2, size=(n, T, 1)) * 2) / 2  # many ties
    trans._patterns_seen.clear()
    values = np.array([1.0, 2.0, 4.0, 3.0, 7.0])
    ranks, index = trans.patterns(values)
    direct = nearest_ranks(values, values[None, None, :] + trans.prev_actions)
    np.testing.assert_array_equal(ranks[index[:, 1:]], direct[:, 1:])
    assert len(ranks) <= len(values) ** 3 + 1
    # the patterns of several state sets are kept, and the last one asked for is current
    other = values[[0, 2, 4]]
    ranks_o, index_o = trans.patterns(other)
    np.testing.assert_array_equal(
        ranks_o[index_o[:, 1:]], nearest_ranks(other, other[None, None, :]
                                               + trans.prev_actions)[:, 1:])
    assert trans.patterns(values)[0] is ranks and trans._patterns[0] is ranks
    A, _ = trans.indexed({"probs": np.array([0.5, 0.2, 0.15, 0.1, 0.05])}, values)
    np.testing.assert_allclose(A.sum(axis=-1), 1.0)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.integers(-20, 20), min_size=1, max_size=9, unique=True),
       st.integers(0, 2**31 - 1), st.sampled_from([1.0, 0.5, 0.1, 1e-3]))
def test_nearest_rank_patterns_by_intervals_are_the_direct_ranks(ints, seed, grain):
    """Each step's rank matrix, found by the targets' intervals between the values'
    midpoints with one step ranked per distinct tuple, is its own `nearest_ranks`: random
    values (unsorted, scaled), actions on a grid that lands on midpoints (ties) or between
    them, far out of range."""
    numpy_engine, _ = engines("nearest-rank")
    trans = numpy_engine.p.transition
    rng = np.random.default_rng(seed)
    n, T = trans.prev_actions.shape[:2]
    trans.prev_actions = np.round(rng.normal(0, 8, size=(n, T, 1)) / grain) * grain * 0.37
    trans._patterns_seen.clear()
    values = np.array(ints, dtype=float) * 0.37
    ranks, index = trans._find_patterns(values)
    direct = nearest_ranks(values, values[None, None, :] + trans.prev_actions)
    np.testing.assert_array_equal(ranks[index[:, 1:]], direct[:, 1:])


def test_nearest_rank_patterns_of_a_subset_equal_those_from_the_data():
    """A subset's patterns derived from a kept superset's are the very arrays the data
    give (ties included), so a fit's sums run in one order whichever way they came."""
    numpy_engine, _ = engines("nearest-rank")
    trans = numpy_engine.p.transition
    rng = np.random.default_rng(4)
    n, T = trans.prev_actions.shape[:2]
    trans.prev_actions = np.round(rng.normal(0, 2, size=(n, T, 1)) * 2) / 2
    trans._patterns_seen.clear()
    values = np.array([1.0, 2.0, 4.0, 3.0, 7.0, 5.5, 6.0])
    trans.patterns(values)
    for keep in ([0, 2, 4], [6, 1, 3], [5, 0, 1, 2], [3]):
        sub = values[keep]
        derived = trans._from_superset(sub)
        assert derived is not None
        scratch = trans._find_patterns(sub)
        np.testing.assert_array_equal(derived[0], scratch[0])
        np.testing.assert_array_equal(derived[1], scratch[1])
        np.testing.assert_array_equal(
            derived[0][derived[1][:, 1:]],
            nearest_ranks(sub, sub[None, None, :] + trans.prev_actions)[:, 1:])
    assert trans._from_superset(np.array([1.0, 9.0])) is None  # 9 is in no kept set


def test_kernel_option_is_checked():
    with pytest.raises(ValueError, match="kernel 'cuda'"):
        FitOptions(kernel="cuda")
