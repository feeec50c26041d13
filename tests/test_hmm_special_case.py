"""The plain-HMM special case agrees with hmmlearn."""

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.io.params import params_from_json
from fabdsl.result import model_log_likelihood

hmm = pytest.importorskip("hmmlearn.hmm")

TRUTH = {
    "states": [
        {"value": 1, "observation": {"loc": -2.0, "scale": 0.5}},
        {"value": 2, "observation": {"loc": 0.0, "scale": 0.7}},
        {"value": 3, "observation": {"loc": 2.5, "scale": 0.6}},
    ],
    "transition": {"probs": [[0.8, 0.1, 0.1], [0.1, 0.8, 0.1], [0.15, 0.15, 0.7]]},
    "initial": {"probs": [0.5, 0.3, 0.2]},
}


def _hmmlearn_model():
    ref = hmm.GaussianHMM(n_components=3, covariance_type="diag", init_params="", params="")
    ref.startprob_ = np.array(TRUTH["initial"]["probs"])
    ref.transmat_ = np.array(TRUTH["transition"]["probs"])
    ref.means_ = np.array([[s["observation"]["loc"]] for s in TRUTH["states"]])
    ref.covars_ = np.array([[s["observation"]["scale"] ** 2] for s in TRUTH["states"]])
    return ref


@pytest.mark.parametrize("seed", [0, 1])
def test_log_likelihood_equals_hmmlearn_score(seed):
    model = fd.load_model("models/gaussian_hmm.py")
    arrays = fd.simulate(model, TRUTH, n=12, T=40, seed=seed)
    rng = np.random.default_rng(seed)
    lengths = rng.integers(5, 41, size=12)
    arrays["lengths"] = lengths
    data = fd.load_data(arrays, model)
    states, params = params_from_json(model, TRUTH, "truth")
    ours = model_log_likelihood(model, data, states, params)

    X = np.concatenate([arrays["observations"][i, :L] for i, L in enumerate(lengths)])
    theirs = _hmmlearn_model().score(X[:, None], lengths)
    assert ours == pytest.approx(theirs, rel=1e-10)


def test_fic_selects_three_states_on_hmm_data():
    model = fd.load_model("models/gaussian_hmm.py")
    arrays = fd.simulate(model, TRUTH, n=30, T=50, seed=3)
    result = fd.fit(model, arrays, criterion="fic", restarts=1, seed=3)
    assert result.n_states == 3
    locs = sorted(row["observation"]["loc"] for row in result.parameters()["states"])
    assert np.allclose(locs, [-2.0, 0.0, 2.5], atol=0.15)
