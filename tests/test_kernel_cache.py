"""The compiled kernels' disk cache: a second process loads what the first compiled, a
corrupt or foreign entry is compiled again, and the results are the same bits."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("numba")

from fabdsl.engine import fb_modules  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent

# One fused E-step of the Gaussian HMM family and one compiled E-step, in a fresh process;
# prints the results and numba's cache hits and misses of every entry it used.
CHILD = r"""
import json, sys
import numpy as np
import fabdsl as fd
from fabdsl.compiler import fused
from fabdsl.engine import fb_compiled, fb_fused

model = fd.load_model(sys.argv[1])
rng = np.random.default_rng(0)
x = rng.normal(size=(3, 40))
lengths = np.array([40, 25, 7])
bound = model.bind(fd.load_data({"observations": x, "lengths": lengths}, model))
fam = bound.emissions[0].fam
K = 3
values = bound.values[:K]
params = {"loc": np.array([[-1.0], [0.0], [1.0]]), "scale": np.ones((K, 1))}
A = np.full((K, K), 1 / K)
r = fb_fused.fused_forward_backward(bound.data.observations, lengths,
                                   log_p0=np.log(np.full(K, 1 / K)), A=A,
                                   **fused.fused_kernel(fam, values, params, params["loc"]))
q, log_z, counts = fb_compiled.forward_backward_indexed(
    rng.normal(size=(3, 40, K)), np.log(np.full(K, 1 / K)), A, None, lengths)


def stats(fn):
    return {"hits": sum(fn.stats.cache_hits.values()),
            "misses": sum(fn.stats.cache_misses.values())}


entries = [*fb_fused._entries.values(), fb_compiled._compiled_entries()]
used = [stats(e.chunks_serial) for e in entries]
f = fused.fused_functions(fam)
print(json.dumps({"fused": [r.log_z.tolist(), r.stats.tolist(), r.counts.tolist()],
                  "compiled": [q.tolist(), log_z.tolist(), counts.tolist()],
                  "entries": used, "logpdf": stats(f.logpdf),
                  "modules": [e.module.__file__ for e in entries]}))
"""


def run_child(tmp_path: Path) -> dict:
    env = {**os.environ, "FABDSL_CACHE_DIR": str(tmp_path / "fabdsl"),
           "NUMBA_CACHE_DIR": str(tmp_path / "numba"), "PYTHONPATH": str(ROOT)}
    out = subprocess.run([sys.executable, "-c", CHILD, str(ROOT / "models" / "gaussian_hmm.py")],
                         capture_output=True, text=True, env=env, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-3000:]
    return json.loads(out.stdout.strip().splitlines()[-1])


@pytest.fixture(scope="module")
def two_runs(tmp_path_factory):
    """The child run twice on one fresh cache: compiling, then loading."""
    tmp = tmp_path_factory.mktemp("kernel-cache")
    return tmp, run_child(tmp), run_child(tmp)


@pytest.mark.slow  # two fresh processes compile the kernels: about 2 minutes
def test_a_second_process_loads_instead_of_compiling(two_runs):
    _, first, second = two_runs
    assert all(e["misses"] == 1 and e["hits"] == 0 for e in first["entries"])
    assert all(e["hits"] == 1 and e["misses"] == 0 for e in second["entries"])
    assert second["logpdf"] == {"hits": 1, "misses": 0}
    assert second["fused"] == first["fused"] and second["compiled"] == first["compiled"]


@pytest.mark.slow  # the same two fresh processes
def test_the_fused_entries_are_kept_under_the_cache_dir(two_runs):
    tmp, first, _ = two_runs
    fused_module, compiled_module = map(Path, first["modules"])
    assert fused_module.parent == tmp / "fabdsl" / "kernels"
    assert compiled_module.parent == tmp / "numba" / "fabdsl"


@pytest.mark.slow
def test_corrupt_and_foreign_entries_are_compiled_again(two_runs, tmp_path):
    """A generated module with other content is written anew; a corrupt numba cache file
    (which numba raises on) is passed over: compiled again, the same bits."""
    src, first, _ = two_runs
    import shutil

    shutil.copytree(src, tmp_path, dirs_exist_ok=True)
    fused_module = tmp_path / Path(first["modules"][0]).relative_to(src)
    fused_module.write_text("raise RuntimeError('not ours')\n")
    corrupted = list((tmp_path / "numba").rglob("*.nbc"))
    assert corrupted
    for nbc in corrupted:
        nbc.write_bytes(b"garbage")
    third = run_child(tmp_path)
    assert third["fused"] == first["fused"] and third["compiled"] == first["compiled"]
    assert "not ours" not in fused_module.read_text()


def test_a_module_loads_from_its_file_or_in_memory(tmp_path):
    text = "VALUE = 41 + 1\n"
    on_disk = fb_modules.load(text, tmp_path)
    assert on_disk.VALUE == 42 and on_disk._CACHE
    assert Path(on_disk.__file__).read_text() == text
    assert fb_modules.load(text, tmp_path) is on_disk  # once per process
    in_memory = fb_modules.load("VALUE = SEED * 2\n", None, {"SEED": 21})
    assert in_memory.VALUE == 42 and not in_memory._CACHE


def test_an_unwritable_directory_falls_back_to_memory(tmp_path):
    blocked = tmp_path / "file"
    blocked.write_text("not a directory")
    module = fb_modules.load("VALUE = 7\n", blocked / "kernels")
    assert module.VALUE == 7 and not module._CACHE
