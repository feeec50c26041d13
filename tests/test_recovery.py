"""Model selection: data simulated from the paper's synthetic POMDP select the true K."""

import json

import numpy as np
import pytest

import fabdsl as fd

TRUTH = json.load(open("examples/paper_synthetic.truth.json"))
TRUE_LOC = [s["policy"]["loc"] for s in TRUTH["states"]]


@pytest.fixture(scope="module")
def model():
    return fd.load_model("models/paper_synthetic.py")


def _locs(result):
    return np.array([row["policy"]["loc"] for row in result.parameters()["states"]])


@pytest.mark.parametrize("seed", [11, 12, 13])
def test_true_k_and_policy_means_recovered(model, seed):
    """FIC estimates the behaviour policy: K = 3 and means within 0.3 of the truth.

    wFIC selects K = 3 as well, but its policy is the reward-weighted MLE: the reward
    -a^2/10 (and the lower reward of the larger next state that a larger action leads to)
    pulls every positive mean toward 0, so its means may not exceed FIC's.
    """
    arrays = fd.simulate(model, TRUTH, n=100, T=30, seed=seed)  # n T = 3000
    fic = fd.fit(model, arrays, seed=seed, restarts=1, criterion="fic")
    wfic = fd.fit(model, arrays, seed=seed, restarts=1)
    for result in (fic, wfic):
        assert result.n_states == 3
        assert list(result.state_values) == [1.0, 2.0, 3.0]
        assert np.all(np.isfinite(result.occupancy))
    assert np.all(np.abs(_locs(fic) - TRUE_LOC) < 0.3), _locs(fic)
    assert np.all(_locs(wfic) <= _locs(fic) + 0.05), (_locs(wfic), _locs(fic))


def test_moves_beat_fab_shrinkage_alone(model):
    arrays = fd.simulate(model, TRUTH, n=100, T=30, seed=21)
    alone = fd.fit(model, arrays, seed=21, restarts=1, moves=False)
    searched = fd.fit(model, arrays, seed=21, restarts=1)
    assert searched.wfic > alone.wfic
    assert searched.n_states == 3
    accepted = [e for e in searched.events if e.get("event") == "move"]
    assert accepted and all(e["wfic_after"] > e["wfic_before"] for e in accepted)
