"""Reward-to-go and the weight transforms of spec §2, against explicit loops."""

from pathlib import Path

import numpy as np
import pytest

from fabdsl.engine.weights import reward_to_go, transform
from fabdsl.errors import DataError

ROOT = Path(__file__).resolve().parents[1]


def _loop_reward_to_go(r, lengths, beta):
    Q = np.zeros_like(r)
    for i, L in enumerate(lengths):
        for t in range(L):
            Q[i, t] = sum(beta ** (j - t) * r[i, j] for j in range(t, L))
    return Q


@pytest.mark.parametrize("beta", [0.0, 0.5, 0.9])
def test_reward_to_go_matches_the_definition(beta):
    rng = np.random.default_rng(0)
    lengths = np.array([6, 1, 4])
    mask = np.arange(6)[None, :] < lengths[:, None]
    r = rng.normal(size=(3, 6))
    r_padded = np.where(mask, r, 99.0)  # padding must not leak in
    assert np.allclose(reward_to_go(r_padded, mask, beta), _loop_reward_to_go(r, lengths, beta))


def test_compiled_reward_to_go_is_scipys_filter_bit_for_bit():
    """The compiled recursion and scipy's filter: the same operations, the same bits, with
    padding (NaN rewards past each length) and a single long sequence."""
    pytest.importorskip("numba")
    from scipy.signal import lfilter

    rng = np.random.default_rng(3)
    for n, T in ((40, 25), (1, 5000)):
        r = rng.normal(size=(n, T))
        mask = np.arange(T)[None] < rng.integers(1, T + 1, n)[:, None]
        r[~mask] = np.nan
        ref = lfilter([1.0], [1.0, -0.9], np.where(mask, r, 0.0)[:, ::-1], axis=1)[:, ::-1]
        np.testing.assert_array_equal(reward_to_go(r, mask, 0.9), ref * mask)


def test_shift_exp_raw_and_normalisation():
    mask = np.array([[True, True, True], [True, True, False]])
    Q = np.array([[1.0, -2.0, 3.0], [0.5, 0.0, 7.0]])
    w = transform(Q, mask, "shift", "none", 1.0)
    assert np.allclose(w[mask], Q[mask] + 2.0) and w[1, 2] == 0
    w = transform(Q, mask, "shift", "mean", 1.0)
    assert np.isclose(w[mask].mean(), 1.0)
    w = transform(Q, mask, "exp", "none", 2.0)
    assert np.allclose(w[mask], np.exp((Q[mask] - 3.0) / 2.0))
    with pytest.raises(DataError, match="sequence 0, step 1"):
        transform(Q, mask, "raw", "mean", 1.0, source="data file x.npz")
    assert np.allclose(transform(np.abs(Q), mask, "raw", "none", 1.0)[mask], np.abs(Q)[mask])


def test_constant_reward_to_go_gives_unit_weights():
    mask = np.ones((2, 3), dtype=bool)
    w = transform(np.full((2, 3), 4.0), mask, "shift", "mean", 1.0)
    assert np.allclose(w, 1.0)


def test_expected_rewards_follow_the_state_set():
    """The per-state-set reward table is reused only for the same state values."""
    from pathlib import Path

    import fabdsl as fd

    root = Path(__file__).resolve().parents[1]
    model = fd.load_model(root / "models" / "paper_synthetic.py")
    data = fd.load_data(root / "examples" / "paper_synthetic.npz", model)
    bound = model.bind(data)
    rng = np.random.default_rng(0)
    a = data.actions[..., 0]

    def expected(values, q):  # the model's reward (10 - s^2 - a^2) / 10, by hand
        table = (10 - values[None, None, :] ** 2 - a[..., None] ** 2) / 10
        return (q * table).sum(-1) * data.mask

    for values in ([1.0, 2.0, 3.0], [1.0, 3.0], [1.0, 2.0, 3.0], [2.0]):
        values = np.array(values)
        q = rng.dirichlet(np.ones(len(values)), size=data.mask.shape)
        np.testing.assert_allclose(bound.step_rewards(values, q), expected(values, q),
                                   rtol=1e-12)


def _reward_model(reward):
    """models/paper_synthetic.py with another reward, `reward(s, a, o)` of its symbols,
    compiled."""
    import fabdsl as fd

    declaration = fd.load_model(ROOT / "models" / "paper_synthetic.py").declaration
    (a,), (o,) = (declaration.variables[role].symbols for role in ("action", "observation"))
    declaration.reward(reward(declaration.state, a, o))
    return fd.load_model(declaration)


def _check_expected_rewards(model, by_hand, seed: int, n: int, T: int, value_sets,
                            tol: float) -> None:
    """`step_rewards` of random posteriors over each state set in `value_sets`, on random
    logs of n sequences of up to T steps, against ``by_hand(s, a, o)`` averaged under q."""
    import fabdsl as fd

    rng = np.random.default_rng(seed)
    arrays = {"observations": rng.normal(2.0, 1.5, (n, T)), "actions": rng.normal(0, 1, (n, T)),
              "lengths": rng.integers(1, T + 1, n)}
    data = fd.load_data(arrays, model)
    bound = model.bind(data)
    a, o = np.nan_to_num(data.actions[..., 0]), np.nan_to_num(data.observations[..., 0])
    for values in value_sets:
        values = np.array(values)
        q = rng.dirichlet(np.ones(len(values)), size=(n, T)) * data.mask[..., None]
        table = by_hand(values[None, None, :], a[..., None], o[..., None])
        expected = (q * table).sum(-1) * data.mask
        np.testing.assert_allclose(bound.step_rewards(values, q), expected, rtol=tol,
                                   atol=tol)


@pytest.mark.parametrize("name, reward, by_hand, separable", [
    ("the paper's", lambda s, a, o: (-s**2 - a**2 + 10) / 10,
     lambda s, a, o: (-s**2 - a**2 + 10) / 10, True),
    ("observation times state", lambda s, a, o: o * s - a**2,
     lambda s, a, o: o * s - a**2, True),
    ("a square of the gap", lambda s, a, o: (s - a)**2 + 1 / (1 + o**2),
     lambda s, a, o: (s - a)**2 + 1 / (1 + o**2), True),
    ("the state alone", lambda s, a, o: 3 * s, lambda s, a, o: 3 * s + 0 * a, True),
    ("not separable", lambda s, a, o: __import__("sympy").exp(s * a / 4),
     lambda s, a, o: np.exp(s * a / 4), False),
])
def test_expected_reward_of_any_expression(name, reward, by_hand, separable):
    """E_q[r] per step, the separable rewards by their state and data terms and the
    others from the (n, T, K) table, against the reward evaluated by hand."""
    model = _reward_model(reward)
    assert (model.reward_split is not None) is separable, name
    _check_expected_rewards(model, by_hand, 1, 6, 11,
                            ([1.0, 2.0, 3.0, 4.0], [1.0, 3.0], [2.0]), 1e-12)


hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

# factors of a reward term: (sympy of the state, numpy of it), (sympy of the data, numpy)
STATE_FACTORS = [(lambda s: 1, lambda s: 1.0), (lambda s: s, lambda s: s),
                 (lambda s: s**2, lambda s: s**2),
                 (lambda s: __import__("sympy").exp(-s / 4), lambda s: np.exp(-s / 4))]
DATA_FACTORS = [(lambda a, o: 1, lambda a, o: 1.0), (lambda a, o: a, lambda a, o: a),
                (lambda a, o: a**2, lambda a, o: a**2), (lambda a, o: o * a, lambda a, o: o * a),
                (lambda a, o: __import__("sympy").sin(o), lambda a, o: np.sin(o))]


@settings(max_examples=15, deadline=None, derandomize=True, database=None,
          suppress_health_check=list(HealthCheck))
@given(terms=st.lists(st.tuples(st.floats(-3, 3).filter(lambda c: abs(c) > 0.1),
                                st.integers(0, len(STATE_FACTORS) - 1),
                                st.integers(0, len(DATA_FACTORS) - 1)), min_size=1, max_size=4),
       coupled=st.booleans())
def test_expected_reward_of_random_rewards(terms, coupled):
    """Random sums of state x data terms (and, with `coupled`, a term exp(s a / 8) that does
    not separate): E_q[r] by whichever route the compiler takes equals the reward by hand."""
    import sympy as sp

    def reward(s, a, o):
        out = sum(c * STATE_FACTORS[i][0](s) * DATA_FACTORS[j][0](a, o) for c, i, j in terms)
        return out + (sp.exp(s * a / 8) if coupled else 0)

    def by_hand(s, a, o):
        out = sum(c * STATE_FACTORS[i][1](s) * DATA_FACTORS[j][1](a, o) for c, i, j in terms)
        return out + (np.exp(s * a / 8) if coupled else 0.0)

    import fabdsl as fd

    try:
        model = _reward_model(reward)
    except fd.ModelError:  # terms that cancel to a constant: a reward without the state
        return
    _check_expected_rewards(model, by_hand, len(terms), 4, 9, ([1.0, 2.5, 4.0],), 1e-10)
