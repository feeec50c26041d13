"""`fd.FABPS` in scikit-learn's conventions: explicit keywords, get_params / set_params,
random_state, predict / predict_proba / score / score_samples / sample; with scikit-learn,
clone and cross_val_score over sequences."""

from __future__ import annotations

import dataclasses
import inspect
from pathlib import Path

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.engine.options import FitOptions

ROOT = Path(__file__).resolve().parents[1]
GAUSSIAN = str(ROOT / "models" / "gaussian_hmm.py")
GAUSSIAN_TRUTH = str(ROOT / "examples" / "gaussian_hmm.truth.json")
FAST = {"criterion": "fic", "restarts": 1, "max_iter": 40, "max_states": 4}


@pytest.fixture(scope="module")
def sim():
    return fd.simulate(GAUSSIAN, GAUSSIAN_TRUTH, n=24, T=30, seed=2)


def test_every_option_is_an_explicit_keyword_with_fit_options_default():
    params = inspect.signature(fd.FABPS.__init__).parameters
    assert not any(p.kind is p.VAR_KEYWORD for p in params.values())
    defaults = {f.name: f.default for f in dataclasses.fields(FitOptions)}
    defaults["random_state"] = defaults.pop("seed")
    for name, default in defaults.items():
        assert name in params, name
        assert params[name].default == default, name


def test_get_and_set_params():
    est = fd.FABPS(GAUSSIAN, restarts=2, random_state=5)
    params = est.get_params()
    assert params["restarts"] == 2 and params["random_state"] == 5
    assert params["model"] == GAUSSIAN
    assert fd.FABPS(**params).get_params() == params
    assert est.set_params(restarts=4, tol=1e-5) is est
    assert est.restarts == 4 and est.tol == 1e-5
    with pytest.raises(fd.FabdslError, match="no parameter 'seed'"):
        est.set_params(seed=1)
    assert "restarts=4" in repr(est)


def test_random_state_is_the_seed(sim):
    a = fd.FABPS(GAUSSIAN, random_state=3, **FAST).fit(sim)
    b = fd.FABPS(GAUSSIAN, random_state=3, **FAST).fit(sim)
    assert a.result_.seed == 3 and a.wfic_ == b.wfic_


def test_predictions_are_the_decoder_s(sim):
    est = fd.FABPS(GAUSSIAN, **FAST).fit(sim)
    dec = est.result_.decode(sim)
    np.testing.assert_array_equal(est.predict(sim), dec.map_states)
    np.testing.assert_allclose(est.predict_proba(sim), dec.smoothed)
    np.testing.assert_allclose(est.score_samples(sim), dec.log_likelihood)
    assert est.score(sim) == pytest.approx(est.result_.log_likelihood(sim), rel=1e-12)
    drawn = est.sample(3, 7, random_state=1)
    assert drawn["observations"].shape == (3, 7)
    np.testing.assert_array_equal(drawn["observations"],
                                  est.sample(3, 7, random_state=1)["observations"])
    assert est.state_values_.shape == (est.n_states_,)


def test_unfitted_and_bad_options_are_fabdsl_errors(sim):
    with pytest.raises(fd.FabdslError, match="not fitted yet"):
        fd.FABPS(GAUSSIAN).predict(sim)
    with pytest.raises(fd.FabdslError, match="restarts"):
        fd.FABPS(GAUSSIAN, restarts=0).fit(sim)
    with pytest.raises(fd.FabdslError, match="k_range is an option of the bic and cv"):
        fd.FABPS(GAUSSIAN, k_range=range(1, 3)).fit(sim)
    with pytest.raises(fd.FabdslError, match="numpy array"):
        fd.FABPS(GAUSSIAN, **FAST).fit(sim["observations"])


def test_sequences_index_by_sequence(sim):
    seqs = fd.Sequences(sim, GAUSSIAN)
    assert len(seqs) == 24 and seqs.shape == (24,)
    part = seqs[np.array([0, 5, 7])]
    np.testing.assert_array_equal(part.dataset.observations[1, :, 0], sim["observations"][5])
    assert len(seqs[2:4]) == 2 and len(seqs[np.arange(24) < 3]) == 3
    assert len(seqs[np.array([1, 2]), ...]) == 2


def test_sklearn_clone_and_cross_val_score(sim):
    base = pytest.importorskip("sklearn.base")
    model_selection = pytest.importorskip("sklearn.model_selection")
    est = fd.FABPS(GAUSSIAN, random_state=1, **FAST)
    twin = base.clone(est)
    assert twin is not est and twin.get_params() == est.get_params()
    seqs = fd.Sequences(sim, GAUSSIAN)
    scores = model_selection.cross_val_score(est, seqs, cv=3)
    assert scores.shape == (3,) and np.all(np.isfinite(scores))
    # each fold's score is the held-out sequences' log-likelihood under that fold's fit
    folds = list(model_selection.KFold(3).split(np.zeros(len(seqs))))
    train, test = folds[0]
    fold = base.clone(est).fit(seqs[train])
    assert scores[0] == pytest.approx(fold.score(seqs[test]), rel=1e-12)
    search = model_selection.GridSearchCV(est, {"max_states": [2, 3]}, cv=2).fit(seqs)
    assert search.best_params_["max_states"] in (2, 3)
