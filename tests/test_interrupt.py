"""The interrupt policy (fabdsl.interrupt): a Ctrl-C at any point of `fabdsl fit` writes
nothing, prints one line and exits 130; with --jobs no worker outlives the command.

The signals are real: `python -m fabdsl fit` runs in a subprocess and gets SIGINT after a
delay measured from this machine's own start-up time (the interpreter's start, before any
fabdsl code runs, is Python's and is not tested), so that the delays fall in the imports,
the model's compilation and numba's cache loading, and the fit.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MODEL = str(ROOT / "models" / "paper_synthetic.py")
DATA = str(ROOT / "examples" / "paper_synthetic.npz")


def _startup() -> float:
    """Seconds until a child has imported fabdsl's interrupt handler (the slowest of 3)."""
    worst = 0.0
    for _ in range(3):
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", "import fabdsl.interrupt"], cwd=ROOT, check=True)
        worst = max(worst, time.perf_counter() - t0)
    return worst


@pytest.fixture(scope="module")
def startup() -> float:
    return _startup()


def _workers_of(token: str) -> list[int]:
    """Live processes whose command line holds `token` (a forked worker keeps it)."""
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                cmd = (entry / "cmdline").read_bytes()
            except OSError:
                continue
            if token.encode() in cmd:
                found.append(int(entry.name))
    return found


def _interrupt_fit(tmp_path, delay, *extra) -> tuple[int, str, Path]:
    """A fit interrupted `delay` seconds after its start. Forty restarts keep the fit
    running well past the latest signal: with three, an idle machine with warm caches
    finished within 4 s, and a signal during the interpreter's exit (its handlers Python's
    defaults again) killed it with no message (exit code -2)."""
    out = tmp_path / f"result-{delay:.2f}.json"
    out.write_text("the previous result\n")
    proc = subprocess.Popen(
        [sys.executable, "-m", "fabdsl", "fit", MODEL, DATA, "--out", str(out), "--quiet",
         "--restarts", "40", *extra], cwd=ROOT,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(delay)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    return proc.returncode, err, out


def _assert_clean(tmp_path, rc, err, out):
    assert rc == 130, f"exit code {rc}; stderr: {err!r}"
    lines = err.strip().splitlines()
    assert lines == ["fabdsl: interrupted; nothing was written"], err
    assert out.read_text() == "the previous result\n", "--out was overwritten"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")], "temporary files"


@pytest.mark.parametrize("after", [0.02, 0.4, 1.3, 3.0])
def test_interrupt_at_any_point_writes_nothing(tmp_path, startup, after):
    """0.02 s after start-up: in the imports; later: compiling, numba's cache, the fit."""
    rc, err, out = _interrupt_fit(tmp_path, startup + after)
    _assert_clean(tmp_path, rc, err, out)


def test_interrupt_with_jobs_leaves_no_worker(tmp_path, startup):
    rc, err, out = _interrupt_fit(tmp_path, startup + 4.0, "--jobs", "2")
    _assert_clean(tmp_path, rc, err, out)
    time.sleep(0.5)
    assert _workers_of(str(out)) == [], "a --jobs worker outlived the command"


WRITER = """
import os, signal, sys
from fabdsl import interrupt
from fabdsl.io.atomic import write_atomic
interrupt.install()
def write(fh):
    fh.write(b"half")
    os.kill(os.getpid(), signal.SIGINT)  # the handler runs here, mid-write
    fh.write(b" and the rest")
write_atomic(sys.argv[1], write)
print("not reached")
"""


def test_interrupt_during_a_write_removes_the_temporary_file(tmp_path):
    target = tmp_path / "out.json"
    target.write_text("old")
    proc = subprocess.run([sys.executable, "-c", WRITER, str(target)], cwd=ROOT,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 130, proc.stderr
    assert proc.stderr.strip() == "fabdsl: interrupted; nothing was written"
    assert "not reached" not in proc.stdout
    assert target.read_text() == "old"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]


def test_the_library_keeps_python_default_handler():
    """`import fabdsl` in a program installs nothing; only the command line does."""
    # compared with the handler before the import, not with Python's default: a child of
    # a shell's background job starts with SIGINT ignored, and Python then keeps it so
    code = ("import signal; before = signal.getsignal(signal.SIGINT); "
            "import fabdsl, fabdsl.api; "
            "print(signal.getsignal(signal.SIGINT) is before)")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, check=True)
    assert proc.stdout.strip() == "True"


def test_main_restores_the_previous_handler():
    from fabdsl.cli import main

    before = signal.getsignal(signal.SIGINT)
    assert main(["check", MODEL]) == 0
    assert signal.getsignal(signal.SIGINT) is before


def test_the_lazy_package_exports_the_same_objects():
    """`import fabdsl` is light, and `fd.simulate` stays the function even after the
    submodule fabdsl.simulate was imported (the import system would bind the module)."""
    code = ("import sys, fabdsl as fd; light = 'numpy' not in sys.modules; "
            "import fabdsl.simulate, fabdsl.api; "
            "print(light, fd.simulate is fabdsl.api.simulate, fd.Model.__name__, "
            "sorted(fd.__all__) == sorted(dir(fd)) or set(fd.__all__) <= set(dir(fd)))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True,
                          text=True, check=True)
    assert proc.stdout.split() == ["True", "True", "Model", "True"]
