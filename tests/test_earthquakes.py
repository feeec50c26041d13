"""The earthquake counts (examples/earthquakes.csv, issue 13): maximum-likelihood Poisson
HMM fits for K = 1..4 reach the published reference log-likelihoods, and FIC's choice.

The references (Zucchini & MacDonald 2009's series, recomputed with 40 EM starts and a
freely learned initial distribution) are in ../shared/data/earthquakes.json; their
values are copied here so that the test runs from a fresh clone. With the default
k-means starts, no restart reached the K = 4 value; the ``spread`` start
(`fabdsl.engine.init.spread_start`) does, over 40 seeded restarts.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

import fabdsl as fd

pytest.importorskip("pandas")

ROOT = Path(__file__).resolve().parents[1]
MODEL = ROOT / "models" / "earthquakes.py"
DATA = ROOT / "examples" / "earthquakes.csv"
SHARED = ROOT.parent / "shared" / "data" / "earthquakes.json"
# poisson_hmm_learned_initial of earthquakes.json
REFERENCE = {1: -391.9189, 2: -341.8787, 3: -328.5275, 4: -326.4106}


@pytest.fixture(scope="module")
def quakes():
    model = fd.load_model(MODEL)
    return model, fd.load_data(DATA, model, order="year")


def test_the_csv_holds_the_107_counts_from_1900_in_order(quakes):
    _, data = quakes
    assert data.n_sequences == 1 and data.max_length == 107
    counts = data.observations[0, :, 0]
    assert counts[:3].tolist() == [13, 14, 8] and counts[-2:].tolist() == [11, 11]
    if SHARED.exists():  # beside the project checkout: the very series of the JSON
        assert counts.tolist() == json.loads(SHARED.read_text())["counts"]


@pytest.mark.parametrize("K", [1, 2, 3, 4])
def test_maximum_likelihood_reaches_the_reference(quakes, K):
    model, data = quakes
    result = fd.fit(model, data, criterion="ml", max_states=K, restarts=40, seed=0,
                    init="spread")
    assert result.n_states == K
    assert result.train_log_likelihood >= REFERENCE[K] - 0.01
    # and no higher than a little above: the fit is a likelihood, not a bug
    assert result.train_log_likelihood <= REFERENCE[K] + 0.2


def test_fic_chooses_three_states_with_the_published_rates(quakes):
    model, data = quakes
    result = fd.fit(model, data, criterion="fic", seed=0)
    assert result.n_states == 3
    rates = sorted(float(np.ravel(s["observation"]["rate"])[0])
                   for s in result.parameters()["states"])
    np.testing.assert_allclose(rates, [13.1, 19.7, 29.7], atol=0.3)
