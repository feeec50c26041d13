"""The ``fabdsl`` command line end to end: simulate, fit, check (spec §7 contracts).

The CLI runs in-process through `fabdsl.cli.main`; fits are kept tiny (3 states, 1 restart,
30 iterations) so the whole file runs in a few seconds.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from fabdsl.cli import main

ROOT = Path(__file__).resolve().parents[1]
SYNTHETIC = str(ROOT / "models" / "paper_synthetic.py")
GAUSSIAN_HMM = str(ROOT / "models" / "gaussian_hmm.py")
TRUTH = str(ROOT / "examples" / "paper_synthetic.truth.json")
FAST = ["--max-states", "3", "--restarts", "1", "--max-iter", "30"]

# Spec §7: the keys every result file carries.
RESULT_KEYS = ("format_version", "n_states", "wfic", "log_likelihood", "criterion", "converged",
               "n_iter", "history", "states", "transition", "initial", "weights", "seed", "model")
STATE_KEYS = ("value", "occupancy", "policy", "observation")

# Two well separated Gaussian states for the plain HMM (no actions).
HMM_TRUTH = {
    "n_states": 2,
    "states": [
        {"value": 1, "observation": {"loc": -2.0, "scale": 0.5}},
        {"value": 2, "observation": {"loc": 2.0, "scale": 0.5}},
    ],
    "transition": {"family": "tabular", "probs": [[0.9, 0.1], [0.2, 0.8]]},
    "initial": {"family": "learned", "probs": [0.5, 0.5]},
}


def run(capsys, argv):
    """Run the CLI in-process: (exit code, stdout, stderr)."""
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def numbers(obj):
    """Every number (and null, the result file's NaN) inside a JSON value."""
    if isinstance(obj, dict):
        for v in obj.values():
            yield from numbers(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from numbers(v)
    elif obj is None or (isinstance(obj, (int, float)) and not isinstance(obj, bool)):
        yield obj


def assert_all_finite(obj, what):
    for x in numbers(obj):
        assert x is not None and math.isfinite(x), f"{what} holds a non-finite number: {x!r}"


# ---- shared fixtures: one simulated data set and one fit per module --------------------

@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    return tmp_path_factory.mktemp("cli")


@pytest.fixture(scope="module")
def synthetic_data(workdir):
    path = workdir / "data.npz"
    rc = main(["simulate", SYNTHETIC, "--params", TRUTH, "--n", "20", "--T", "30",
               "--seed", "1", "-o", str(path)])
    assert rc == 0
    return path


@pytest.fixture(scope="module")
def fitted(workdir, synthetic_data):
    path = workdir / "result.json"
    rc = main(["fit", SYNTHETIC, str(synthetic_data), "--out", str(path), "--seed", "7",
               "--quiet", *FAST])
    assert rc == 0
    return path


# ---- simulate ---------------------------------------------------------------------------

def test_simulate_writes_npz_of_the_right_shapes(capsys, tmp_path):
    out = tmp_path / "data.npz"
    rc, stdout, err = run(capsys, ["simulate", SYNTHETIC, "--params", TRUTH, "--n", "20",
                                   "--T", "30", "--seed", "1", "-o", out])
    assert rc == 0, err
    assert "wrote 20 sequences of 30 steps" in stdout
    assert str(out) in stdout
    with np.load(out, allow_pickle=False) as npz:
        assert {"observations", "actions", "states"} <= set(npz.files)
        obs, act, states = npz["observations"], npz["actions"], npz["states"]
        assert obs.shape == (20, 30)
        assert act.shape == (20, 30)
        assert states.shape == (20, 30)
        assert np.isfinite(obs).all() and np.isfinite(act).all()
        assert states.dtype.kind in "iu"
        # indices into the 3 states of the truth file
        assert states.min() >= 0 and states.max() < 3
        if "seed" in npz.files:
            assert int(npz["seed"]) == 1
    # nothing else was left in the folder (no temporary files)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["data.npz"]


def test_simulate_is_reproducible_by_seed(capsys, tmp_path):
    paths = {}
    for name, seed in (("a", 4), ("b", 4), ("c", 5)):
        paths[name] = tmp_path / f"{name}.npz"
        rc, _, err = run(capsys, ["simulate", SYNTHETIC, "--params", TRUTH, "--n", "4",
                                  "--T", "6", "--seed", seed, "-o", paths[name]])
        assert rc == 0, err
    a, b, c = (dict(np.load(paths[k])) for k in "abc")
    for key in ("observations", "actions", "states"):
        np.testing.assert_array_equal(a[key], b[key])
    assert not np.array_equal(a["actions"], c["actions"])


def test_simulate_from_a_result_file(capsys, tmp_path, fitted):
    n_states = json.loads(fitted.read_text())["n_states"]
    out = tmp_path / "again.npz"
    rc, stdout, err = run(capsys, ["simulate", SYNTHETIC, "--params", fitted, "--n", "5",
                                   "--T", "10", "--seed", "2", "-o", out])
    assert rc == 0, err
    assert "wrote 5 sequences of 10 steps" in stdout
    with np.load(out, allow_pickle=False) as npz:
        assert npz["observations"].shape == (5, 10)
        assert npz["actions"].shape == (5, 10)
        assert npz["states"].shape == (5, 10)
        assert npz["states"].min() >= 0 and npz["states"].max() < n_states


# ---- fit --------------------------------------------------------------------------------

def test_fit_exits_0_prints_selection_and_writes_result(capsys, tmp_path, synthetic_data):
    out = tmp_path / "result.json"
    rc, stdout, err = run(capsys, ["fit", SYNTHETIC, synthetic_data, "--out", out,
                                   "--seed", "11", *FAST])
    assert rc == 0, err
    assert "Traceback" not in err
    match = re.search(r"selected K = (\d+)", stdout)
    assert match, stdout
    assert f"result written to {out}" in stdout
    result = json.loads(out.read_text())
    assert int(match.group(1)) == result["n_states"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["result.json"]


def test_result_file_has_every_key_of_the_contract(fitted, synthetic_data):
    result = json.loads(fitted.read_text())
    missing = [k for k in RESULT_KEYS if k not in result]
    assert not missing, f"result file lacks {missing}"

    assert result["format_version"] == 1
    assert result["criterion"] == "wfic"
    assert result["seed"] == 7
    assert isinstance(result["converged"], bool)
    assert isinstance(result["n_iter"], int) and result["n_iter"] >= 1
    assert isinstance(result["n_states"], int) and 1 <= result["n_states"] <= 3
    for key in ("wfic", "log_likelihood"):
        assert isinstance(result[key], float) and math.isfinite(result[key]), key

    model = result["model"]
    assert model["name"] == "paper-synthetic"
    assert re.fullmatch(r"[0-9a-f]{16,}", model["source_hash"]), model["source_hash"]

    # history: one object per iteration, each with wfic and n_states
    history = result["history"]
    assert isinstance(history, list) and len(history) == result["n_iter"]
    for entry in history:
        assert isinstance(entry, dict)
        assert math.isfinite(entry["wfic"])
        assert isinstance(entry["n_states"], int) and entry["n_states"] >= 1
    assert history[-1]["n_states"] == result["n_states"]

    # states: one per surviving state, with value, occupancy, policy, observation
    states = result["states"]
    assert len(states) == result["n_states"]
    for row in states:
        missing = [k for k in STATE_KEYS if k not in row]
        assert not missing, f"state {row} lacks {missing}"
        assert isinstance(row["policy"], dict) and isinstance(row["observation"], dict)
        assert set(row["policy"]) == {"loc", "scale"}
        assert row["policy"]["scale"] > 0
        assert row["occupancy"] >= 0
    values = [row["value"] for row in states]
    assert len(set(values)) == len(values)
    # occupancies are posterior state counts: they add up to the steps of the data
    assert sum(row["occupancy"] for row in states) == pytest.approx(20 * 30, rel=1e-6)

    trans = result["transition"]
    assert trans["family"] == "nearest-rank"
    assert len(trans["probs"]) == result["n_states"]
    assert sum(trans["probs"]) == pytest.approx(1.0)
    assert min(trans["probs"]) >= 0
    init = result["initial"]
    assert len(init["probs"]) == result["n_states"]
    assert sum(init["probs"]) == pytest.approx(1.0)
    assert isinstance(result["weights"], dict) and "normalise" in result["weights"]

    for key in ("n_states", "wfic", "log_likelihood", "n_iter", "history", "states",
                "transition", "initial", "seed"):
        assert_all_finite(result[key], key)


def test_same_seed_gives_identical_result_files(capsys, tmp_path, synthetic_data):
    texts = []
    for name in ("a.json", "b.json"):
        rc, _, err = run(capsys, ["fit", SYNTHETIC, synthetic_data, "--out", tmp_path / name,
                                  "--seed", "3", "--quiet", *FAST])
        assert rc == 0, err
        texts.append(json.loads((tmp_path / name).read_text()))
    a, b = texts
    assert "seconds" in a
    a.pop("seconds")
    b.pop("seconds")
    assert a == b


def test_quiet_prints_nothing(capsys, tmp_path, synthetic_data):
    out = tmp_path / "result.json"
    rc, stdout, err = run(capsys, ["fit", SYNTHETIC, synthetic_data, "--out", out,
                                   "--quiet", *FAST])
    assert rc == 0, err
    assert stdout == ""
    assert err == ""
    assert json.loads(out.read_text())["n_states"] >= 1


def test_gaussian_hmm_fits_simulated_data_with_fic(capsys, tmp_path):
    truth = tmp_path / "hmm_truth.json"
    truth.write_text(json.dumps(HMM_TRUTH))
    data = tmp_path / "hmm.npz"
    rc, _, err = run(capsys, ["simulate", GAUSSIAN_HMM, "--params", truth, "--n", "10",
                              "--T", "30", "--seed", "0", "-o", data])
    assert rc == 0, err
    with np.load(data, allow_pickle=False) as npz:
        assert "actions" not in npz.files
        assert npz["observations"].shape == (10, 30)

    out = tmp_path / "hmm_result.json"
    rc, stdout, err = run(capsys, ["fit", GAUSSIAN_HMM, data, "--criterion", "fic",
                                   "--out", out, *FAST])
    assert rc == 0, err
    assert "selected K =" in stdout
    result = json.loads(out.read_text())
    assert result["criterion"] == "fic"
    assert result["model"]["name"] == "gaussian-hmm"
    assert result["n_states"] == len(result["states"])
    # two well separated states: FIC picks 2 out of 3
    assert result["n_states"] == 2
    locs = sorted(row["observation"]["loc"] for row in result["states"])
    assert locs == pytest.approx([-2.0, 2.0], abs=0.3)
    assert_all_finite(result["states"], "states")
    assert_all_finite(result["transition"], "transition")


def test_gaussian_hmm_result_states_follow_the_contract(capsys, tmp_path):
    """Spec §7: every state object has `value`, `occupancy`, `policy`, `observation`, also
    for a model without actions (the policy object is then empty, as the observation
    object of paper_synthetic is)."""
    truth = tmp_path / "hmm_truth.json"
    truth.write_text(json.dumps(HMM_TRUTH))
    data = tmp_path / "hmm.npz"
    assert main(["simulate", GAUSSIAN_HMM, "--params", str(truth), "--n", "6", "--T", "20",
                 "-o", str(data)]) == 0
    out = tmp_path / "hmm_result.json"
    assert main(["fit", GAUSSIAN_HMM, str(data), "--criterion", "fic", "--out", str(out),
                 "--quiet", *FAST]) == 0
    capsys.readouterr()
    for row in json.loads(out.read_text())["states"]:
        missing = [k for k in STATE_KEYS if k not in row]
        assert not missing, f"state object {row} lacks {missing}"
        assert row["policy"] == {}


# ---- check ------------------------------------------------------------------------------

def test_check_prints_counts_and_mstep(capsys):
    rc, stdout, err = run(capsys, ["check", SYNTHETIC])
    assert rc == 0, err
    assert "paper-synthetic" in stdout
    # the Normal policy has two free parameters per state, solved in closed form
    policy = stdout[stdout.index("policy:"):]
    assert "free parameters per state: 2" in policy
    assert "closed-form" in policy
    # the observation N(o; s, 1) has none
    observation = stdout[stdout.index("observation:"):stdout.index("policy:")]
    assert "free parameters per state: 0" in observation
    assert "nearest-rank" in stdout


def test_check_gaussian_hmm(capsys):
    rc, stdout, err = run(capsys, ["check", GAUSSIAN_HMM])
    assert rc == 0, err
    assert "free parameters per state: 2" in stdout
    assert "closed-form" in stdout
    assert "action:" not in stdout
