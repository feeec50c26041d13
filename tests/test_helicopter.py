"""The helicopter model and flight loader, on SIMULATED data (the recorded flights of
Abbeel et al. are not redistributable)."""

import json

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.io.helicopter import from_flights

TRUTH = json.load(open("examples/helicopter_simulated.truth.json"))


def test_from_flights_takes_norms_and_checks_layout():
    rng = np.random.default_rng(0)
    angles = rng.uniform(-1, 1, size=(3, 10, 3))
    sticks = rng.uniform(-1, 1, size=(3, 10, 4))
    arrays = from_flights(angles, sticks, lengths=np.array([10, 7, 3]))
    assert np.allclose(arrays["observations"], np.sqrt((angles**2).sum(-1)))
    assert np.allclose(arrays["actions"], np.sqrt((sticks**2).sum(-1)))
    data = fd.load_data(arrays, fd.load_model("models/helicopter.py"))
    assert data.n_steps == 20
    with pytest.raises(fd.DataError, match="sticks"):
        from_flights(angles, sticks[..., :3])
    with pytest.raises(fd.DataError, match="differ"):
        from_flights(angles, sticks[:2])


def test_simulated_helicopter_data_select_four_states():
    model = fd.load_model("models/helicopter.py")
    assert model.observation.mstep is None  # Laplace(s, 2): known
    arrays = fd.simulate(model, TRUTH, n=60, T=50, seed=4)
    result = fd.fit(model, arrays, seed=4, restarts=3)
    assert result.n_states == 4
    assert list(result.state_values) == [1.0, 2.0, 3.0, 4.0]  # the known observation pins them
    locs = [row["policy"]["loc"] for row in result.parameters()["states"]]
    true = [s["policy"]["loc"] for s in TRUTH["states"]]
    assert np.allclose(locs, true, atol=0.1), locs
