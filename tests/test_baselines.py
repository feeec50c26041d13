"""The BIC (and cross-validation) baselines: ML over a grid of K (and J), spec §3.

* On well separated Gaussian HMM data BIC picks the true K = 3; the grid covers the whole
  range, the log-likelihood rises with K (up to EM's local optima), and every BIC value
  equals log-likelihood − (D / 2) log N with D counted by hand for this model.
* The free-parameter counts of the paper's models (nearest-rank, mixture) by hand.
* The grid is in the result object, its summary and the saved JSON; the CLI
  ``--criterion bic`` works, and its misuse is a clear error.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.baselines import n_parameters, with_max_components
from fabdsl.cli import main
from fabdsl.io.params import params_from_json

ROOT = Path(__file__).resolve().parents[1]
HMM = str(ROOT / "models" / "gaussian_hmm.py")
HMM_TRUTH = str(ROOT / "examples" / "gaussian_hmm.truth.json")
SYNTHETIC = str(ROOT / "models" / "paper_synthetic.py")
MIXTURE = str(ROOT / "models" / "paper_synthetic_mixture.py")
TRUTH = str(ROOT / "examples" / "paper_synthetic.truth.json")


def hmm_count(K: int) -> int:
    """Gaussian HMM: loc and scale per state, a tabular row of K − 1 per state, and a
    learned initial distribution (K − 1)."""
    return 2 * K + K * (K - 1) + (K - 1)


@pytest.fixture(scope="module")
def hmm_data(tmp_path_factory):
    path = tmp_path_factory.mktemp("bic") / "hmm.npz"
    sim = fd.simulate(HMM, HMM_TRUTH, n=20, T=50, seed=3)
    np.savez(path, **sim)
    return path


@pytest.fixture(scope="module")
def bic_result(hmm_data):
    return fd.fit_bic(HMM, hmm_data, k_range=range(1, 6), restarts=1, seed=0)


def test_bic_picks_the_true_number_of_states(bic_result):
    assert bic_result.n_states == 3
    assert bic_result.criterion == "bic"
    grid = bic_result.grid
    assert [g["n_states"] for g in grid] == [1, 2, 3, 4, 5]
    best = max(grid, key=lambda g: g["bic"])
    assert best["n_states"] == 3 and bic_result.wfic == best["bic"]
    assert bic_result.train_log_likelihood == best["log_likelihood"]


def test_bic_values_recomputed_from_the_counts(bic_result):
    N = 20 * 50
    liks = [g["log_likelihood"] for g in bic_result.grid]
    for g in bic_result.grid:
        K = g["n_states"]
        assert g["n_params"] == hmm_count(K)
        assert g["bic"] == pytest.approx(g["log_likelihood"] - 0.5 * hmm_count(K) * math.log(N),
                                         abs=1e-9)
        assert g["seconds"] >= 0
    # nested models: more states never fit worse, up to EM's local optima (one restart)
    for k in range(1, len(liks)):
        assert liks[k] >= max(liks[:k]) - 10.0, liks
    assert liks[2] - liks[0] > 100  # the true K is far better than one state


def test_grid_in_summary_and_saved_json(bic_result, tmp_path):
    text = bic_result.summary()
    assert "criterion bic" in text and "grid:" in text
    header = next(ln for ln in text.splitlines() if ln.startswith("grid:"))
    assert header.split() == ["grid:", "K", "log-lik", "D", "BIC", "s"]
    path = tmp_path / "bic.json"
    bic_result.save(path)
    saved = json.loads(path.read_text())
    assert saved["criterion"] == "bic" and saved["n_states"] == 3
    assert [g["n_states"] for g in saved["grid"]] == [1, 2, 3, 4, 5]
    assert saved["grid"][2]["bic"] == pytest.approx(bic_result.grid[2]["bic"])
    assert saved["options"]["baseline"] == "bic" and saved["options"]["k_range"] == [1, 2, 3, 4, 5]
    assert saved["wfic"] == pytest.approx(bic_result.grid[2]["bic"])
    # and it is a valid parameters file: it simulates
    assert fd.simulate(HMM, str(path), n=2, T=3)["states"].shape == (2, 3)


def test_parameter_counts_of_the_paper_models():
    m = fd.load_model(SYNTHETIC)
    states, params = params_from_json(m, fd.read_result(TRUTH), "truth")
    assert n_parameters(m, states, params) == 3 * 2 + 2  # (loc, scale) per state, λ shared
    mix = fd.load_model(MIXTURE)
    truth = {"states": [
        {"value": 1, "policy": {"weights": [1.0], "components": [{"loc": 0.5, "scale": 1}]}},
        {"value": 2, "policy": {"weights": [0.4, 0.6], "components": [
            {"loc": 1.0, "scale": 1}, {"loc": 2.0, "scale": 1}]}},
        {"value": 3, "policy": {"weights": [1.0], "components": [{"loc": 1.0, "scale": .5}]}}],
        "transition": {"probs": [0.6, 0.3, 0.1]}}
    states, params = params_from_json(mix, truth, "truth")
    # J_k (D_c + 1) - 1 per state with D_c = 2, J = (1, 2, 1); K - 1 = 2 global
    assert n_parameters(mix, states, params) == 2 + 5 + 2 + 2


def test_with_max_components_keeps_the_model_file():
    mix = fd.load_model(MIXTURE)
    two = with_max_components(mix, 2)
    assert two.policy.J == 2 and mix.policy.J == 5
    assert two.source_hash == mix.source_hash and two.name == mix.name
    with pytest.raises(fd.FabdslError, match="fd.Mixture"):
        with_max_components(SYNTHETIC, 2)


def test_mixture_grid_over_k_and_j():
    data = fd.simulate(SYNTHETIC, TRUTH, n=20, T=30, seed=2)
    res = fd.fit_bic(MIXTURE, data, k_range=[2, 3], j_range=[1, 2], restarts=1,
                     max_iter=60)
    points = [(g["n_states"], g["n_components"]) for g in res.grid]
    assert points == [(2, 1), (2, 2), (3, 1), (3, 2)]
    for g in res.grid:
        K, J = g["n_states"], g["n_components"]
        assert g["n_params"] == K * (3 * J - 1) + K - 1
        assert g["bic"] == pytest.approx(g["log_likelihood"] - 0.5 * g["n_params"]
                                         * math.log(600))
    best = max(res.grid, key=lambda g: g["bic"])
    assert res.n_states == best["n_states"]
    chosen = [row["complexity"]["policy"]["components"] for row in res.parameters()["states"]]
    assert chosen == [best["n_components"]] * best["n_states"]


def test_cross_validation_picks_the_true_number_of_states(hmm_data):
    res = fd.fit(HMM, hmm_data, criterion="cv", k_range=range(2, 5), folds=3, restarts=1)
    assert res.n_states == 3 and res.criterion == "cv"
    assert [g["n_states"] for g in res.grid] == [2, 3, 4]
    for g in res.grid:
        assert g["cv_log_likelihood"] == pytest.approx(sum(g["fold_log_likelihoods"]))
        assert len(g["fold_log_likelihoods"]) == 3


def test_api_errors(hmm_data):
    with pytest.raises(fd.FabdslError, match="declares at most 6 states"):
        fd.fit_bic(HMM, hmm_data, k_range=[2, 7], restarts=1)
    with pytest.raises(fd.FabdslError, match="no fd.Mixture policy"):
        fd.fit_bic(HMM, hmm_data, k_range=[2], j_range=[1, 2])
    with pytest.raises(fd.FabdslError, match="k_range must be"):
        fd.fit_bic(HMM, hmm_data, k_range=[])
    with pytest.raises(fd.FabdslError, match="unknown fit options"):
        fd.fit(HMM, hmm_data, k_range=[1, 2])  # a grid option without a grid criterion


# ---- the command line -----------------------------------------------------------------------

def run(capsys, argv):
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def test_cli_criterion_bic(capsys, tmp_path, hmm_data):
    out = tmp_path / "bic.json"
    rc, stdout, err = run(capsys, ["fit", HMM, hmm_data, "--criterion", "bic", "--k-range", 1, 4,
                                   "--restarts", 1, "--quiet", "--out", out])
    assert rc == 0, err
    saved = json.loads(out.read_text())
    assert saved["criterion"] == "bic" and saved["n_states"] == 3
    assert [g["n_states"] for g in saved["grid"]] == [1, 2, 3, 4]
    rc, stdout, err = run(capsys, ["fit", HMM, hmm_data, "--criterion", "bic", "--max-states", 3,
                                   "--restarts", 1])
    assert rc == 0, err
    assert "criterion bic" in stdout and "selected K = 3" in stdout and "grid:" in stdout
    assert len([ln for ln in stdout.splitlines() if ln.startswith("      ")]) == 3  # K = 1..3


@pytest.mark.parametrize("extra,message", [
    (["--k-range", 1, 3], "--k-range needs --criterion bic or cv"),
    (["--criterion", "bic", "--j-range", 1, 2], "no fd.Mixture policy"),
    (["--criterion", "bic", "--k-range", 3, 1], "--k-range 3 1: expected 1 <= min <= max"),
    (["--criterion", "bic", "--k-range", 1, 9], "declares at most 6 states"),
    (["--criterion", "bic", "--merge"], "drop --merge and --no-moves"),
])
def test_cli_bic_errors(capsys, hmm_data, extra, message):
    rc, _, err = run(capsys, ["fit", HMM, hmm_data, "--quiet", *extra])
    assert rc == 2
    assert err.startswith("fabdsl: error:") and message in err and "Traceback" not in err
