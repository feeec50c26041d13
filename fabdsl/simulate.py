"""Simulate trajectories from a compiled model with given parameters (spec §5: the expert
sees the state, a_t ~ pi_{s_t})."""

from __future__ import annotations

import numpy as np

from .guards import check_simulate_memory


def simulate(compiled, states: np.ndarray, params: dict, n: int, T: int,
             rng: np.random.Generator, record_rewards: bool = False,
             record_propensities: bool = False) -> dict[str, np.ndarray]:
    """Arrays of the data contract: observations, actions (if any), states, rewards (opt.),
    propensities (opt.: the logger's probability or density π_{s_t}(a_t) of each action).

    `states` are indices into the model's state values; `states` in the output are indices
    into those same declared values (0-based).
    """
    check_simulate_memory(compiled, n, T)
    values = compiled.values[states]
    K = len(states)
    trans = compiled.transition_piece()
    fams = compiled.families
    p0 = params["initial"]["probs"]
    s = _categorical(rng, np.broadcast_to(p0, (n, K)))
    hidden = np.zeros((n, T), dtype=np.int64)
    # by data key: "observations", "actions" and each further stream's name
    draws = {f.variable.key: np.zeros((n, T, f.variable.space.width)) for f in fams}
    for t in range(T):
        hidden[:, t] = s
        for i, fam in enumerate(fams):
            context = {"observation": draws["observations"][:, t]}
            draws[fam.variable.key][:, t] = fam.sample(
                rng, values[s], _rows(params["emissions"][i], s), context)
        if t + 1 < T:
            act = draws["actions"][:, t] if "actions" in draws else np.zeros((n, 1))
            s = _categorical(rng, trans.step_probs(params["transition"], values, s, act))
    out = {fam.variable.key: _squeeze(draws[fam.variable.key], fam) for fam in fams}
    out["states"] = states[hidden]
    draws = {"observation": draws["observations"], "action": draws.get("actions")}
    if draws["action"] is None:
        del draws["action"]
    if record_rewards and compiled.reward_kind == "expression":
        out["rewards"] = _rewards(compiled, values[hidden], draws)
    if record_propensities and compiled.policy is not None:
        out["propensities"] = _propensities(compiled, values, hidden, params, draws)
    return out


def _propensities(compiled, values, hidden, params, draws) -> np.ndarray:
    """π_{s_t}(a_t) of each drawn action at its true state, (n, T): the logger's own
    probability (discrete) or density (continuous), as off-policy evaluation reads it."""
    n, T = hidden.shape
    flat = hidden.reshape(-1)
    actions = draws["action"].reshape(n * T, -1)
    out = np.empty(n * T)
    pol = params["emissions"][1]
    for k in np.unique(flat):  # a loop over states, each vectorised over its steps
        rows = flat == k
        log_d = compiled.policy.log_density(actions[rows], values[[k]],
                                            {p: np.asarray(v)[[k]] for p, v in pol.items()})
        out[rows] = np.exp(np.asarray(log_d)[:, 0])
    return out.reshape(n, T)


def _rows(params: dict, s: np.ndarray) -> dict:
    return {k: np.asarray(v)[s] for k, v in params.items()}


def _categorical(rng, probs: np.ndarray) -> np.ndarray:
    u = rng.random(probs.shape[0])
    return np.minimum((u[:, None] > np.cumsum(probs, axis=1)).sum(axis=1), probs.shape[1] - 1)


def _squeeze(arr, fam):
    arr = arr[..., 0] if fam.variable.space.dim is None else arr
    return arr.astype(np.int64) if fam.variable.space.discrete else arr


def _rewards(compiled, state_values, draws):
    args = [state_values]
    if "action" in draws:
        args += [draws["action"][..., j] for j in range(draws["action"].shape[-1])]
    args += [draws["observation"][..., j] for j in range(draws["observation"].shape[-1])]
    return np.broadcast_to(compiled.reward_fn(*args), state_values.shape).astype(float)
