"""Guards of issue 14: the data scale, non-finite results, memory, the compile cache, and
the clear errors for the inputs that used to raise tracebacks."""

from __future__ import annotations

import json
import os
import pickle
import stat
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from test_cli_errors import (  # noqa: F401
    FAST,
    SYNTHETIC,
    TRUTH,
    fail_cleanly,
    save,
    synthetic,
    write_model,
)

import fabdsl as fd
from fabdsl import guards
from fabdsl.cli import main
from fabdsl.compiler import cache
from fabdsl.compiler.family import CompiledFamily
from fabdsl.errors import DataError, FabdslError

ROOT = Path(__file__).resolve().parents[1]


# ---- the data scale ---------------------------------------------------------------------------

@pytest.mark.parametrize("key", ["observations", "actions"])
def test_values_that_overflow_when_squared_are_refused_naming_the_step(capsys, tmp_path,
                                                                       synthetic, key):  # noqa: F811
    arrays = {k: synthetic[k].copy() for k in ("observations", "actions")}
    arrays[key][2, 5] = 1e300
    data = save(tmp_path, "big.npz", **arrays)
    out = tmp_path / "r.json"
    err = fail_cleanly(capsys, tmp_path, ["fit", SYNTHETIC, data, "--out", out, "--quiet",
                                          *FAST], out=out)
    assert f"data file {data}" in err and f"'{key}' at sequence 2, step 5" in err
    assert "1e+300" in err and "rescale" in err


def test_the_scale_limit_accepts_large_finite_values_and_missing_ones():
    values = np.array([[[1e99], [np.nan], [-1e100]]])
    guards.check_scale(values, np.ones((1, 3), bool), "data", "observations")
    with pytest.raises(DataError, match="sequence 0, step 1"):
        guards.check_scale(np.array([[[0.0], [-1.01e100]]]), np.ones((1, 2), bool), "data",
                           "observations")
    # padding beyond a sequence's length is not data
    guards.check_scale(np.array([[[0.0], [1e300]]]), np.array([[True, False]]), "d", "o")


# ---- non-finite results -------------------------------------------------------------------------

def test_a_non_finite_criterion_or_parameter_is_an_error_naming_it():
    with pytest.raises(FabdslError, match=r"criterion \(wfic = nan\)"):
        guards.check_finite_result(float("nan"), -1.0, {"states": []}, "wfic")
    with pytest.raises(FabdslError, match=r"log-likelihood \(inf\)"):
        guards.check_finite_result(-3.0, float("inf"), {}, "wfic")
    with pytest.raises(FabdslError, match=r"parameter states\[1\]\['policy'\]\['scale'\]"):
        guards.check_finite_result(-3.0, -2.0, {"states": [{"policy": {"scale": 1.0}},
                                                           {"policy": {"scale": np.nan}}]},
                                   "fic")
    guards.check_finite_result(-3.0, -2.0, {"states": [{"policy": {"scale": 1.0}}]}, "fic")


def test_a_fit_result_with_a_nan_criterion_cannot_be_made(synthetic):  # noqa: F811
    model = fd.load_model(SYNTHETIC)
    result = fd.fit(model, {k: synthetic[k] for k in ("observations", "actions")},
                    max_states=2, restarts=1, max_iter=5)
    fields = {name: getattr(result, name) for name in result.__dataclass_fields__}
    with pytest.raises(FabdslError, match="not finite"):
        type(result)(**{**fields, "wfic": float("nan")})
    params = {**result.params, "transition": {k: np.full_like(np.asarray(v, float), np.nan)
                                              if k == "probs" else v
                                              for k, v in result.params["transition"].items()}}
    with pytest.raises(FabdslError, match="transition"):
        type(result)(**{**fields, "params": params})


# ---- memory ----------------------------------------------------------------------

def test_a_model_with_too_many_states_is_refused_before_allocating(capsys, tmp_path):
    text = Path(SYNTHETIC).read_text().replace("States(max=8)", "States(max=100000)")
    model = write_model(tmp_path, "big.py", text)
    data = ROOT / "examples" / "paper_synthetic.npz"
    err = fail_cleanly(capsys, tmp_path, ["fit", model, data, "--quiet", "--restarts", "1"])
    assert "K = 100000" in err and "TiB" in err and "--max-states" in err


def test_simulate_too_long_is_refused(capsys, tmp_path):
    out = tmp_path / "d.npz"
    err = fail_cleanly(capsys, tmp_path, ["simulate", SYNTHETIC, "--params", TRUTH, "--n",
                                          "1", "--T", "100000000000", "-o", out], out=out)
    assert "TiB" in err and "--T" in err


def test_the_limit_can_be_set_and_names_the_option(capsys, tmp_path, monkeypatch,
                                                   synthetic):  # noqa: F811
    monkeypatch.setenv("FABDSL_MEMORY_LIMIT", "1K")
    assert guards.memory_limit() == 1024
    err = fail_cleanly(capsys, tmp_path, ["fit", SYNTHETIC, synthetic["path"], "--quiet",
                                          *FAST])
    assert "--max-states" in err and "1.0 KiB" in err


def test_the_estimate_bounds_the_measured_peak(synthetic):  # noqa: F811
    """The numpy kernel's allocations (tracemalloc sees numpy's) stay below fit_bytes."""
    model = fd.load_model(SYNTHETIC)
    arrays = fd.simulate(model, TRUTH, n=40, T=30, seed=3)
    data = fd.load_data({k: arrays[k] for k in ("observations", "actions")}, model)
    fd.fit(model, data, max_states=6, restarts=1, max_iter=3, kernel="numpy")  # compile
    tracemalloc.start()
    try:
        fd.fit(model, data, max_states=6, restarts=1, max_iter=20, kernel="numpy")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    estimate = guards.fit_bytes(40, 30, 6, guards._transition_tables(model))
    assert peak <= estimate + 4 * 2**20, (peak, estimate)  # + Python objects of the path


# ---- the compile cache ---------------------------------------------------------------------------

@pytest.fixture
def cache_home(tmp_path, monkeypatch):
    root = tmp_path / "cache"
    monkeypatch.setenv("FABDSL_CACHE_DIR", str(root))
    return root


def _count_solves(monkeypatch) -> list:
    calls = []
    original = CompiledFamily._solve

    def counted(self):
        calls.append(1)
        return original(self)

    monkeypatch.setattr(CompiledFamily, "_solve", counted)
    return calls


def test_the_cache_holds_json_and_serves_the_same_derivation(cache_home, monkeypatch):
    calls = _count_solves(monkeypatch)
    first = fd.load_model(SYNTHETIC).describe()
    solved = len(calls)
    assert solved >= 1
    files = list(cache_home.iterdir())
    assert files and all(f.suffix == ".json" for f in files)
    for f in files:
        json.loads(f.read_text())  # plain JSON, no pickle
    assert fd.load_model(SYNTHETIC).describe() == first
    assert len(calls) == solved, "the second compilation solved again: no cache hit"


def test_expressions_round_trip_with_their_assumptions():
    import sympy as sp

    x, s = sp.Symbol("x", real=True), sp.Symbol("scale", positive=True)
    value = ([1, x**2], (sp.log(s) - sp.Rational(3, 7) * x / s + sp.Float("0.25"),), "why",
             True, None)
    assert cache.decode(json.loads(json.dumps(cache.encode(value)))) == value


def test_a_planted_entry_is_never_executed(cache_home, monkeypatch, tmp_path):
    """A pickle, an unknown node and a node naming a non-sympy callable are misses."""
    key = "k"
    cache.store(key, (1, "a"))
    (path,) = cache_home.iterdir()
    marker = tmp_path / "pwned"
    pickled = pickle.dumps((key, 0))
    for text in (pickled.decode("latin1"),
                 json.dumps({"key": key, "value": {"f": "eval", "a": []}}),
                 json.dumps({"key": key, "value": {"f": "system", "a": [f"touch {marker}"]}}),
                 json.dumps({"key": key, "value": {"f": "Symbol", "a": []}})):
        path.write_text(text, encoding="latin1")
        assert cache.load(key) is None
    assert not marker.exists()


def test_a_folder_others_can_write_is_not_used(cache_home):
    cache_home.mkdir()
    assert cache.cache_dir() == cache_home
    for mode in (0o775, 0o757, 0o777):
        cache_home.chmod(mode)
        assert cache.cache_dir() is None, oct(mode)
    cache_home.chmod(0o700)
    assert cache.cache_dir() == cache_home


@pytest.mark.skipif(not hasattr(os, "getuid") or os.getuid() != 0,
                    reason="changing a folder's owner needs root")
def test_a_folder_owned_by_another_user_is_not_used(cache_home):
    cache_home.mkdir(mode=0o700)
    os.chown(cache_home, 65534, -1)
    assert cache.cache_dir() is None
    os.chown(cache_home, 0, -1)
    assert cache.cache_dir() == cache_home


def test_a_link_as_cache_folder_is_not_used(cache_home, tmp_path):
    real = tmp_path / "real"
    real.mkdir(mode=0o700)
    cache_home.symlink_to(real)
    assert cache.cache_dir() is None


def test_a_new_cache_folder_is_private(cache_home):
    assert cache.cache_dir() == cache_home
    assert stat.S_IMODE(cache_home.stat().st_mode) & 0o077 == 0


# ---- clear errors ----------------------------------------------------------------

@pytest.mark.parametrize("argv", [
    ["fit", SYNTHETIC, "DATA", "--seed", "-1"],
    ["simulate", SYNTHETIC, "--params", TRUTH, "--n", "2", "--T", "2", "-o", "x.npz",
     "--seed", "-1"],
    ["evaluate", "RESULT", "--env", SYNTHETIC, "--params", TRUTH, "--seed", "-1"],
])
def test_a_negative_seed_is_a_usage_error(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "--seed: -1: expected an integer of at least 0" in err
    assert "Traceback" not in err


def test_npy_data_is_named_as_such(capsys, tmp_path):
    data = tmp_path / "data.npy"
    np.save(data, np.zeros((3, 4)))
    err = fail_cleanly(capsys, tmp_path, ["fit", SYNTHETIC, data, "--quiet", *FAST])
    assert "single .npy array" in err and "np.savez" in err


def test_json_given_as_data_is_named_as_such(capsys, tmp_path):
    data = tmp_path / "truth.json"
    data.write_text(Path(TRUTH).read_text())
    err = fail_cleanly(capsys, tmp_path, ["fit", SYNTHETIC, data, "--quiet", *FAST])
    assert "looks like a JSON file" in err and "pickled" not in err


def test_an_npz_whose_header_declares_more_than_it_holds_is_refused(tmp_path):
    import zipfile

    path = tmp_path / "lie.npz"
    header = np.lib.format.header_data_from_array_1_0(np.zeros(1))
    header["shape"] = (10**12,)
    with zipfile.ZipFile(path, "w") as zf, zf.open("observations.npy", "w") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(b"\0" * 8)
    with pytest.raises(DataError, match="declares shape"):
        fd.load_data(path, fd.load_model(SYNTHETIC))


@pytest.mark.parametrize("command", ["check", "fit"])
def test_a_model_file_that_exits_is_an_error(capsys, tmp_path, synthetic, command):  # noqa: F811
    model = write_model(tmp_path, "exits.py", "import sys\nsys.exit(0)\n")
    argv = ["check", model] if command == "check" else \
        ["fit", model, synthetic["path"], "--quiet", *FAST]
    err = fail_cleanly(capsys, tmp_path, argv)
    assert "sys.exit(0)" in err and "exits.py" in err


@pytest.mark.parametrize("damage", [
    lambda r: r.update(history=None),
    lambda r: r["history"][0].update(n_states=None),
    lambda r: r["history"][0].update(wfic="x"),
    lambda r: r.update(states=[{"value": None, "policy": {"loc": 0, "scale": 1}}]),
    lambda r: r["states"][0].update(policy={"loc": None, "scale": 1}),
    lambda r: r["states"][0].update(policy={"components": None}),
    lambda r: r.update(events=[None]),
    # found by tests/test_fuzz.py (FABDSL_FUZZ=long): the states list itself malformed
    lambda r: r.update(states=None),
    lambda r: r.update(states=[]),
    lambda r: r.update(states=[None]),
    lambda r: r.update(states={"value": 1}),
    # found by changing each field of a result in turn: a policy that is not an object,
    # read while choosing the figures
    lambda r: r["states"][0].update(policy=1),
])
def test_plot_on_a_malformed_result_is_an_error(capsys, tmp_path, synthetic, damage):  # noqa: F811
    pytest.importorskip("matplotlib")
    good = tmp_path / "good.json"
    assert main(["fit", SYNTHETIC, str(synthetic["path"]), "--out", str(good), "--quiet",
                 *FAST]) == 0
    result = json.loads(good.read_text())
    damage(result)
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(result))
    good.unlink()
    err = fail_cleanly(capsys, tmp_path, ["plot", bad, "--out", tmp_path])
    assert "bad.json" in err or "no iteration history" in err


def test_plot_writes_every_figure_or_none(capsys, tmp_path, synthetic, monkeypatch):  # noqa: F811
    """Found by changing each field of a result in turn: a policy location of 1e308 broke
    matplotlib's ticks only when the policies' figure was rendered, after the trace and
    the transitions had been written. Every figure is now rendered before any is
    written; here the third rendering fails as that one did."""
    pytest.importorskip("matplotlib")
    from fabdsl import plot

    good = tmp_path / "good.json"
    assert main(["fit", SYNTHETIC, str(synthetic["path"]), "--out", str(good), "--quiet",
                 *FAST]) == 0
    rendered = []
    real = plot.render_png

    def third_fails(fig, *args):
        rendered.append(fig)
        if len(rendered) == 3:
            raise ValueError("arange: cannot compute length")
        return real(fig, *args)

    monkeypatch.setattr(plot, "render_png", third_fails)
    err = fail_cleanly(capsys, tmp_path, ["plot", good, "--out", tmp_path])
    assert "good.json: a field is missing or malformed (ValueError" in err
    assert len(rendered) == 3


def test_a_negative_seed_is_a_clear_error_in_the_api():
    model = ROOT / "models" / "gaussian_hmm.py"
    truth = ROOT / "examples" / "gaussian_hmm.truth.json"
    with pytest.raises(FabdslError, match="seed must be an integer of at least 0"):
        fd.simulate(model, truth, 2, 5, seed=-1)
    data = fd.simulate(model, truth, 2, 5, seed=0)
    with pytest.raises(FabdslError, match="seed must be an integer of at least 0"):
        fd.fit(model, data, seed=-1, restarts=1)
