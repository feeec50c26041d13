"""Input handling beyond outright errors: warnings, precedence rules, parameter files."""

import json

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.cli import main

TRUTH = json.load(open("examples/paper_synthetic.truth.json"))


@pytest.fixture(scope="module")
def model():
    return fd.load_model("models/paper_synthetic.py")


def test_unknown_data_key_is_a_named_warning(tmp_path, capsys, model):
    arrays = fd.simulate(model, TRUTH, n=5, T=10, seed=0)
    path = tmp_path / "d.npz"
    np.savez(path, reward=np.zeros((5, 10)), **arrays)
    rc = main(["fit", "models/paper_synthetic.py", str(path), "--max-states", "3",
               "--restarts", "1", "--max-iter", "5", "--quiet"])
    err = capsys.readouterr().err
    assert rc == 0
    assert "fabdsl: warning:" in err and "'reward'" in err and str(path) in err


def test_recorded_rewards_take_precedence_over_the_expression(model):
    arrays = fd.simulate(model, TRUTH, n=20, T=15, seed=1)
    # r = 1 - beta before the last step and 1 at it: reward-to-go is 1 everywhere, so under
    # the shift transform every step weighs the same, as under fic
    rewards = np.full((20, 15), 1 - model.discount)
    rewards[:, -1] = 1.0
    arrays["rewards"] = rewards
    recorded = fd.fit(model, arrays, restarts=1, max_states=3, moves=False, max_iter=30)
    assert recorded.weights["source"].startswith("recorded rewards")
    plain = fd.fit(model, arrays, restarts=1, max_states=3, moves=False, max_iter=30,
                   criterion="fic")
    assert recorded.wfic == pytest.approx(plain.wfic, rel=1e-12)  # constant Q: weights all 1


def test_reward_using_a_missing_observation_is_refused():
    m = fd.Model("obs-reward", states=3)
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=m.state, scale=1))
    m.act(a, fd.Normal())
    m.reward(-(o**2))
    obs = np.ones((2, 4))
    obs[1, 2] = np.nan
    with pytest.raises(fd.DataError, match="sequence 1, step 2"):
        fd.fit(m, {"observations": obs, "actions": np.zeros((2, 4))}, restarts=1)


def test_parameter_files_are_checked(model):
    bad = json.loads(json.dumps(TRUTH))
    bad["transition"]["probs"] = [0.6, 0.6, 0.1]
    with pytest.raises(fd.FabdslError, match="sum to 1"):
        fd.simulate(model, bad, n=2, T=3)
    uniform = json.loads(json.dumps(TRUTH))
    uniform["initial"] = {"probs": [1.0, 0.0, 0.0]}  # ignored: the model declares uniform p0
    starts = fd.simulate(model, uniform, n=300, T=1, seed=2)["states"][:, 0]
    assert len(np.unique(starts)) == 3


def test_log_likelihood_of_new_data_from_a_path(tmp_path, model):
    arrays = fd.simulate(model, TRUTH, n=10, T=10, seed=3)
    result = fd.fit(model, arrays, restarts=1, max_states=3, max_iter=20, moves=False)
    path = tmp_path / "new.npz"
    np.savez(path, **fd.simulate(model, TRUTH, n=10, T=10, seed=4))
    from_path = result.log_likelihood(path)
    from_dict = result.log_likelihood(dict(np.load(path)))
    assert np.isfinite(from_path) and from_path == pytest.approx(from_dict, rel=1e-12)
    assert from_path != pytest.approx(result.log_likelihood(), rel=1e-6)


def test_option_and_declaration_mistakes(model):
    with pytest.raises(fd.FabdslError, match="init 'kmeans2'"):
        fd.fit(model, fd.simulate(model, TRUTH, n=2, T=3), init="kmeans2")
    m = fd.Model("list-param", states=2)
    a = m.action(fd.Real(dim=2))
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=m.state, scale=1))
    m.act(a, fd.Normal(loc=[0, 1]))
    with pytest.raises(fd.ModelError, match="loc"):
        fd.load_model(m)


def test_source_hash_tells_declarations_apart():
    def declare(scale):
        m = fd.Model("same-name", states=2)
        a = m.action(fd.Real())
        o = m.observation(fd.Real())
        m.observe(o, fd.Normal(loc=m.state, scale=scale))
        m.act(a, fd.Normal())
        return fd.load_model(m)

    assert declare(1).source_hash != declare(2).source_hash
    assert declare(1).source_hash == declare(1).source_hash


@pytest.mark.parametrize("options, word", [({"finalists": 0}, "finalists"),
                                           ({"restarts": 0}, "restarts"),
                                           ({"tol": -1.0}, "tol"),
                                           ({"shrink_threshold": 2.0}, "shrink_threshold"),
                                           ({"screen_iterations": 3}, "unknown fit options")])
def test_fit_options_are_checked(model, options, word):
    data = fd.simulate(model, TRUTH, n=2, T=3)
    with pytest.raises(fd.FabdslError, match=word):
        fd.fit(model, data, **options)


def test_likelihood_of_data_with_gaps_when_the_reward_uses_the_observation():
    m = fd.Model("obs-reward", states=2)
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=m.state, scale=1))
    m.act(a, fd.Normal())
    m.reward(-(o**2))
    rng = np.random.default_rng(4)
    full = {"observations": rng.normal(1.5, 1, (6, 8)), "actions": rng.normal(size=(6, 8))}
    result = fd.fit(m, full, restarts=1, moves=False, max_iter=10)
    gaps = {k: v.copy() for k, v in full.items()}
    gaps["observations"][0, 3] = np.nan
    assert np.isfinite(result.log_likelihood(gaps))  # no reward is needed for a likelihood
