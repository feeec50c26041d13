"""Time and peak memory of one fabdsl engine iteration against the data size.

Gaussian HMM declaration (as `models/gaussian_hmm.py`) with K = 8, criterion ml, the
compiled forward-backward kernel; data are sequences of 1000 steps (n * T from 10^3 to
10^7) simulated by `vs_hmmlearn.simulate`. Each size runs in a fresh process, so the peak
resident memory (ru_maxrss) is that size's own: one E-step for warm-up, then the median of
the timed iterations (E-step, M-step and exact criterion).

``--engine fused`` times the engine with the fused kernel (the generated E-step), which
`fd.fit` runs on such data from 2^18 steps; ``--engine auto`` the engine `fd.fit` picks at
each size. The numba compile of a generated kernel is not timed.

    python benchmarks/scaling.py [--max-exponent 7] [--repeats 3] [--engine compiled]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))


ENGINES = {"compiled": False, "fused": True, "auto": None}  # engine_row's `fused`


def child(steps: int, repeats: int, fused: bool | None) -> dict:
    import vs_hmmlearn as vb

    T = min(steps, 1000)
    n = steps // T
    x = vb.simulate(n, T, seed=steps)
    lengths = np.full(n, T)
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    t0 = time.perf_counter()
    row = vb.engine_row(x, lengths, vb.preset(), repeats, budget=120.0, fused=fused)
    total = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return {"steps": steps, "n": n, "T": T, "iteration_s": row["iter"], "estep_s": row["estep"],
            "runs": row["runs"], "fused": row["fused"], "total_s": total,
            "rss_before_mib": before,
            "peak_rss_mib": peak, "data_mib": x.nbytes / 2**20}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--max-exponent", type=int, default=7)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--engine", choices=list(ENGINES), default="compiled",
                        help="the engine timed (auto: what fd.fit picks at each size)")
    parser.add_argument("--child", type=int, default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child is not None:
        print(json.dumps(child(args.child, args.repeats, ENGINES[args.engine])))
        return
    print(f"{'n*T':>10} {'n':>6} {'engine':>8} {'iteration s':>12} {'ns/step':>8} "
          f"{'E-step s':>9} {'peak RSS MiB':>13} {'data MiB':>9}")
    for e in range(3, args.max_exponent + 1):
        r = run_size(10**e, args.repeats, args.engine)
        print(f"{r['steps']:>10} {r['n']:>6} {'fused' if r['fused'] else 'compiled':>8} "
              f"{r['iteration_s']:12.4f} {1e9 * r['iteration_s'] / r['steps']:8.0f} "
              f"{r['estep_s']:9.4f} {r['peak_rss_mib']:13.0f} {r['data_mib']:9.1f}",
              flush=True)


def run_size(steps: int, repeats: int, engine: str) -> dict:
    """`child` for one size in a fresh process (its peak memory is that size's own)."""
    out = subprocess.run([sys.executable, __file__, "--child", str(steps), "--repeats",
                          str(repeats), "--engine", engine],
                         capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


if __name__ == "__main__":
    main()
