"""Degenerate data never yields NaN or infinity in a result."""

import math

import numpy as np

import fabdsl as fd


def _all_finite(obj) -> bool:
    """No NaN or infinity anywhere (the result file writes them as null)."""
    if isinstance(obj, dict):
        return all(_all_finite(v) for k, v in obj.items() if k != "options")
    if isinstance(obj, list):
        return all(_all_finite(v) for v in obj)
    if isinstance(obj, float):
        return math.isfinite(obj)
    return obj is not None


def _model(max_states=4):
    m = fd.Model("degenerate", states=fd.States(max=max_states))
    s = m.state
    a = m.action(fd.Real())
    o = m.observation(fd.Real())
    m.observe(o, fd.Normal(loc=s, scale=1))
    m.act(a, fd.Normal())
    m.transition(fd.NearestRank(target=s + a))
    m.reward(-(a**2))
    return m


def test_identical_actions_everywhere():
    rng = np.random.default_rng(0)
    obs = rng.normal(1.0, 1.0, size=(10, 20))
    acts = np.full((10, 20), 0.5)
    result = fd.fit(_model(), {"observations": obs, "actions": acts}, restarts=1, max_iter=60)
    d = result.to_dict()
    assert _all_finite(d)
    scales = [row["policy"]["scale"] for row in d["states"]]
    assert all(s > 0 for s in scales)
    assert np.isfinite(result.wfic) and np.isfinite(result.log_likelihood())


def test_state_with_almost_no_data_is_pruned():
    # Observations all near state value 1: states 4..6 explain almost nothing.
    rng = np.random.default_rng(1)
    obs = rng.normal(1.0, 0.2, size=(20, 25))
    acts = rng.normal(0.0, 0.3, size=(20, 25))
    result = fd.fit(_model(6), {"observations": obs, "actions": acts}, restarts=1,
                    moves=False, max_iter=100)
    assert result.n_states < 6
    assert any(e.get("event") == "shrink" for e in result.events)
    assert _all_finite(result.to_dict())


def test_missing_observations_are_marginalised():
    rng = np.random.default_rng(2)
    obs = rng.normal(2.0, 1.0, size=(8, 15))
    obs[:, ::3] = np.nan
    acts = rng.normal(0.0, 1.0, size=(8, 15))
    result = fd.fit(_model(3), {"observations": obs, "actions": acts}, restarts=1, max_iter=40)
    assert np.isfinite(result.wfic)
    # Dropping a missing observation changes nothing: same likelihood with those steps NaN.
    data = fd.load_data({"observations": obs, "actions": acts}, result.model)
    assert np.isclose(result.log_likelihood(data), result.log_likelihood())
