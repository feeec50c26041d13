"""Data simulated without fabdsl (plain numpy, written to an .npz by hand) select the true K
through the command line, as a user's own simulator would."""

import json

import numpy as np

from fabdsl.cli import main

MEANS, SDS = np.array([0.5, 1.5, 1.0]), np.array([1.0, 1.5, 0.5])
LAMBDA = np.array([0.6, 0.3, 0.1])  # probability of the nearest, second, third state


def simulate_paper_pomdp(n, T, rng):
    """The POMDP of the paper's section 5.2, written from the paper's description."""
    values = np.array([1.0, 2.0, 3.0])
    s = rng.integers(0, 3, size=n)
    obs, act, states = (np.zeros((n, T)) for _ in range(3))
    for t in range(T):
        states[:, t] = s
        obs[:, t] = rng.normal(values[s], 1.0)
        act[:, t] = rng.normal(MEANS[s], SDS[s])
        target = values[s] + act[:, t]
        # states ordered by distance to the target, ties to the smaller value
        order = np.lexsort((np.broadcast_to(values, (n, 3)),
                            np.abs(values[None, :] - target[:, None])), axis=1)
        rank = rng.choice(3, size=n, p=LAMBDA)
        s = order[np.arange(n), rank]
    return obs, act, states.astype(int)


def test_cli_selects_true_k_on_independently_simulated_data(tmp_path, capsys):
    rng = np.random.default_rng(777)
    obs, act, states = simulate_paper_pomdp(100, 30, rng)
    data = tmp_path / "independent.npz"
    np.savez(data, observations=obs, actions=act, states=states)
    out = tmp_path / "result.json"
    rc = main(["fit", "models/paper_synthetic.py", str(data), "--out", str(out),
               "--restarts", "1", "--seed", "5", "--quiet"])
    assert rc == 0
    result = json.loads(out.read_text())
    assert result["n_states"] == 3
    assert [s["value"] for s in result["states"]] == [1.0, 2.0, 3.0]
    assert np.allclose(result["transition"]["probs"], LAMBDA, atol=0.08)
