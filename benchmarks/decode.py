"""Decoding speed against hmmlearn: Viterbi and smoothing on one sequence of 10^6 steps,
K = 8 (issue 12's target: fabdsl in at most a third of hmmlearn's time).

    python benchmarks/decode.py [--T 1000000] [--repeats 5]

The same Gaussian HMM (`vs_hmmlearn.gaussian_model`, parameters `vs_hmmlearn.preset`) and
the same data on both sides: fabdsl's `fd.Decoder.viterbi` and `fd.Decoder.smooth`
against hmmlearn's ``decode`` (Viterbi) and ``predict_proba``. Each side's time is the
whole call, from the data to the answer: the per-step log-densities, the recursion, and
for fabdsl the data's validation. The two alternate, and the fastest of `repeats` is
compared (medians shown), so that both see the same machine. The MAP paths must be
equal, the posteriors agree to 1e-8 and the log-probabilities to 1e-10 (relative).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import vs_hmmlearn as vb  # noqa: E402


def hmmlearn_model(params: dict):
    from hmmlearn import hmm

    model = hmm.GaussianHMM(n_components=vb.K, covariance_type="diag", init_params="",
                            params="")
    model.startprob_ = params["p0"]
    model.transmat_ = params["A"]
    model.means_ = params["means"][:, None]
    model.covars_ = (params["sds"] ** 2)[:, None]
    return model


def fabdsl_decoder(params: dict):
    import fabdsl as fd

    truth = {"states": [{"value": k + 1, "observation": {"loc": float(m), "scale": float(s)}}
                        for k, (m, s) in enumerate(zip(params["means"], params["sds"],
                                                       strict=True))],
             "transition": {"probs": params["A"].tolist()},
             "initial": {"probs": params["p0"].tolist()}}
    return fd.Decoder(vb.gaussian_model(), truth)


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def run(T: int, repeats: int) -> dict:
    """Times of both sides (fastest and median of `repeats`) and their agreement."""
    x = vb.simulate(1, T, seed=12)
    params = vb.preset()
    theirs, ours = hmmlearn_model(params), fabdsl_decoder(params)
    data = {"observations": x}
    X = x.reshape(-1, 1)
    ours.viterbi(data), ours.smooth(data)  # compiles (or loads) the kernels: not timed
    times = {k: [] for k in ("viterbi_h", "viterbi_f", "smooth_h", "smooth_f")}
    for _ in range(repeats):
        t, (logprob, path_h) = timed(lambda: theirs.decode(X, algorithm="viterbi"))
        times["viterbi_h"].append(t)
        t, (path_f, lp_f) = timed(lambda: ours.viterbi(data))
        times["viterbi_f"].append(t)
        t, post_h = timed(lambda: theirs.predict_proba(X))
        times["smooth_h"].append(t)
        t, post_f = timed(lambda: ours.smooth(data))
        times["smooth_f"].append(t)
    agree = {"path": bool(np.array_equal(path_f[0], path_h)),
             "log_prob": abs(lp_f[0] - logprob) <= 1e-10 * abs(logprob),
             "posterior": float(np.abs(post_f[0] - post_h).max())}
    out = {"agree": agree}
    for what in ("viterbi", "smooth"):
        h, f = times[f"{what}_h"], times[f"{what}_f"]
        out[what] = {"hmmlearn": min(h), "fabdsl": min(f), "ratio": min(f) / min(h),
                     "median_ratio": float(np.median(f) / np.median(h))}
    return out


def rows(result: dict, T: int, repeats: int) -> list[tuple[str, str, bool]]:
    """The table's rows: (target, measured, met)."""
    out = []
    agree = result["agree"]
    names = {"viterbi": "Viterbi (hmmlearn decode)", "smooth": "smoothing (predict_proba)"}
    for what in ("viterbi", "smooth"):
        r = result[what]
        ok = agree["path"] and agree["log_prob"] if what == "viterbi" \
            else agree["posterior"] <= 1e-8
        out.append((f"{names[what]} <= 1/3 of hmmlearn's time, 1 x {T}, K = {vb.K}",
                    f"{r['fabdsl']:.3f} s vs {r['hmmlearn']:.3f} s (fastest of {repeats}): "
                    f"{r['ratio']:.3f} (medians: {r['median_ratio']:.3f})"
                    + ("" if ok else "; results DISAGREE"),
                    r["ratio"] <= 1 / 3 and ok))
    return out


def target_row(result: dict, T: int, repeats: int) -> tuple[str, str, bool]:
    """Both rows as one, for benchmarks/targets.py's table."""
    both = rows(result, T, repeats)
    measured = "; ".join(f"{name}: {m}" for name, (_, m, _) in
                         zip(("Viterbi", "smoothing"), both, strict=True))
    return (f"Viterbi and smoothing <= 1/3 of hmmlearn's decode and predict_proba, "
            f"1 x {T}, K = {vb.K}", measured, all(met for _, _, met in both))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--T", type=int, default=1_000_000)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    print(vb.machine() + f", BLAS threads: {vb.limit_blas(1)}")
    result = run(args.T, args.repeats)
    a = result["agree"]
    print(f"agreement: MAP paths equal {a['path']}, log-probabilities {a['log_prob']}, "
          f"posteriors max |diff| {a['posterior']:.2e}")
    print("\n| target | measured | met |\n|---|---|---|")
    for target, measured, met in rows(result, args.T, args.repeats):
        print(f"| {target} | {measured} | {'yes' if met else 'NO'} |")


if __name__ == "__main__":
    main()
