"""The support floor (issue 16, issue 14 item 2): the criterion at small and degenerate data.

A block of D free parameters explained by an occupancy N < D is outside what FAB's Laplace
step can approximate (docs/algorithm.md, "What the Laplace step needs"): such states are
removed before the criterion is evaluated, no penalty turns into a bonus, and FIC at
maximum-likelihood parameters never exceeds the log-likelihood.
"""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.engine.criterion import (
    PenaltyTerm,
    fab_scales,
    penalty_from,
    support_floor,
    unsupported,
)
from fabdsl.engine.fabps import Engine, FitOptions
from fabdsl.errors import FabdslWarning

ROOT = Path(__file__).resolve().parent.parent
GAUSSIAN_HMM = ROOT / "models/gaussian_hmm.py"
PAPER = ROOT / "models/paper_synthetic.py"
TRANS = np.array([[0.9, 0.05, 0.05], [0.05, 0.9, 0.05], [0.05, 0.05, 0.9]])


def three_state_hmm(seed: int, n: int, T: int, means=(-3.0, 0.0, 3.0)) -> np.ndarray:
    """(n, T) observations of a sticky three-state Gaussian HMM with unit scales."""
    rng = np.random.default_rng(seed)
    s = np.empty((n, T), dtype=int)
    s[:, 0] = rng.integers(3, size=n)
    cum = np.cumsum(TRANS, axis=1)
    for t in range(1, T):
        s[:, t] = np.minimum((rng.random(n)[:, None] > cum[s[:, t - 1]]).sum(axis=1), 2)
    return rng.normal(np.take(means, s), 1.0)


def quiet_fit(*args, **kwargs):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FabdslWarning)
        return fd.fit(*args, **kwargs)


def occupancies(result) -> np.ndarray:
    return np.array([s["occupancy"] for s in result.to_dict()["states"]])


# ---- the penalty and its floor -----------------------------------------------------------
def test_penalty_is_never_a_bonus():
    term = PenaltyTerm("observation", np.full(4, 2.0), None)
    occ = np.array([0.0, 0.5, 1.0, 10.0])
    # 0 at N = 0 (no data: the prior integrates to 1) and for N < 1; (D/2) log N above
    assert penalty_from([term], [occ]) == pytest.approx(np.log(10.0))
    assert penalty_from([term], [np.zeros(4)]) == 0.0
    slopes = fab_scales([term], [occ])[0]
    np.testing.assert_allclose(slopes, [0.0, 0.0, 1.0, 0.1])


def test_unsupported_compares_each_block_with_its_own_count():
    assert support_floor(np.array([2.0]))[0] == pytest.approx(4.0)  # twice D, documented
    f2, f3 = support_floor(2.0), support_floor(3.0)
    dims = [np.array([2.0, 2.0, 0.0]), np.array([3.0, 3.0, 3.0])]
    occ = [np.array([f2 + 1, f2 - 0.5, 0.0]), np.array([f3 - 0.1, f3 + 1, f3])]
    # state 1: its second block is short; state 2: its first; state 3: its known first
    # block (D = 0) needs nothing and its second is exactly at the floor
    np.testing.assert_array_equal(unsupported(dims, occ), [True, True, False])


def test_empty_state_adds_nothing_to_the_criterion():
    """A state with zero occupancy used to add about +690.8 (log clamped at 1e-300)."""
    obs = three_state_hmm(0, 4, 10)
    problem = fd.load_model(GAUSSIAN_HMM).bind(fd.load_data({"observations": obs},
                                                            fd.load_model(GAUSSIAN_HMM)))
    engine = Engine(problem, FitOptions(criterion="fic"))
    rng = np.random.default_rng(0)
    q3 = rng.dirichlet(np.ones(3), size=obs.shape)
    q4 = np.concatenate([q3, np.zeros(obs.shape + (1,))], axis=-1)  # state 4 holds nothing
    w = engine.unit_weights()
    occ3 = engine.term_occupancies(engine.posterior(q3), w)
    occ4 = engine.term_occupancies(engine.posterior(q4), w)
    terms3 = [PenaltyTerm(label, D, None) for label, D in engine.penalty_dims(3)]
    terms4 = [PenaltyTerm(label, D, None) for label, D in engine.penalty_dims(4)]
    p3 = penalty_from(terms3, occ3)
    p4 = penalty_from(terms4, occ4)
    assert np.isfinite(p4) and p4 >= 0
    # the empty state's blocks add 0; the others differ only by the rows' longer D (K - 1)
    rows3 = occ3[-1]
    expected = p3 + 0.5 * np.sum(np.log(rows3))  # each row's D goes from 2 to 3
    assert p4 == pytest.approx(expected)


# ---- what a fit selects ------------------------------------------------------------------
def test_a_singleton_state_is_never_selected():
    """An isolated outlier buys a state of two steps (its scale near the floor) under the
    asymptotic penalty alone: K = 4 without the floor (measured); the floor removes it."""
    obs = three_state_hmm(3, 5, 40)
    obs[2, 17] = 12.0  # 9 scales above the highest state
    result = quiet_fit(GAUSSIAN_HMM, {"observations": obs}, criterion="fic", restarts=2)
    occ = occupancies(result)
    floor = support_floor(2 + result.n_states - 1)  # scale and mean; the transition row
    assert occ.min() >= floor, occ
    assert result.n_states == 3


def test_all_missing_observations_give_a_criterion_at_most_the_likelihood():
    obs = np.full((3, 8), np.nan)
    with pytest.warns(FabdslWarning, match="too small for the asymptotics"):
        result = fd.fit(GAUSSIAN_HMM, {"observations": obs}, criterion="fic", restarts=1)
    assert result.n_states == 1
    assert result.log_likelihood() == pytest.approx(0.0, abs=1e-9)
    assert result.wfic <= result.log_likelihood() + 1e-9  # was +690.78


@pytest.mark.parametrize("criterion", ["wfic", "fic"])
def test_five_steps_select_no_more_states_than_they_support(criterion):
    data = fd.simulate(PAPER, ROOT / "examples/paper_synthetic.truth.json", n=1, T=5, seed=0)
    result = quiet_fit(PAPER, data, criterion=criterion, restarts=2)
    # a Gaussian policy (2 free parameters, floor 4) per state: 5 steps support one state
    assert result.n_states == 1
    if criterion == "fic":  # wFIC's weighted terms are not bounded by the likelihood
        assert result.wfic <= result.log_likelihood() + 1e-9  # was +2059.76 at K = 5


# ---- FIC is a lower bound at maximum-likelihood parameters -------------------------------
@pytest.mark.parametrize("K", [1, 2, 3, 4, 6])
def test_fic_at_ml_parameters_is_at_most_the_log_likelihood(K):
    """At the ML fit of every K, with the exact posterior: FIC = E_q log p + H - penalty
    with H + E_q log p = log-likelihood, so the bound holds iff no penalty is negative. At
    K = 6 on 60 steps the ML fit has states of occupancy far below 1."""
    obs = three_state_hmm(5, 3, 20)
    ml = fd.fit(GAUSSIAN_HMM, {"observations": obs}, criterion="ml", max_states=K,
                restarts=1, seed=1)
    problem = ml.model.bind(fd.load_data({"observations": obs}, ml.model))
    engine = Engine(problem, FitOptions(criterion="fic", max_states=K))
    states = np.arange(K)
    logs = engine.emission_logs(states, ml.params)
    w = engine.unit_weights()
    res = engine.estep(states, ml.params, logs, w, None, penalise=False)
    log_z = res.log_z
    fic = engine.criterion(states, res.q, w, res.entropy, res.trans_stats, ml.params, logs)
    assert log_z == pytest.approx(ml.train_log_likelihood, rel=1e-6)
    assert fic <= log_z + 1e-9


# ---- FIC against BIC on small data -------------------------------------------------------
def test_fic_selects_the_true_k_at_least_as_often_as_bic_on_small_data():
    """Four small data sets (n·T = 200, the issue's setting): FIC picked K = 4 or 5 on
    half of such data sets before the floor."""
    fic_right = bic_right = 0
    for seed in range(4):
        data = {"observations": three_state_hmm(100 + seed, 5, 40)}
        fic = quiet_fit(GAUSSIAN_HMM, data, criterion="fic", restarts=2, seed=seed)
        bic = quiet_fit(GAUSSIAN_HMM, data, criterion="bic", restarts=2, seed=seed,
                        k_range=range(1, 6))
        fic_right += fic.n_states == 3
        bic_right += bic.n_states == 3
    assert fic_right >= bic_right
    assert fic_right >= 3
