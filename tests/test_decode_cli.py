"""`fabdsl decode`: the decoded file's keys and shapes, its agreement with the Python API,
and user errors (exit 2, one line, no traceback, nothing written)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import fabdsl as fd
from fabdsl.cli import main
from fabdsl.inference import Decoder


def fail_cleanly(capsys, folder: Path, argv, out=None) -> str:
    """Run the CLI expecting a user error: exit 2, one line on stderr, nothing written."""
    before = sorted(folder.rglob("*"))
    rc = main([str(a) for a in argv])
    _, err = capsys.readouterr()
    assert rc == 2, f"exit code {rc}; stderr: {err!r}"
    assert err.startswith("fabdsl: error:") and "Traceback" not in err, err
    assert err.strip().count("\n") == 0, f"more than one line: {err!r}"
    if out is not None:
        assert not Path(out).exists()
    assert sorted(folder.rglob("*")) == before, "files were left behind"
    return err

ROOT = Path(__file__).resolve().parents[1]
SYNTHETIC = str(ROOT / "models" / "paper_synthetic.py")
GAUSSIAN = str(ROOT / "models" / "gaussian_hmm.py")
TRUTH = str(ROOT / "examples" / "paper_synthetic.truth.json")
GAUSSIAN_TRUTH = str(ROOT / "examples" / "gaussian_hmm.truth.json")


@pytest.fixture(scope="module")
def ragged(tmp_path_factory):
    """A data file of sequences of unequal lengths, simulated from the true parameters."""
    folder = tmp_path_factory.mktemp("decode")
    sim = fd.simulate(SYNTHETIC, TRUTH, n=5, T=12, seed=3)
    sim["lengths"] = np.array([12, 7, 1, 12, 3])
    path = folder / "data.npz"
    np.savez(path, **sim)
    return path, sim


def test_decode_writes_every_key_with_its_shape(tmp_path, capsys, ragged):
    data, sim = ragged
    out = tmp_path / "decoded.npz"
    assert main(["decode", SYNTHETIC, str(data), "--params", TRUTH, "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "decoded 5 sequences (35 steps)" in printed and f"wrote {out}" in printed
    with np.load(out) as npz:
        got = {k: npz[k] for k in npz.files}
    assert sorted(got) == sorted(["filtered", "smoothed", "map_states", "map_log_prob",
                                  "log_likelihood", "state_values"])
    n, T, K = 5, 12, 3
    assert got["filtered"].shape == got["smoothed"].shape == (n, T, K)
    assert got["map_states"].shape == (n, T) and got["map_states"].dtype.kind == "i"
    assert got["map_log_prob"].shape == got["log_likelihood"].shape == (n,)
    np.testing.assert_array_equal(got["state_values"], [1, 2, 3])
    lengths = sim["lengths"]
    past = np.arange(T)[None, :] >= lengths[:, None]
    assert np.all(got["map_states"][past] == -1)
    assert np.all((got["map_states"][~past] >= 0) & (got["map_states"][~past] < K))
    np.testing.assert_allclose(got["smoothed"].sum(axis=-1), (~past).astype(float), atol=1e-12)
    # the file holds what the Python API computes
    api = Decoder(SYNTHETIC, TRUTH).decode(str(data))
    for key, value in api.arrays().items():
        np.testing.assert_array_equal(got[key], value)
    assert not [p for p in tmp_path.iterdir() if p.name != "decoded.npz"]  # no temporary


def test_decode_with_a_result_file_of_a_plain_hmm(tmp_path, capsys):
    """An HMM without actions, its parameters from a result file of fabdsl fit."""
    sim = fd.simulate(GAUSSIAN, GAUSSIAN_TRUTH, n=20, T=30, seed=0)
    data = tmp_path / "hmm.npz"
    np.savez(data, **sim)
    result = tmp_path / "result.json"
    assert main(["fit", GAUSSIAN, str(data), "--out", str(result), "--quiet",
                 "--restarts", "1", "--criterion", "fic"]) == 0
    out = tmp_path / "decoded.npz"
    assert main(["decode", GAUSSIAN, str(data), "--params", str(result),
                 "--out", str(out)]) == 0
    fitted = fd.load_result(result, GAUSSIAN)
    with np.load(out) as npz:
        np.testing.assert_allclose(npz["log_likelihood"].sum(), fitted.log_likelihood(sim),
                                   rtol=1e-12)
        np.testing.assert_array_equal(npz["state_values"], fitted.state_values)
    capsys.readouterr()


@pytest.mark.parametrize("case", ["no params file", "params of another model", "no data",
                                  "out is an input", "numpy file as data", "bad model"])
def test_decode_user_errors(tmp_path, capsys, ragged, case):
    data, _ = ragged
    out = tmp_path / "decoded.npz"
    argv = {
        "no params file": ["decode", SYNTHETIC, data, "--params", tmp_path / "none.json",
                           "--out", out],
        "params of another model": ["decode", SYNTHETIC, data, "--params", GAUSSIAN_TRUTH,
                                    "--out", out],
        "no data": ["decode", SYNTHETIC, tmp_path / "none.npz", "--params", TRUTH,
                    "--out", out],
        "out is an input": ["decode", SYNTHETIC, data, "--params", TRUTH, "--out", data],
        "numpy file as data": ["decode", SYNTHETIC, tmp_path / "x.npy", "--params", TRUTH,
                               "--out", out],
        "bad model": ["decode", tmp_path / "none.py", data, "--params", TRUTH, "--out", out],
    }[case]
    if case == "numpy file as data":
        np.save(tmp_path / "x.npy", np.zeros(3))
    err = fail_cleanly(capsys, tmp_path, argv, out=None if case == "out is an input" else out)
    expected = {"no params file": "none.json", "params of another model": "policy parameter",
                "no data": "none.npz", "out is an input": "decoded file",
                "numpy file as data": "single .npy array", "bad model": "none.py"}[case]
    assert expected in err, err
