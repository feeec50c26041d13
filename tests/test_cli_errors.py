"""User errors on the command line: exit code 2, one paragraph on stderr starting with
"fabdsl: error:" that names what is at fault, no traceback, and nothing written.

Each test builds its bad input in `tmp_path`; `fail_cleanly` also checks that the folder holds
exactly the files it held before the command (no result file, no temporary file).
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fabdsl.cli import main

ROOT = Path(__file__).resolve().parents[1]
SYNTHETIC = str(ROOT / "models" / "paper_synthetic.py")
TRUTH = str(ROOT / "examples" / "paper_synthetic.truth.json")
FIXTURES = ROOT / "tests" / "models"
FAST = ["--max-states", "3", "--restarts", "1", "--max-iter", "30"]
N, T = 6, 8


def listing(folder: Path) -> list[str]:
    """Every file below `folder`, hidden ones included (temporary files start with a dot)."""
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


def fail_cleanly(capsys, tmp_path, argv, out=None) -> str:
    """Run the CLI in-process, expecting a user error; returns the message on stderr."""
    before = listing(tmp_path)
    escaped = None
    try:
        rc = main([str(a) for a in argv])
    except Exception as exc:  # a user error must never escape as an exception
        escaped = exc
    if escaped is not None:
        pytest.fail(f"fabdsl raised {type(escaped).__name__}: {escaped} instead of reporting "
                    f"a 'fabdsl: error:' message", pytrace=False)
    stdout, err = capsys.readouterr()
    assert rc == 2, f"exit code {rc}; stderr: {err!r}"
    assert err.startswith("fabdsl: error:"), err
    assert "Traceback" not in err, err
    assert "\n\n" not in err.strip(), f"more than one paragraph: {err!r}"
    assert err.strip().count("\n") == 0, f"more than one line: {err!r}"
    if out is not None:
        assert not Path(out).exists(), f"{out} was written despite the error"
    assert listing(tmp_path) == before, "files were left behind"
    return err


def fit_args(model, data, out):
    return ["fit", model, data, "--out", out, "--quiet", *FAST]


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    """Arrays of a small data set simulated from paper_synthetic's truth."""
    path = tmp_path_factory.mktemp("data") / "data.npz"
    assert main(["simulate", SYNTHETIC, "--params", TRUTH, "--n", str(N), "--T", str(T),
                 "--seed", "1", "-o", str(path)]) == 0
    with np.load(path, allow_pickle=False) as npz:
        return {"observations": npz["observations"], "actions": npz["actions"],
                "path": path}


def save(tmp_path, name, **arrays) -> Path:
    path = tmp_path / name
    np.savez(path, **arrays)
    return path


def write_model(tmp_path, name, text) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


HEADER = "import fabdsl as fd\n\n"
SPACES = (
    'model = fd.Model("bad", states=fd.States(max=3))\n'
    "s = model.state\n"
    "a = model.action(fd.Real())\n"
    "o = model.observation(fd.Real())\n"
    "model.observe(o, fd.Normal(loc=s, scale=1))\n"
)


# ---- data files -------------------------------------------------------------------------

def test_data_missing_actions(capsys, tmp_path, synthetic):
    data = save(tmp_path, "no_actions.npz", observations=synthetic["observations"])
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, fit_args(SYNTHETIC, data, out), out)
    assert "no_actions.npz" in err
    assert "'actions'" in err


def test_data_missing_observations(capsys, tmp_path, synthetic):
    data = save(tmp_path, "no_obs.npz", actions=synthetic["actions"])
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, fit_args(SYNTHETIC, data, out), out)
    assert "no_obs.npz" in err
    assert "'observations'" in err


def test_data_actions_and_observations_of_mismatched_shapes(capsys, tmp_path, synthetic):
    data = save(tmp_path, "mismatch.npz", observations=synthetic["observations"],
                actions=synthetic["actions"][:, :-1])
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, fit_args(SYNTHETIC, data, out), out)
    assert "mismatch.npz" in err
    assert "'actions'" in err and "'observations'" in err
    assert f"({N}, {T - 1})" in err and f"({N}, {T})" in err


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
def test_data_non_finite_action_names_sequence_and_step(capsys, tmp_path, synthetic, bad):
    actions = synthetic["actions"].copy()
    actions[2, 5] = bad
    data = save(tmp_path, "nonfinite.npz", observations=synthetic["observations"],
                actions=actions)
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, fit_args(SYNTHETIC, data, out), out)
    assert "nonfinite.npz" in err
    assert "'actions'" in err
    assert "sequence 2" in err and "step 5" in err


@pytest.mark.parametrize("length", [0, T + 1], ids=["zero", "T+1"])
def test_data_lengths_out_of_range_names_sequence(capsys, tmp_path, synthetic, length):
    lengths = np.full(N, T)
    lengths[3] = length
    data = save(tmp_path, "lengths.npz", observations=synthetic["observations"],
                actions=synthetic["actions"], lengths=lengths)
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, fit_args(SYNTHETIC, data, out), out)
    assert "lengths.npz" in err
    assert "'lengths'" in err
    assert "sequence 3" in err
    assert str(length) in err


@pytest.mark.parametrize("value", [3, -1, 1.5], ids=["too-large", "negative", "fraction"])
def test_discrete_action_outside_its_declared_range(capsys, tmp_path, synthetic, value):
    actions = np.random.default_rng(0).integers(0, 3, size=(N, T)).astype(float)
    actions[4, 6] = value
    data = save(tmp_path, "discrete.npz", observations=synthetic["observations"],
                actions=actions)
    out = tmp_path / "result.json"
    model = FIXTURES / "discrete_actions.py"
    err = fail_cleanly(capsys, tmp_path, fit_args(model, data, out), out)
    assert "discrete.npz" in err
    assert "'actions'" in err
    assert "sequence 4" in err and "step 6" in err
    assert "0 to 2" in err


def test_data_file_that_is_not_an_npz(capsys, tmp_path):
    data = tmp_path / "notes.npz"
    data.write_text("these are not arrays\n")
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, fit_args(SYNTHETIC, data, out), out)
    assert "notes.npz" in err


def test_data_file_with_an_object_array_is_refused(capsys, tmp_path, synthetic):
    ragged = np.empty(2, dtype=object)
    ragged[0] = synthetic["observations"][0]
    ragged[1] = synthetic["observations"][1][:3]
    data = save(tmp_path, "objects.npz", observations=ragged, actions=synthetic["actions"])
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, fit_args(SYNTHETIC, data, out), out)
    assert "objects.npz" in err
    assert "object" in err or "pickle" in err


def test_data_file_that_does_not_exist(capsys, tmp_path):
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, fit_args(SYNTHETIC, tmp_path / "nope.npz", out), out)
    assert "nope.npz" in err


# ---- model files ------------------------------------------------------------------------

def test_model_file_that_does_not_exist(capsys, tmp_path, synthetic):
    out = tmp_path / "result.json"
    model = tmp_path / "missing_model.py"
    err = fail_cleanly(capsys, tmp_path, fit_args(model, synthetic["path"], out), out)
    assert "missing_model.py" in err


def test_model_file_that_does_not_exist_for_check(capsys, tmp_path):
    err = fail_cleanly(capsys, tmp_path, ["check", tmp_path / "missing_model.py"])
    assert "missing_model.py" in err


def test_model_file_with_a_syntax_error(capsys, tmp_path, synthetic):
    model = write_model(tmp_path, "syntax.py",
                        HEADER + 'model = fd.Model("broken", states=fd.States(max=3)\n')
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, fit_args(model, synthetic["path"], out), out)
    assert "syntax.py" in err
    assert "SyntaxError" in err
    assert "line 3" in err


def test_model_file_that_raises(capsys, tmp_path, synthetic):
    model = write_model(tmp_path, "raises.py", HEADER + 'raise RuntimeError("boom")\n')
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, fit_args(model, synthetic["path"], out), out)
    assert "raises.py" in err
    assert "RuntimeError" in err and "boom" in err
    assert "line 3" in err


def test_model_file_that_raises_given_a_relative_path(capsys, tmp_path, monkeypatch):
    """The line of the failure is named also when the file is given relative to the cwd."""
    write_model(tmp_path, "raises.py", HEADER + 'raise RuntimeError("boom")\n')
    monkeypatch.chdir(tmp_path)
    err = fail_cleanly(capsys, tmp_path, ["check", "raises.py"])
    assert "raises.py" in err and "boom" in err
    assert "line 3" in err


def test_model_file_that_is_not_utf8(capsys, tmp_path):
    model = tmp_path / "latin1.py"
    model.write_bytes(b"import fabdsl as fd\n# caf\xe9\n")
    err = fail_cleanly(capsys, tmp_path, ["check", model])
    assert "latin1.py" in err


def test_model_path_that_is_a_folder(capsys, tmp_path):
    (tmp_path / "folder.py").mkdir()
    err = fail_cleanly(capsys, tmp_path, ["check", tmp_path / "folder.py"])
    assert "folder.py" in err


def test_model_file_that_declares_no_model(capsys, tmp_path):
    model = write_model(tmp_path, "empty_model.py", HEADER + "x = 1\n")
    err = fail_cleanly(capsys, tmp_path, ["check", model])
    assert "empty_model.py" in err
    assert "no model" in err


def test_model_file_that_declares_two_models(capsys, tmp_path):
    model = write_model(tmp_path, "two.py", HEADER + 'first = fd.Model("one", states=3)\n'
                        'second = fd.Model("two", states=3)\n')
    err = fail_cleanly(capsys, tmp_path, ["check", model])
    assert "two.py" in err
    assert "first" in err and "second" in err


def test_simplex_parameter_on_a_scalar(capsys, tmp_path):
    model = write_model(tmp_path, "simplex.py", HEADER +
                        'model = fd.Model("bad", states=fd.States(max=3))\n'
                        "o = model.observation(fd.Real())\n"
                        "model.observe(o, fd.Normal(loc=fd.free(fd.simplex), scale=1))\n")
    err = fail_cleanly(capsys, tmp_path, ["check", model])
    assert "simplex.py" in err
    assert "'loc'" in err and "Normal" in err
    assert "simplex" in err


def test_unknown_family(capsys, tmp_path):
    model = write_model(tmp_path, "unknown.py", HEADER + SPACES + 'model.act(a, "gauss")\n')
    err = fail_cleanly(capsys, tmp_path, ["check", model])
    assert "unknown.py" in err
    assert "'gauss'" in err


def test_policy_missing(capsys, tmp_path, synthetic):
    model = write_model(tmp_path, "no_policy.py", HEADER + SPACES +
                        "model.transition(fd.NearestRank(target=s + a))\n")
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, fit_args(model, synthetic["path"], out), out)
    assert "no_policy.py" in err
    assert "policy" in err and "model.act" in err


# ---- options and outputs ----------------------------------------------------------------

def test_max_states_zero(capsys, tmp_path, synthetic):
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, ["fit", SYNTHETIC, synthetic["path"], "--out", out,
                                          "--max-states", "0"], out)
    assert "--max-states" in err


@pytest.mark.parametrize("options, named", [
    (["--jobs", "0"], "--jobs 0"), (["--max-iter", "0"], "--max-iter 0"),
    (["--restarts", "0"], "--restarts 0"), (["--tol", "-1"], "--tol -1.0"),
    (["--tol", "nan"], "--tol nan"), (["--criterion", "cv", "--folds", "1"], "--folds 1"),
])
def test_a_fit_option_out_of_range_is_named_as_typed(capsys, tmp_path, synthetic, options,
                                                      named):
    """The message names the flag and the value given (the API's check named its keyword,
    "max_iter must be ..."), before any work."""
    out = tmp_path / "result.json"
    err = fail_cleanly(capsys, tmp_path, ["fit", SYNTHETIC, synthetic["path"], "--out", out,
                                          *options], out)
    assert f"error: {named}: expected" in err


def test_negative_weights_under_the_raw_transform(capsys, tmp_path, synthetic):
    out = tmp_path / "result.json"
    model = FIXTURES / "raw_negative.py"
    err = fail_cleanly(capsys, tmp_path, fit_args(model, synthetic["path"], out), out)
    assert "data.npz" in err
    assert "negative" in err
    assert "raw" in err
    assert "sequence 0" in err


def test_result_file_into_a_folder_that_does_not_exist(capsys, tmp_path, synthetic):
    out = tmp_path / "no_such_folder" / "result.json"
    err = fail_cleanly(capsys, tmp_path, fit_args(SYNTHETIC, synthetic["path"], out), out)
    assert "result.json" in err
    assert "no_such_folder" in err


def test_result_file_that_is_a_folder(capsys, tmp_path, synthetic):
    out = tmp_path / "taken"
    out.mkdir()
    err = fail_cleanly(capsys, tmp_path, fit_args(SYNTHETIC, synthetic["path"], out))
    assert "taken" in err
    assert out.is_dir() and not any(out.iterdir())


def test_simulate_into_a_folder_that_does_not_exist(capsys, tmp_path):
    out = tmp_path / "no_such_folder" / "data.npz"
    err = fail_cleanly(capsys, tmp_path, ["simulate", SYNTHETIC, "--params", TRUTH, "--n", "2",
                                          "--T", "3", "-o", out], out)
    assert "data.npz" in err
    assert "no_such_folder" in err


def test_simulate_with_parameters_that_do_not_fit_the_model_names_the_file(capsys, tmp_path):
    """A --params file without the model's free parameters: the message names the file."""
    out = tmp_path / "data.npz"
    model = ROOT / "models" / "gaussian_hmm.py"
    err = fail_cleanly(capsys, tmp_path, ["simulate", model, "--params", TRUTH, "--n", "2",
                                          "--T", "3", "-o", out], out)
    assert "'loc'" in err
    assert "paper_synthetic.truth.json" in err


@pytest.mark.parametrize("n, T, named", [("0", "3", "--n 0"), ("2", "-1", "--T -1")])
def test_simulate_counts_out_of_range_are_named_as_typed(capsys, tmp_path, n, T, named):
    out = tmp_path / "data.npz"
    err = fail_cleanly(capsys, tmp_path, ["simulate", SYNTHETIC, "--params", TRUTH, "--n", n,
                                          "--T", T, "-o", out], out)
    assert f"error: {named}: expected an integer of at least 1" in err


def test_simulate_with_parameters_file_missing(capsys, tmp_path):
    out = tmp_path / "data.npz"
    err = fail_cleanly(capsys, tmp_path, ["simulate", SYNTHETIC, "--params",
                                          tmp_path / "truth.json", "--n", "2", "--T", "3",
                                          "-o", out], out)
    assert "truth.json" in err


@pytest.mark.parametrize("command, name, suffix", [
    ("fit", "result", ".json"), ("fit", "result.npz", ".json"),
    ("simulate", "logs.csv", ".npz"), ("simulate", "logs.parquet", ".npz"),
    ("decode", "decoded.json", ".npz"), ("evaluate", "evaluation.txt", ".json"),
])
def test_an_output_named_for_another_format_is_refused(capsys, tmp_path, synthetic, command,
                                                      name, suffix):
    """A data file named logs.csv would be read back as a table, a result named result.npz
    as a data file: the name must end with the format's suffix, checked before any work."""
    out = tmp_path / name
    result = tmp_path / "fit.json"
    if command == "evaluate":
        assert main([str(a) for a in fit_args(SYNTHETIC, synthetic["path"], result)]) == 0
        capsys.readouterr()
    argv = {"fit": fit_args(SYNTHETIC, synthetic["path"], out),
            "simulate": ["simulate", SYNTHETIC, "--params", TRUTH, "--n", "2", "--T", "3",
                         "-o", out],
            "decode": ["decode", SYNTHETIC, synthetic["path"], "--params", TRUTH,
                       "--out", out],
            "evaluate": ["evaluate", result, "--data", synthetic["path"], "--model",
                         SYNTHETIC, "--json", out]}[command]
    err = fail_cleanly(capsys, tmp_path, argv, out)
    assert f"{out}: it is written in the {suffix} format" in err
    assert str(out.with_suffix(suffix)) in err
    # the suffix in capitals is the same format
    capital = tmp_path / f"ok{suffix.upper()}"
    argv[argv.index(out)] = capital
    if command == "evaluate":
        argv += ["--boot", "5", "--model-boot", "0"]
    assert main([str(a) for a in argv]) == 0 and capital.exists()
    capsys.readouterr()


@pytest.mark.parametrize("declaration, fault", [
    ("", "declares no action"),  # an HMM: nothing to judge
    ("a = model.action(fd.Real())\nmodel.act(a, fd.Normal(loc=fd.free(), scale=1))\n",
     "declares no reward expression (only the data's recorded rewards, if any)"),
])
def test_evaluate_from_logs_names_the_model_file_that_cannot_be_judged(
        capsys, tmp_path, declaration, fault):
    """The refusal names the model file and the declaration missing, not the API function
    the command calls; a real result of that model is given, so nothing else is at fault."""
    import fabdsl as fd

    model = write_model(tmp_path, "unjudgeable.py", HEADER
                        + 'model = fd.Model("m", states=fd.States(max=2))\n'
                        + "o = model.observation(fd.Real())\n"
                        + "model.observe(o, fd.Normal(loc=fd.free(), scale=1))\n"
                        + declaration)
    rng = np.random.default_rng(0)
    arrays = {"observations": rng.normal(size=(N, T))}
    if declaration:
        arrays["actions"] = rng.normal(size=(N, T))
    data = save(tmp_path, "logs.npz", **arrays)
    result = tmp_path / "result.json"
    fd.fit(model, data, restarts=1, max_iter=5).save(result)
    out = tmp_path / "evaluation.json"
    err = fail_cleanly(capsys, tmp_path, ["evaluate", result, "--data", data, "--model", model,
                                          "--json", out], out)
    assert "unjudgeable.py" in err and fault in err
    assert "evaluate_offline" not in err


# ---- the real command line --------------------------------------------------------------

def test_subprocess_user_error_prints_no_traceback(tmp_path):
    data = tmp_path / "broken.npz"
    data.write_bytes(b"not a zip archive")
    out = tmp_path / "result.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "FABDSL_CACHE_DIR": ""}
    proc = subprocess.run(
        [sys.executable, "-m", "fabdsl.cli", "fit", SYNTHETIC, str(data), "--out", str(out),
         *FAST],
        capture_output=True, text=True, env=env, cwd=tmp_path, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr.startswith("fabdsl: error:"), proc.stderr
    assert "broken.npz" in proc.stderr
    assert "Traceback" not in proc.stderr
    assert proc.stdout == ""
    assert listing(tmp_path) == ["broken.npz"]


def test_a_warning_from_the_model_file_is_one_line(capsys, tmp_path):
    """docs/cli.md: every warning is one stderr line starting with "fabdsl: warning:",
    including one that is not fabdsl's (here the model file's own, with a line break in
    its message), which names its place and kind; it does not change the exit code."""
    text = Path(SYNTHETIC).read_text(encoding="utf-8")
    path = tmp_path / "model.py"
    path.write_text("import warnings\nwarnings.warn('take care:\\nsecond line', UserWarning)\n"
                    + text, encoding="utf-8")
    assert main(["check", str(path)]) == 0
    err = capsys.readouterr().err
    assert err.splitlines() == [
        f"fabdsl: warning: {path}:2: UserWarning: take care: second line"]
