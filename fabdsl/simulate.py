"""Simulate trajectories from a compiled model with given parameters (spec §5: the expert
sees the state, a_t ~ pi_{s_t})."""

from __future__ import annotations

from types import SimpleNamespace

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
    inputs = _input_draws(compiled, n, T, rng)
    for t in range(T):
        hidden[:, t] = s
        for i, fam in enumerate(fams):
            context = {"observation": draws["observations"][:, t],
                       "inputs": {**{k: v[:, t] for k, v in inputs.items()},
                                  **_lags(compiled, draws, t)}}
            draws[fam.variable.key][:, t] = fam.sample(
                rng, values[s], _rows(params["emissions"][i], s), context)
        if t + 1 < T:
            act = draws["actions"][:, t] if "actions" in draws else np.zeros((n, 1))
            probs = trans.step_probs(params["transition"], values, s, act,
                                     {k: v[:, t + 1] for k, v in inputs.items()})
            s = _categorical(rng, probs)
    out = {fam.variable.key: _squeeze(draws[fam.variable.key], fam.variable) for fam in fams}
    for var in getattr(compiled.declaration, "inputs", []):
        out[var.key] = _squeeze(inputs[var.key], var)
    out["states"] = states[hidden]
    # the simulated data as a data set holds them, for a policy's inputs and lags
    columns = SimpleNamespace(observations=draws["observations"], inputs=inputs,
                              streams={k: v for k, v in draws.items()
                                       if k not in ("observations", "actions")})
    draws = {"observation": draws["observations"], "action": draws.get("actions")}
    if draws["action"] is None:
        del draws["action"]
    if record_rewards and compiled.reward_kind == "expression":
        out["rewards"] = _rewards(compiled, values[hidden], draws)
    if record_propensities and compiled.policy is not None:
        out["propensities"] = _propensities(compiled, values, hidden, params, draws,
                                            columns)
    return out


def _propensities(compiled, values, hidden, params, draws, columns) -> np.ndarray:
    """π_{s_t}(a_t) of each drawn action at its true state, (n, T): the logger's own
    probability (discrete) or density (continuous), as off-policy evaluation reads it.
    A policy of inputs or lags reads them as a fit does, as trailing data columns."""
    n, T = hidden.shape
    flat = hidden.reshape(-1)
    x = compiled.policy.bind(draws["action"], np.ones((n, T), dtype=bool), False,
                             columns).x if getattr(compiled.policy, "covariates", None) \
        else draws["action"]
    actions = x.reshape(n * T, -1)  # every simulated step is observed: rows in step order
    out = np.empty(n * T)
    pol = params["emissions"][1]
    for k in np.unique(flat):  # a loop over states, each vectorised over its steps
        rows = flat == k
        log_d = compiled.policy.log_density(actions[rows], values[[k]],
                                            {p: np.asarray(v)[[k]] for p, v in pol.items()})
        out[rows] = np.exp(np.asarray(log_d)[:, 0])
    return out.reshape(n, T)


def _input_draws(compiled, n: int, T: int, rng) -> dict[str, np.ndarray]:
    """Each declared input, (n, T, width), drawn independently at every step from its
    declared `draw` family (inputs are exogenous: they depend on no state)."""
    from .errors import ModelError

    out = {}
    for var in getattr(compiled.declaration, "inputs", []):
        fam = var.family
        if fam is None:
            raise ModelError(
                f"{compiled.where}: simulating needs a distribution for the input {var.key!r}: "
                f"declare it as model.input({var.key!r}, {var.space.describe()}, "
                f"draw=fd.Normal(loc=0, scale=1)) (or any family with numeric parameters)"
            )
        size = n * T * (var.space.width if fam.elementwise else 1)
        kwargs = {}
        for name, value in fam.bindings.items():
            value = np.asarray(value, dtype=float)
            kwargs[name] = np.broadcast_to(value, (size,) + value.shape).copy()
        draw = np.asarray(fam.sample(rng, **kwargs), dtype=float)
        out[var.key] = draw.reshape(n, T, var.space.width)
    return out


def _lags(compiled, draws, t: int) -> dict[str, np.ndarray]:
    """Each declared lag at step t: its stream's draw at t - 1 (the start at t = 0)."""
    out = {}
    for var in getattr(compiled.declaration, "lags", []):
        column = draws[var.source.key]
        out[var.key] = column[:, t - 1] if t > 0 else np.full(column.shape[0:1] + (1,),
                                                                var.start)
    return out


def _rows(params: dict, s: np.ndarray) -> dict:
    return {k: np.asarray(v)[s] for k, v in params.items()}


def _categorical(rng, probs: np.ndarray) -> np.ndarray:
    u = rng.random(probs.shape[0])
    return np.minimum((u[:, None] > np.cumsum(probs, axis=1)).sum(axis=1), probs.shape[1] - 1)


def _squeeze(arr, variable):
    arr = arr[..., 0] if variable.space.dim is None else arr
    return arr.astype(np.int64) if variable.space.discrete else arr


def _rewards(compiled, state_values, draws):
    args = [state_values]
    if "action" in draws:
        args += [draws["action"][..., j] for j in range(draws["action"].shape[-1])]
    args += [draws["observation"][..., j] for j in range(draws["observation"].shape[-1])]
    return np.broadcast_to(compiled.reward_fn(*args), state_values.shape).astype(float)
