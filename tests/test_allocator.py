"""engine/allocator.py: freed memory is kept for numpy's temporaries (glibc only)."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc only")

# page faults over 100 rounds of (12000, 8) temporaries, with or without the settings
CODE = """
import resource, sys
import numpy as np
from fabdsl.engine.allocator import keep_freed_memory
set_now = keep_freed_memory() if sys.argv[1] == "keep" else None
x = np.ones((12000, 8))
def work():
    return float(((x - 1.5) ** 2 * 0.5 + 2.0).sum())
work()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(100):
    work()
print(set_now, resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def run(mode: str, env=None) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", CODE, mode], capture_output=True, text=True,
                         check=True, env=env)
    set_now, faults = out.stdout.split()
    return set_now, int(faults)


def test_temporaries_reuse_memory_once_it_is_kept():
    set_now, faults = run("keep")
    assert set_now == "True"
    # each (12000, 8) temporary is 188 pages: faulting them afresh every round would be
    # about 19 000 faults; kept memory needs none after the first round
    assert faults < 100


def test_the_users_malloc_settings_are_left_alone():
    env = dict(os.environ, MALLOC_TOP_PAD_="131072")
    set_now, _ = run("keep", env)
    assert set_now == "False"


def test_a_second_call_does_nothing():
    import fabdsl.engine.allocator as allocator

    allocator.keep_freed_memory()  # the first call in this process, or already made
    assert allocator.keep_freed_memory() is False
