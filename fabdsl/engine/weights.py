"""Reward-to-go and the weights of the policy terms (spec §2)."""

from __future__ import annotations

from functools import cache

import numpy as np

from ..errors import DataError
from . import fb_driver


def reward_to_go(rewards: np.ndarray, mask: np.ndarray, discount: float) -> np.ndarray:
    """Q[i, t] = sum_{j >= t} discount**(j - t) * rewards[i, j] within each sequence.

    The recursion Q_t = r_t + discount Q_{t+1} backwards in time, compiled where numba is
    installed, else scipy's first-order filter (the same operations in the same order,
    so the same bits). Padding (zero reward) comes last in time, so it adds nothing."""
    if fb_driver.available():  # one pass, the mask applied in it
        q = np.empty(rewards.shape)
        _compiled()(np.ascontiguousarray(rewards, dtype=np.float64),
                    np.ascontiguousarray(mask, dtype=np.bool_), float(discount), q)
        return q
    # imported here: scipy.signal takes 0.5 to 0.8 s to import, which a fit without reward
    # weights (an HMM), or with numba, should not pay before its first iteration
    from scipy.signal import lfilter

    r = np.where(mask, rewards, 0.0)
    q = lfilter([1.0], [1.0, -discount], r[:, ::-1], axis=1)[:, ::-1]
    return q * mask


def _backward_recursion(rewards, mask, discount, out):
    n, T = rewards.shape
    for i in range(n):
        acc = 0.0
        for t in range(T - 1, -1, -1):
            if mask[i, t]:
                acc = rewards[i, t] + discount * acc
                out[i, t] = acc
            else:  # padding: a zero reward added as the filter adds it, and no value
                acc = 0.0 + discount * acc
                out[i, t] = 0.0


@cache
def _compiled():
    import numba

    return numba.njit(cache=True, nogil=True)(_backward_recursion)


def transform(Q: np.ndarray, mask: np.ndarray, transform: str, normalise: str, tau: float,
              source: str = "data") -> np.ndarray:
    """Non-negative step weights from reward-to-go: ``shift``, ``exp`` or ``raw``, then
    ``mean`` normalisation (mean weight 1 over all steps) or ``none``."""
    summary = weight_summary(Q, mask, transform, tau, source)
    return apply_weights(Q, mask, transform, normalise, tau, combine_summaries([summary], tau))


def weight_summary(Q: np.ndarray, mask: np.ndarray, transform: str, tau: float,
                   source: str = "data", first_sequence: int = 0) -> dict:
    """What the transform needs from one part of the data: combined over the parts of a
    sharded data set by `combine_summaries`, it gives the constants of `apply_weights`.

    `first_sequence` is the index of this part's first sequence, for messages."""
    if transform not in ("shift", "exp", "raw"):
        raise ValueError(f"unknown weight transform {transform!r}")
    valid = Q[mask]
    n = valid.size
    out = {"n": n, "sum": float(valid.sum()), "min": float(valid.min()) if n else np.inf,
           "max": float(valid.max()) if n else -np.inf}
    if transform == "exp":  # sum of exp((Q - max) / tau), combined like a logsumexp
        out["sum_exp"] = float(np.exp((valid - out["max"]) / tau).sum()) if n else 0.0
    if transform == "raw":
        bad = (Q < 0) & mask
        if bad.any():
            i, t = np.argwhere(bad)[0]
            raise DataError(
                f"{source}: the reward-to-go is negative ({Q[i, t]:.4g}) at sequence "
                f"{first_sequence + i}, step {t}, but weights must be >= 0 under "
                f"Weights(transform='raw'); use 'shift' or 'exp'"
            )
    return out


def combine_summaries(parts: list[dict], tau: float) -> dict:
    """The global constants of the transform from the summaries of every part."""
    n = sum(p["n"] for p in parts)
    lo = min(p["min"] for p in parts)
    hi = max(p["max"] for p in parts)
    total = sum(p["sum"] for p in parts)
    out = {"n": n, "min": lo, "max": hi, "sum": total}
    if "sum_exp" in parts[0]:
        out["sum_exp"] = sum(p["sum_exp"] * np.exp((p["max"] - hi) / tau)
                             for p in parts if p["n"])
    return out


def apply_weights(Q: np.ndarray, mask: np.ndarray, transform: str, normalise: str,
                  tau: float, constants: dict) -> np.ndarray:
    """Weights of one part of the data, from the global `constants`."""
    n = constants["n"]
    if transform == "shift":
        constant = not constants["max"] > constants["min"]  # no preference: weights 1
        w = np.ones_like(Q) if constant else Q - constants["min"]
        total = n if constant else constants["sum"] - n * constants["min"]
    elif transform == "exp":
        w = np.exp((Q - constants["max"]) / tau)
        total = constants["sum_exp"]
    else:
        w = Q.copy()
        total = constants["sum"]
    w = np.where(mask, w, 0.0)
    if normalise == "mean":
        mean = total / n if n else 0.0
        w = w / mean if mean > 0 else np.where(mask, 1.0, 0.0)
    return w
