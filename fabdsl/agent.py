"""A deployed agent and its evaluation in the true environment (spec §5).

The agent keeps a belief over the fitted model's hidden states,

    b_0(k) ∝ p0(k) p_o(o_0 | k),
    b_t(k) ∝ p_o(o_t | k) Σ_k' b_{t-1}(k') p(k | k', a_{t-1}),

and acts with the belief-weighted policy a_t ~ Σ_k b_t(k) π_k(a): it draws a state from
its belief, then an action from that state's policy. The belief is a filter, not a
smoother, and the agent's own actions carry no information about the state (they are
chosen from the belief, not from the state), so the policy does not enter the update.

`AgentBatch` runs many agents in lockstep on arrays (a loop over time steps only);
`Agent` is a batch of one with scalar inputs and outputs. `Environment` simulates the true
POMDP: a hidden state that evolves with the agents' actions, observations drawn at that
state, and the model's reward. `evaluate` runs agents in an environment and reports the
mean discounted reward Σ_{t≥1} β^{t-1} r(s_t, a_t, o_t) with its standard error and a 95 %
interval over agents; `evaluate_oracle` does the same for the true state-conditional
policy, which sees the state.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .api import load_model
from .compiler.linear import CompiledLinearGaussian
from .compiler.model import CompiledModel
from .compiler.symbolic import broadcast
from .errors import FabdslError, FabdslWarning
from .io.atomic import write_json
from .io.params import params_from_json
from .result import FitResult, read_result

__all__ = ["Agent", "AgentBatch", "Environment", "Evaluation", "evaluate", "evaluate_oracle"]


# ---- where an agent's model and parameters come from --------------------------------------

def resolve_parameters(source, params=None, what: str = "agent"
                       ) -> tuple[CompiledModel, np.ndarray, dict, str]:
    """(compiled model, state indices, internal parameters, label) for an agent or an
    environment.

    `source` is a `FitResult` (then `params` must be None), or a model (file path,
    `fd.Model`, compiled model) with `params` a dict or the path of a truth or result file.
    """
    if isinstance(source, FitResult):
        if params is not None:
            raise FabdslError(f"{what}: a FitResult carries its parameters; give no params")
        return source.model, np.asarray(source.states), source.params, \
            f"fitted model {source.model.name!r} (K = {source.n_states})"
    if isinstance(source, (str, Path)) and Path(source).suffix == ".json":
        raise FabdslError(
            f"{what}: {source} is a parameters file; give the model it belongs to first, "
            f"then the file: ({what} model, {str(source)!r})"
        )
    compiled = load_model(source)
    if params is None:
        raise FabdslError(
            f"{what}: model {compiled.name!r} needs parameters: a dict, or the path of a truth "
            f"or result file"
        )
    if isinstance(params, (str, Path)):
        kind = "result file" if what == "agent" else "parameters file"
        label = f"{kind} {params}"
        obj = read_result(params, what=kind)
    elif isinstance(params, dict):
        label, obj = "parameters", params
    else:
        raise FabdslError(f"{what}: params must be a dict or a file path, got "
                          f"{type(params).__name__}")
    check_fitted_with(compiled, obj, label, what)
    states, internal = params_from_json(compiled, obj, label)
    return compiled, states, internal, f"model {compiled.name!r} with {label} (K = {len(states)})"


def check_fitted_with(compiled: CompiledModel, obj: dict, label: str, what: str) -> None:
    """A result file names the model it was fitted with: another model is an error (its
    parameters would not fit), another version of the same model a warning."""
    fitted = obj.get("model")
    if not isinstance(fitted, dict) or "name" not in fitted:
        return  # a truth file: nothing to check
    if fitted["name"] != compiled.name:
        raise FabdslError(
            f"{label} was fitted with model {fitted['name']!r}, but the {what}'s model is "
            f"{compiled.name!r}; give the model file it was fitted with"
            + (" (--model MODEL)" if what == "agent" else "")
        )
    if fitted.get("source_hash") not in (None, compiled.source_hash):
        warnings.warn(f"{label} was fitted with another version of model {compiled.name!r} "
                      f"(its source hash differs)", FabdslWarning, stacklevel=3)


def _rows(params: dict, s: np.ndarray) -> dict:
    """Each row's parameters of its state s (n,): {name: array (n, ...)}."""
    return {k: np.asarray(v)[s] for k, v in params.items()}


def _categorical(u: np.ndarray, probs: np.ndarray) -> np.ndarray:
    """Inverse-cdf draws: one index per row of `probs` (n, K) from uniforms u (n,)."""
    return np.minimum((u[:, None] > np.cumsum(probs, axis=1)).sum(axis=1), probs.shape[1] - 1)


def _as_rows(x, n: int, width: int, what: str) -> np.ndarray:
    """(n, width) float from (n,), (n, width) or, for n = 1, a scalar or (width,)."""
    arr = np.asarray(x, dtype=float)
    if arr.ndim == 1 and width == 1 and arr.shape[0] == n:
        arr = arr[:, None]
    elif n == 1 and arr.size == width and arr.ndim <= 1:
        arr = arr.reshape(1, width)
    if arr.shape != (n, width):
        raise FabdslError(f"{what} need shape ({n}, {width}) (or ({n},) for a scalar space), "
                          f"got {np.shape(x)}")
    return arr


def _output(draws: np.ndarray, space) -> np.ndarray:
    """Draws (n, width) in the data's layout: (n,) for a scalar space, ints if discrete."""
    out = draws[:, 0] if space.dim is None else draws
    return out.astype(np.int64) if space.discrete else out


# ---- agents ----------------------------------------------------------------------------------

class AgentBatch:
    """`n_agents` belief-driven agents of one fitted model, stepped together.

    Parameters
    ----------
    source
        A `FitResult`, or a model (file path, `fd.Model`, compiled model) given with
        `params`.
    params
        With a model: a dict, or the path of a truth or result file (docs/file-formats.md).
    n_agents
        Number of agents; each keeps its own belief and its own last action.
    seed
        Seed (or `numpy.random.Generator`) of every draw the agents make.

    Attributes
    ----------
    belief : (n_agents, K) array
        The current beliefs; the initial distribution p0 before the first observation.
    """

    def __init__(self, source, params=None, n_agents: int = 1, seed=0):
        if not isinstance(n_agents, (int, np.integer)) or n_agents < 1:
            raise FabdslError(f"n_agents must be an integer of at least 1, got {n_agents!r}")
        model, states, internal, label = resolve_parameters(source, params, "agent")
        if model.policy is None:
            raise FabdslError(f"agent: model {model.name!r} declares no action, so it cannot act")
        obs = model.observation
        if getattr(model, "streams", None):
            raise FabdslError(
                f"agent: model {model.name!r} declares {len(model.streams) + 1} observation "
                f"streams; agents read one observation stream in this version"
            )
        if isinstance(obs, CompiledLinearGaussian):
            raise FabdslError(
                f"agent: model {model.name!r} has a LinearGaussian observation family, which "
                f"needs the data's feature columns; an agent sees only its observations"
            )
        if isinstance(model.policy, CompiledLinearGaussian) and model.policy.uses_columns:
            raise FabdslError(
                f"agent: the LinearGaussian policy of model {model.name!r} uses the data's "
                f"feature columns; an agent sees only its observations"
            )
        self.model = model
        self.states = np.asarray(states)
        self.values = model.values[self.states]
        self.K = len(self.states)
        self.params = internal
        self.label = label
        self.n_agents = int(n_agents)
        self.rng = np.random.default_rng(seed)
        self._obs_width = obs.variable.space.width
        self._act_space = model.policy.variable.space
        self._transition = model.transition_piece()
        self._p0 = np.asarray(internal["initial"]["probs"], dtype=float)
        self.reset()

    @property
    def belief(self) -> np.ndarray:
        if self._belief is None:
            return np.broadcast_to(self._p0, (self.n_agents, self.K)).copy()
        return self._belief.copy()

    def reset(self) -> None:
        """Start new episodes: the next observation is each agent's first (the random
        generator is not reset, so episodes differ)."""
        self._belief = None
        self._last_action = None
        self._last_observation = None

    def resume(self, belief: np.ndarray, last_observation: np.ndarray,
               last_action: np.ndarray | None = None) -> None:
        """Continue episodes mid-way, as if each agent had seen a prefix: its filtered
        belief (n, K) after its last observation (n, width), and the action it then took
        (n, width) if it has acted since (the next update moves the state with it).

        Off-policy evaluation starts rollouts at logged steps this way."""
        self._belief = np.asarray(belief, dtype=float).copy()
        self._last_observation = np.asarray(last_observation, dtype=float)
        self._last_action = None if last_action is None else \
            np.asarray(last_action, dtype=float).reshape(self.n_agents, -1)

    # ---- the model's pieces, vectorised over agents -------------------------------------
    def observation_log_density(self, observations: np.ndarray) -> np.ndarray:
        """log p_o(o | k) as (n, K) for observations (n, width); 0 where an observation is
        missing (NaN), which leaves the belief to the prediction."""
        x = np.asarray(observations, dtype=float)
        out = np.zeros((len(x), self.K))
        seen = ~np.isnan(x).any(axis=1)
        if seen.any():
            obs, p = self.model.observation, self.params["emissions"][0]
            out[seen] = obs.log_density(x[seen], self.values, p)
        return out

    def transition_matrices(self, actions: np.ndarray) -> np.ndarray:
        """p(k | k', a) as (n, K', K) for each row's previous action (n, width)."""
        return self._transition.step_matrices(self.params["transition"], self.values, actions)

    def _update(self, belief, previous_actions, observations) -> np.ndarray:
        if belief is None:
            prior = np.broadcast_to(self._p0, (len(observations), self.K))
        else:
            prior = np.einsum("nj,njk->nk", belief, self.transition_matrices(previous_actions))
        with np.errstate(divide="ignore"):
            log_post = np.log(prior) + self.observation_log_density(observations)
        top = log_post.max(axis=1, keepdims=True)
        possible = np.isfinite(top[:, 0])
        post = np.exp(log_post - np.where(np.isfinite(top), top, 0.0))
        # An observation impossible under every predicted state (a fixed density with
        # bounded support, say) says nothing usable: keep the prediction for that agent.
        post = np.where(possible[:, None], post, prior)
        total = post.sum(axis=1, keepdims=True)
        return np.where(total > 0, post / np.where(total > 0, total, 1.0), 1.0 / self.K)

    # ---- stepping --------------------------------------------------------------------------
    def observe(self, observations, previous_actions=None) -> np.ndarray:
        """Update the beliefs with this step's observations and return them (n, K).

        The transition uses `previous_actions` if given (actions executed at the previous
        step, e.g. of a logged trajectory), else the actions the agents last chose.
        """
        x = _as_rows(observations, self.n_agents, self._obs_width, "observations")
        if self._belief is None:
            prev = None
        elif previous_actions is not None:
            prev = _as_rows(previous_actions, self.n_agents, self._act_space.width, "actions")
        elif self._last_action is None:
            raise FabdslError("observe after the first step needs previous_actions, or act()")
        else:
            prev = self._last_action
        self._belief = self._update(self._belief, prev, x)
        self._last_action = None
        self._last_observation = x
        return self.belief

    def choose(self) -> np.ndarray:
        """Draw each agent's action from its belief-weighted policy, after `observe`."""
        if self._belief is None:
            raise FabdslError("choose() needs an observation first: call observe() or act()")
        k = _categorical(self.rng.random(self.n_agents), self._belief)
        policy = self.model.policy
        rows = _rows(self.params["emissions"][1], k)
        draws = policy.sample(self.rng, self.values[k], rows,
                              {"observation": self._last_observation})
        self._last_action = np.asarray(draws, dtype=float).reshape(self.n_agents, -1)
        return _output(self._last_action, self._act_space)

    def act(self, observations) -> np.ndarray:
        """Observe (with the agents' own last actions) and act: actions (n,) or (n, width)."""
        self.observe(observations)
        return self.choose()

    def beliefs(self, observations, actions, lengths=None) -> np.ndarray:
        """Filtered beliefs b_t on logged trajectories: (n, T, K), vectorised over sequences.

        `observations` (n, T) or (n, T, width) and `actions` likewise, as in a data file;
        entry t uses the observations up to t and the actions up to t - 1. Steps at or
        after a sequence's length hold the last valid belief. Leaves the agents untouched.
        """
        obs = np.asarray(observations, dtype=float)
        act = np.asarray(actions, dtype=float)
        obs = obs[..., None] if obs.ndim == 2 else obs
        act = act[..., None] if act.ndim == 2 else act
        n, T = obs.shape[:2]
        if obs.shape[2] != self._obs_width or act.shape[:2] != (n, T) \
                or act.shape[2] != self._act_space.width:
            raise FabdslError(f"beliefs: observations {np.shape(observations)} and actions "
                              f"{np.shape(actions)} do not match the model's spaces")
        lengths = np.full(n, T) if lengths is None else np.asarray(lengths)
        out = np.zeros((n, T, self.K))
        b = self._update(None, None, obs[:, 0])
        out[:, 0] = b
        for t in range(1, T):
            new = self._update(b, act[:, t - 1], obs[:, t])
            b = np.where((t < lengths)[:, None], new, b)
            out[:, t] = b
        return out


class Agent:
    """One belief-driven agent: ``reset()``, ``act(observation) -> action``, ``belief``.

    A batch of one (`AgentBatch` with ``n_agents=1``): for the same seed it draws exactly
    what that batch draws.

    Parameters
    ----------
    source, params, seed
        As for `AgentBatch`.
    """

    def __init__(self, source, params=None, seed=0):
        self.batch = AgentBatch(source, params, n_agents=1, seed=seed)
        self.model = self.batch.model
        self.values = self.batch.values

    @property
    def belief(self) -> np.ndarray:
        """(K,) belief over the fitted states (p0 before the first observation)."""
        return self.batch.belief[0]

    def reset(self) -> None:
        self.batch.reset()

    def observe(self, observation, previous_action=None) -> np.ndarray:
        """Update the belief with `observation`; returns it (K,). See `AgentBatch.observe`."""
        prev = None if previous_action is None else np.reshape(previous_action, (1, -1))
        return self.batch.observe(np.reshape(np.asarray(observation, dtype=float), (1, -1)),
                                  prev)[0]

    def act(self, observation):
        """Observe and draw an action: a number for a scalar space, else an array."""
        action = self.batch.act(np.reshape(np.asarray(observation, dtype=float), (1, -1)))[0]
        return action.item() if np.ndim(action) == 0 else action


# ---- the true environment -------------------------------------------------------------------

class Environment:
    """The true POMDP, simulated for `n_envs` independent copies.

    The hidden state starts from p0 and moves with the model's transition given each
    copy's action; observations are drawn from the observation family at the state; the
    reward is the model's reward expression at (state value, action, observation).

    Parameters
    ----------
    model, params
        The environment's model (file path, `fd.Model`, compiled model) and its true
        parameters (a dict, or the path of a truth or result file).
    n_envs
        Number of copies stepped together.
    seed
        Seed (or `numpy.random.Generator`) of every draw.
    """

    def __init__(self, model, params, n_envs: int = 1, seed=0):
        if not isinstance(n_envs, (int, np.integer)) or n_envs < 1:
            raise FabdslError(f"n_envs must be an integer of at least 1, got {n_envs!r}")
        compiled, states, internal, label = resolve_parameters(model, params, "environment")
        if compiled.policy is None:
            raise FabdslError(f"environment: model {compiled.name!r} declares no action space, "
                              f"so agents cannot act in it")
        if compiled.reward_kind != "expression":
            raise FabdslError(
                f"environment: model {compiled.name!r} has no reward expression "
                f"({compiled.reward_kind} rewards), so a simulated step has no reward; declare "
                f"model.reward(expression)"
            )
        if isinstance(compiled.observation, CompiledLinearGaussian):
            raise FabdslError(f"environment: model {compiled.name!r} has a LinearGaussian "
                              f"observation family, which needs feature columns to simulate")
        self.model = compiled
        self.states = np.asarray(states)
        self.values = compiled.values[self.states]
        self.params = internal
        self.label = label
        self.n = int(n_envs)
        self.rng = np.random.default_rng(seed)
        self.discount = compiled.discount
        self._transition = compiled.transition_piece()
        self._act_space = compiled.policy.variable.space
        self.state = None
        self.observation = None

    def reset(self) -> np.ndarray:
        """Draw the first states and observations; returns the observations."""
        p0 = np.broadcast_to(self.params["initial"]["probs"], (self.n, len(self.states)))
        self.state = _categorical(self.rng.random(self.n), p0)
        return self._observe()

    def _observe(self) -> np.ndarray:
        obs = self.model.observation
        width = obs.variable.space.width
        rows = _rows(self.params["emissions"][0], self.state)
        draws = obs.sample(self.rng, self.values[self.state], rows,
                           {"observation": np.zeros((self.n, width))})
        self.observation = np.asarray(draws, dtype=float).reshape(self.n, width)
        return _output(self.observation, obs.variable.space)

    def reward(self, actions) -> np.ndarray:
        """r(s_t, a_t, o_t) of the current step, (n,)."""
        a = _as_rows(actions, self.n, self._act_space.width, "actions")
        args = [self.values[self.state]]
        args += [a[:, j] for j in range(a.shape[1])]
        args += [self.observation[:, j] for j in range(self.observation.shape[1])]
        return np.array(broadcast(self.model.reward_fn(*args), (self.n,)), dtype=float)

    def step(self, actions) -> tuple[np.ndarray, np.ndarray]:
        """Apply the actions: (next observations, rewards of the step just taken)."""
        if self.state is None:
            raise FabdslError("environment: call reset() before step()")
        a = _as_rows(actions, self.n, self._act_space.width, "actions")
        if self._act_space.discrete and np.any((a < 0) | (a >= self._act_space.n)
                                               | (a != np.round(a))):
            raise FabdslError(f"environment: actions must be categories 0 to "
                              f"{self._act_space.n - 1}")
        r = self.reward(a)
        probs = self._transition.step_probs(self.params["transition"], self.values,
                                            self.state, a)
        self.state = _categorical(self.rng.random(self.n), probs)
        return self._observe(), r

    def oracle_actions(self, rng: np.random.Generator) -> np.ndarray:
        """Actions of the true state-conditional policy a ~ π_{s_t} (it sees the state)."""
        rows = _rows(self.params["emissions"][1], self.state)
        draws = self.model.policy.sample(rng, self.values[self.state], rows,
                                         {"observation": self.observation})
        return _output(np.asarray(draws, dtype=float).reshape(self.n, -1), self._act_space)


def check_compatible(agent_model: CompiledModel, env_model: CompiledModel) -> None:
    """The agent must see what the environment emits and emit what it accepts."""
    pairs = [("observation", agent_model.observation, env_model.observation),
             ("action", agent_model.policy, env_model.policy)]
    for role, mine, theirs in pairs:
        a = mine.variable.space if mine is not None else None
        e = theirs.variable.space if theirs is not None else None
        if a != e:
            raise FabdslError(
                f"the agent's model {agent_model.name!r} does not match the environment "
                f"{env_model.name!r}: its {role} space is {_space(a)}, the environment's "
                f"{_space(e)}"
            )


def _space(space) -> str:
    return "none" if space is None else space.describe()


# ---- evaluation -----------------------------------------------------------------------------

@dataclass
class Evaluation:
    """Discounted returns of agents in the true environment.

    Attributes
    ----------
    mean, stderr : float
        Mean of the per-agent discounted returns Σ_{t≥1} β^{t-1} r_t and its standard error.
    interval : (float, float)
        95 % interval of the mean (Student t with n_agents - 1 degrees of freedom).
    returns : (n_agents,) array
        Each agent's discounted return.
    """

    mean: float
    stderr: float
    interval: tuple[float, float]
    returns: np.ndarray = field(repr=False)
    n_agents: int
    n_steps: int
    discount: float
    seed: int
    agent: str
    environment: str

    def to_dict(self) -> dict:
        def num(x):
            return float(x) if math.isfinite(x) else None
        return {"agent": self.agent, "environment": self.environment,
                "mean_discounted_reward": num(self.mean), "stderr": num(self.stderr),
                "interval_95": [num(self.interval[0]), num(self.interval[1])],
                "n_agents": self.n_agents, "n_steps": self.n_steps, "discount": self.discount,
                "seed": self.seed, "returns": [float(r) for r in self.returns]}

    def summary(self) -> str:
        lo, hi = self.interval
        return (f"mean discounted reward {self.mean:.4f}   95% interval [{lo:.4f}, {hi:.4f}]   "
                f"(standard error {self.stderr:.4f}; {self.n_agents} agents x {self.n_steps} "
                f"steps, discount {self.discount:g}, seed {self.seed})")

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict(), what="evaluation file")


def _summarise(returns, n_steps, discount, seed, agent, environment) -> Evaluation:
    n = len(returns)
    mean = float(np.mean(returns))
    if n > 1:
        se = float(np.std(returns, ddof=1) / np.sqrt(n))
        from scipy import stats as sps  # 0.3 s to import: only for the interval

        half = float(sps.t.ppf(0.975, n - 1)) * se
    else:  # one agent: no spread to estimate
        se = half = math.nan
    return Evaluation(mean, se, (mean - half, mean + half), np.asarray(returns), n, n_steps,
                      discount, int(seed), agent, environment)


def _check_counts(n_agents, n_steps):
    for name, v in (("n_agents", n_agents), ("n_steps", n_steps)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise FabdslError(f"{name} must be an integer of at least 1, got {v!r}")


def _seeds(seed):
    """(environment seed, agents' seed): independent streams from one seed."""
    env_seed, agent_seed = np.random.SeedSequence(int(seed)).spawn(2)
    return env_seed, agent_seed


def evaluate(result, env_model, env_params, n_agents: int = 100, n_steps: int = 100,
             seed: int = 0, model=None) -> Evaluation:
    """Run belief-driven agents of `result` in the true environment (spec §5).

    Parameters
    ----------
    result
        A `FitResult`, or the path (or dict) of a result file; then the agents use
        `model`, or the environment's model if `model` is None.
    env_model, env_params
        The true environment: its model and its true parameters (dict or file path).
    n_agents, n_steps
        Agents run in lockstep, and steps per agent.
    seed
        The environment draws from ``SeedSequence(seed).spawn(2)[0]``, the agents from
        ``[1]``: an `Environment` and an `AgentBatch` seeded so reproduce this run.

    Returns
    -------
    Evaluation
        Mean discounted reward Σ_{t≥1} β^{t-1} r(s_t, a_t, o_t), β the environment's
        discount, with its standard error, 95 % interval and per-agent returns.
    """
    _check_counts(n_agents, n_steps)
    env_seed, agent_seed = _seeds(seed)
    env = Environment(env_model, env_params, n_agents, env_seed)
    if isinstance(result, FitResult):
        agents = AgentBatch(result, None, n_agents, agent_seed)
        label = agents.label
    else:
        where = model if model is not None else env.model
        label_path = f"result file {result}" if isinstance(result, (str, Path)) else "result"
        agents = AgentBatch(where, result, n_agents, agent_seed)
        label = f"{label_path} (model {agents.model.name!r}, K = {agents.K})"
    check_compatible(agents.model, env.model)
    obs = env.reset()
    returns = np.zeros(n_agents)
    for t in range(n_steps):  # lockstep: one vectorised step of every agent per t
        obs, r = env.step(agents.act(obs))
        returns += env.discount**t * r
    return _summarise(returns, n_steps, env.discount, seed, label, env.label)


def evaluate_oracle(env_model, env_params, n_agents: int = 100, n_steps: int = 100,
                    seed: int = 0) -> Evaluation:
    """Evaluate the true state-conditional policy a_t ~ π_{s_t} (it sees the state).

    The environment's parameters must give the policy. Seeds as in `evaluate`, so the
    environment's first states and observations are those an `evaluate` with the same
    seed starts from.
    """
    _check_counts(n_agents, n_steps)
    env_seed, agent_seed = _seeds(seed)
    env = Environment(env_model, env_params, n_agents, env_seed)
    rng = np.random.default_rng(agent_seed)
    env.reset()
    returns = np.zeros(n_agents)
    for t in range(n_steps):
        _, r = env.step(env.oracle_actions(rng))
        returns += env.discount**t * r
    return _summarise(returns, n_steps, env.discount, seed,
                      "oracle: the true policy of the state", env.label)
