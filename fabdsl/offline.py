"""Judging a policy from logs alone: off-policy evaluation of the deployed agent (spec §5b).

The target is the belief agent of a result (`fabdsl.agent.AgentBatch`):
π_e(a_t | h_t) = Σ_k b_t(k) π_k(a_t), with h_t = (o_1, a_1, ..., a_{t-1}, o_t). Its value over
the logs' horizon is V = E_e[Σ_{t≤T} β^{t-1} r_t]. The logs were produced by a behaviour that
may have acted on the hidden state. The estimators:

* ``model_based``: the agent simulated in the POMDP fitted to the logs (the behaviour model's
  initial, transition, observation and reward); its interval from maximum-likelihood refits
  of that model on resampled sequences (`bootstrap_refits`), or Monte-Carlo only. It is the
  default (`DEFAULT`), chosen from the validation table of docs/offline-evaluation.md, and
  is checked against the doubly robust interval, which does not rest on the model.
* ``pdis``, ``wpdis``: per-decision importance sampling with the propensities the logger
  recorded; ρ_{i,t} = Π_{u≤t} π_e(a_u | h_u) / p_{i,u} is the exact density ratio of the
  prefix, hidden states included.
* ``mm_pdis``, ``mm_wpdis``: model-marginal weights w_{i,t} = p_e(x_{1:t}) / p_b(x_{1:t}), both
  prefix likelihoods marginalised over the hidden states by the forward algorithm with the
  behaviour model (p_e: the target's action probabilities times the forward pass without
  policy terms). Logged rewards are part of x.
* ``dr``, ``mm_dr``: per-decision doubly robust (Jiang & Li 2016) with Q̂ and V̂ from
  Monte-Carlo rollouts of the agent in the fitted POMDP, weighted by ρ or by w.
* ``history_wpdis``: the *confounded* history propensity p̂_b(a_t | h_t); a labelled
  negative control, never valid when the behaviour saw the state.

The estimators are small pure functions of arrays (n, T), vectorised over sequences; the
bootstrap resamples sequences through a (B, n) matrix of multiplicities, so a replicate is a
matrix product, not a loop.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .engine.staged_filter import forward_stages
from .errors import DataError, FabdslError, FabdslWarning
from .io.atomic import write_json

__all__ = ["Estimate", "OfflineEvaluation", "evaluate_offline", "bootstrap_refits",
           "ESTIMATORS", "DEFAULT"]

# name -> (label, needs recorded propensities, valid)
ESTIMATORS = {
    "model_based": ("model-based (agent simulated in the fitted POMDP)", False, True),
    "pdis": ("PDIS, recorded propensities", True, True),
    "wpdis": ("WPDIS, recorded propensities", True, True),
    "dr": ("doubly robust, recorded propensities", True, True),
    "mm_pdis": ("PDIS, model-marginal weights", False, True),
    "mm_wpdis": ("WPDIS, model-marginal weights", False, True),
    "mm_dr": ("doubly robust, model-marginal weights", False, True),
    "history_wpdis": ("NEGATIVE CONTROL: WPDIS with confounded history propensities",
                      False, False),
}
# The default of `fabdsl evaluate --data`, chosen from the validation table
# (docs/offline-evaluation.md): the model-based estimate with its refit interval was the one
# that covered in at least 90 % of the data sets with an informative width. It rests on the
# fitted model, so it is checked against the doubly robust interval, which does not.
DEFAULT = "model_based"
FALLBACK = ("dr", "mm_dr")  # the default when the model-based estimate was not asked for
ESS_FRACTION = 0.05  # warn when the ESS at a step falls below this share of the sequences
REWARD_TOL = 1e-6  # a logged reward matches a state when |r - r(s, a)| <= tol (1 + |r|)


# ---- estimators: pure functions of arrays ---------------------------------------------------

def discounts(T: int, beta: float) -> np.ndarray:
    """β^{t-1} for t = 1..T, as (T,)."""
    return beta ** np.arange(T)


def cumulative_ratios(log_target: np.ndarray, log_logger: np.ndarray,
                      mask: np.ndarray) -> np.ndarray:
    """ρ_{i,t} = Π_{u≤t} exp(log π_e - log p) over the steps inside a sequence: (n, T)."""
    step = np.where(mask, log_target - log_logger, 0.0)
    return np.exp(np.cumsum(step, axis=1))


def pdis_terms(rho: np.ndarray, r: np.ndarray, mask: np.ndarray, beta: float) -> np.ndarray:
    """Each sequence's PDIS term Σ_t β^{t-1} ρ_t r_t: (n,); their mean is the estimate."""
    return np.sum(discounts(r.shape[1], beta) * np.where(mask, rho * r, 0.0), axis=1)


def wpdis_value(rho: np.ndarray, r: np.ndarray, mask: np.ndarray, beta: float,
                counts: np.ndarray | None = None) -> np.ndarray:
    """WPDIS Σ_t β^{t-1} Σ_i c_i ρ_t r_t / Σ_i c_i ρ_t over the sequences running at t.

    `counts` (B, n) are bootstrap multiplicities (None: every sequence once); returns (B,)
    (or a scalar array). A step whose weights are all zero contributes nothing.
    """
    c = np.ones((1, rho.shape[0])) if counts is None else counts
    num = c @ np.where(mask, rho * r, 0.0)
    den = c @ np.where(mask, rho, 0.0)
    ratio = np.divide(num, den, out=np.zeros_like(num), where=den > 0)
    out = ratio @ discounts(r.shape[1], beta)
    return out[0] if counts is None else out


def dr_terms(rho: np.ndarray, r: np.ndarray, q: np.ndarray, v: np.ndarray,
             mask: np.ndarray, beta: float) -> np.ndarray:
    """Per-decision doubly robust terms (n,):
    Σ_t β^{t-1} [ρ_t r_t − ρ_t Q̂_t + ρ_{t−1} V̂_t], ρ_0 = 1."""
    prev = np.concatenate([np.ones((rho.shape[0], 1)), rho[:, :-1]], axis=1)
    inner = rho * r - rho * q + prev * v
    return np.sum(discounts(r.shape[1], beta) * np.where(mask, inner, 0.0), axis=1)


def effective_sample_size(rho: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(Σ_i ρ_{i,t})² / Σ_i ρ_{i,t}² over the sequences running at t: (T,)."""
    w = np.where(mask, rho, 0.0)
    s2 = np.sum(w * w, axis=0)
    return np.divide(np.sum(w, axis=0) ** 2, s2, out=np.zeros(rho.shape[1]), where=s2 > 0)


def bootstrap_counts(n: int, n_boot: int, rng: np.random.Generator) -> np.ndarray:
    """(B, n) multiplicities of n sequences drawn with replacement, B times."""
    draws = rng.integers(0, n, size=(n_boot, n))
    counts = np.zeros((n_boot, n))
    np.add.at(counts, (np.repeat(np.arange(n_boot), n), draws.ravel()), 1.0)
    return counts


def percentile_interval(replicates: np.ndarray, level: float = 0.95) -> tuple[float, float]:
    lo, hi = np.quantile(replicates, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


# ---- results --------------------------------------------------------------------------------

@dataclass
class Estimate:
    """One estimator's value of the target policy.

    Attributes
    ----------
    name, label : str
        The estimator's key in `ESTIMATORS` and its description.
    value : float
    interval : (float, float)
        95 % interval; `interval_method` says how it was formed.
    ess : (T,) array or None
        Effective sample size of the weights at each step (None for the model-based one).
    warnings : list of str
    valid : bool
        False for the negative control.
    """

    name: str
    label: str
    value: float
    interval: tuple[float, float]
    interval_method: str
    ess: np.ndarray | None = field(default=None, repr=False)
    warnings: list = field(default_factory=list)
    valid: bool = True

    @property
    def ess_min(self) -> float | None:
        return None if self.ess is None else float(np.min(self.ess))

    def to_dict(self) -> dict:
        def num(x):
            return float(x) if x is not None and math.isfinite(x) else None
        return {"label": self.label, "estimate": num(self.value),
                "interval_95": [num(self.interval[0]), num(self.interval[1])],
                "interval_method": self.interval_method, "ess_min": num(self.ess_min),
                "ess": None if self.ess is None else [float(e) for e in self.ess],
                "warnings": list(self.warnings), "valid": self.valid}


@dataclass
class OfflineEvaluation:
    """Every estimator's value of the agent on one set of logs (`evaluate_offline`)."""

    estimates: dict
    default: str
    n_sequences: int
    horizon: int
    discount: float
    seed: int
    rewards: str
    propensities: bool
    agent: str
    behaviour: str
    settings: dict

    def __getitem__(self, name: str) -> Estimate:
        return self.estimates[name]

    @property
    def value(self) -> float:
        """The default estimator's value."""
        return self.estimates[self.default].value

    def to_dict(self) -> dict:
        return {"agent": self.agent, "behaviour_model": self.behaviour,
                "default_estimator": self.default, "n_sequences": self.n_sequences,
                "horizon": self.horizon, "discount": self.discount, "seed": self.seed,
                "rewards": self.rewards, "propensities_recorded": self.propensities,
                "settings": self.settings,
                "estimates": {k: e.to_dict() for k, e in self.estimates.items()}}

    def summary(self) -> str:
        lines = [f"offline evaluation of {self.agent}",
                 f"  logs: {self.n_sequences} sequences, horizon {self.horizon}, discount "
                 f"{self.discount:g}, rewards {self.rewards}, propensities "
                 f"{'recorded' if self.propensities else 'not recorded'}; behaviour model "
                 f"{self.behaviour}; seed {self.seed}"]
        for name, e in self.estimates.items():
            mark = "*" if name == self.default else " "
            ess = "" if e.ess is None else f"  min ESS {e.ess_min:.1f}"
            lines.append(f" {mark}{name:<14} {e.value:9.4f}  [{e.interval[0]:.4f}, "
                         f"{e.interval[1]:.4f}]{ess}  {e.label}")
            lines += [f"     warning: {w}" for w in e.warnings]
        boot = self.settings["model_boot"]
        model = (f"the model-based one from {boot} refits of the behaviour model" if boot
                 else "the model-based one Monte-Carlo only")
        lines.append(f"  (* the default estimator; 95 % intervals: "
                     f"{self.settings['n_boot']} bootstrap replicates over sequences, {model})")
        return "\n".join(lines)

    def save(self, path: str | Path) -> None:
        write_json(path, self.to_dict(), what="evaluation file")


# ---- the pieces of the logs under the models ------------------------------------------------

@dataclass
class LogTerms:
    """Per-step log-densities of the logs under the behaviour model and the target."""

    env: np.ndarray  # (n, T, K) observation (and further streams) under each fitted state
    policy: np.ndarray  # (n, T, K) the behaviour model's state policies
    reward: np.ndarray  # (n, T, K) log indicator of the logged reward (zeros: none logged)
    reward_expected: np.ndarray | None  # (n, T, K) r(v_k, a_t, o_t) or None
    log_target: np.ndarray  # (n, T) log π_e(a_t | h_t)
    log_p0: np.ndarray
    A: np.ndarray
    index: np.ndarray | None
    unmatched_rewards: int


def log_terms(result, behaviour, dataset):
    """(the target's `ActionForecast`, `LogTerms`) of validated logs: the target's action
    log-probabilities from its agent's filter, the rest from the behaviour model."""
    from .engine.fabps import Engine, FitOptions
    from .inference import Decoder

    target_forecast = Decoder(result).predict_action(dataset)
    decoder = Decoder(behaviour)
    model = decoder.model
    bound = model.bind(dataset)
    try:
        engine = Engine(bound, FitOptions(criterion="ml", kernel="numpy"))
    except ValueError as exc:
        raise FabdslError(f"{model.where}: {exc}") from None
    logs = [np.asarray(x, dtype=float)
            for x in engine.emission_logs(decoder.states, decoder.params).parts[0]]
    ip = [i for i, f in enumerate(model.families) if f is model.policy][0]
    env = sum(x for i, x in enumerate(logs) if i != ip)
    A, index = bound.transition.indexed(decoder.params["transition"], decoder.state_values)
    log_p0 = np.asarray(bound.initial.log_probs(decoder.params["initial"]), dtype=float)
    mask = dataset.mask
    expected = None
    if model.reward_kind == "expression":
        expected = _reward_table(model, decoder.state_values, dataset)
    reward = np.zeros_like(env)
    unmatched = 0
    if dataset.rewards is not None and expected is not None and model.reward_uses_state:
        r = dataset.rewards[..., None]
        known = np.isfinite(expected)
        match = np.abs(r - expected) <= REWARD_TOL * (1 + np.abs(r))
        with np.errstate(divide="ignore"):
            reward = np.where(known, np.log(match.astype(float)), 0.0)
        # a logged reward no fitted state explains (a state the fit dropped) would make
        # both prefix likelihoods zero: that step's reward then tells nothing, in both
        none = ~np.any(match & known, axis=2) & mask
        reward[none] = 0.0
        unmatched = int(none.sum())
    with np.errstate(divide="ignore"):  # -inf past a length, masked out
        log_target = np.where(mask, target_forecast.log_density(dataset.actions), 0.0)
    return target_forecast, LogTerms(env, logs[ip], reward, expected, log_target, log_p0,
                                     np.asarray(A, float), index, unmatched)


@dataclass
class MarginalWeights:
    """Model-marginal weights w_{i,t} = p_e(x_{1:t}) / p_b(x_{1:t}) and what came with them."""

    weights: np.ndarray  # (n, T); 0 where the prefix is impossible under the behaviour model
    log_pe: np.ndarray  # (n, T) log p_e(x_{1:t}), Π π_e included
    log_pb: np.ndarray  # (n, T) log p_b(x_{1:t})
    state_filter: np.ndarray  # (n, T, K) p(s_t | x_{1:t-1}, o_t) under the target
    impossible: np.ndarray  # (n, T) bool


def marginal_weights(terms: LogTerms, lengths: np.ndarray) -> MarginalWeights:
    """Both prefix likelihoods by the forward algorithm (spec §5b).

    p_b folds in, at each step, the observation, the behaviour model's state policy and the
    logged reward; p_e the observation and the reward only (under the target an action is
    chosen from the history, so it says nothing about the state), times Π_u π_e(a_u | h_u).
    """
    mask = np.arange(terms.env.shape[1])[None, :] < lengths[:, None]
    norm_b, _ = forward_stages([terms.env, terms.policy, terms.reward], terms.log_p0,
                               terms.A, terms.index, lengths)
    norm_e, before_reward = forward_stages([terms.env, terms.reward], terms.log_p0, terms.A,
                                           terms.index, lengths, keep=1)
    log_pb = np.cumsum(norm_b.sum(axis=0), axis=1)
    log_pe = np.cumsum(norm_e.sum(axis=0) + terms.log_target, axis=1)
    with np.errstate(invalid="ignore"):
        w = np.exp(log_pe - log_pb)
    impossible = ~np.isfinite(w) & mask
    return MarginalWeights(np.where(np.isfinite(w), w, 0.0), log_pe, log_pb, before_reward,
                           impossible)


def _reward_table(model, values, dataset) -> np.ndarray:
    """r(v_k, a_t, o_t) for every step and fitted state: (n, T, K), NaN where unknown."""
    n, T = dataset.mask.shape
    args = [np.broadcast_to(values, (n, T, len(values)))]
    args += [dataset.actions[..., j:j + 1] for j in range(dataset.actions.shape[-1])]
    args += [dataset.observations[..., j:j + 1] for j in range(dataset.observations.shape[-1])]
    with np.errstate(invalid="ignore"):
        out = np.asarray(model.reward_fn(*args), dtype=float)
    return np.broadcast_to(out, (n, T, len(values))).copy()


# ---- rollouts in the fitted POMDP (model-based value, and Q̂, V̂ of doubly robust) ---------

def _environment(behaviour, n: int, rng):
    """`n` copies of the fitted POMDP of `behaviour` (its own parameters, a FitResult)."""
    from .agent import Environment

    return Environment(behaviour, None, n, rng)


def model_based_returns(result, behaviour, lengths: np.ndarray, n_episodes: int,
                        rng: np.random.Generator) -> np.ndarray:
    """Discounted returns of `n_episodes` agents of `result` in the POMDP of `behaviour`,
    each over a horizon drawn from the logged `lengths`: (n_episodes,)."""
    from .agent import AgentBatch

    env = _environment(behaviour, n_episodes, rng)
    agents = AgentBatch(result, None, n_episodes, rng)
    horizon = rng.choice(lengths, size=n_episodes)
    obs = env.reset()
    g = np.zeros(n_episodes)
    for t in range(int(horizon.max())):
        obs, r = env.step(agents.act(obs))
        g += np.where(t < horizon, env.discount**t * r, 0.0)
    return g


def rollout_q_v(result, behaviour, dataset, state_filter: np.ndarray, agent_belief: np.ndarray,
                n_rollouts: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Q̂(h_t, a_t) and V̂(h_t) = E_{a~π_e} Q̂(h_t, a) at every logged step, (n, T) each.

    From each step, `n_rollouts` rollouts in the behaviour model's POMDP: the state drawn
    from `state_filter` (the fitted model's posterior given the logged prefix, under the
    target), the agent starting from its own belief `agent_belief`, over the sequence's
    remaining steps. Q̂ starts with the logged action, V̂ with one the agent draws; both use
    the same draws of the environment after that (common random numbers).
    """
    from .agent import AgentBatch, _categorical

    mask = dataset.mask
    ii, tt = np.nonzero(mask)
    m = len(ii)
    rep = np.repeat(np.arange(m), n_rollouts)
    remaining = (dataset.lengths[ii] - tt)[rep]  # steps from t to the end, t included
    N = len(rep)
    out = []
    env_seed = rng.integers(2**63)
    for first in ("logged", "agent"):
        env = _environment(behaviour, N, np.random.default_rng(env_seed))
        agents = AgentBatch(result, None, N, rng)
        # start the environment mid-episode, at the logged step: what its own reset()
        # would set, from the logged prefix instead
        env.state = _categorical(env.rng.random(N), state_filter[ii, tt][rep])
        env.observation = dataset.observations[ii, tt][rep]
        if first == "logged":  # the agent has seen the prefix and took the logged action
            a = dataset.actions[ii, tt][rep]
            agents.resume(agent_belief[ii, tt][rep], env.observation, a)
            a = a[:, 0] if a.shape[1] == 1 else a
        else:  # the agent has seen the prefix and chooses its own action
            agents.resume(agent_belief[ii, tt][rep], env.observation)
            a = agents.choose()
        obs, r = env.step(a)
        g = r.copy()
        for u in range(1, int(remaining.max())):
            active = u < remaining
            if not active.any():
                break
            obs, r = env.step(agents.act(obs))
            g += np.where(active, env.discount**u * r, 0.0)
        q = np.zeros(mask.shape)
        q[ii, tt] = g.reshape(m, n_rollouts).mean(axis=1)
        out.append(q)
    return out[0], out[1]


def bootstrap_refits(behaviour, data, n_refits: int, seed: int = 0,
                     max_iter: int = 100) -> list:
    """Refits of the behaviour model on sequences resampled with replacement.

    Each replicate draws n sequences from the logs and refits `behaviour`'s model by
    maximum likelihood at its K (``criterion="ml"``, one start, no moves, `max_iter`
    iterations at most): the model-based estimate's bootstrap interval. The number of
    states is held at the fitted K, so the uncertainty of selecting K is not included.

    Parameters
    ----------
    behaviour
        The fitted behaviour model (a `FitResult`).
    data
        The logs, as for `evaluate_offline`.
    n_refits
        Replicates (each one fit: the cost of this interval).
    seed
        Seed of the resampling and of every refit.

    Returns
    -------
    list of FitResult
    """
    from .api import fit, load_data

    if not isinstance(n_refits, (int, np.integer)) or isinstance(n_refits, bool) \
            or n_refits < 1:
        raise FabdslError(f"bootstrap_refits: n_refits must be an integer of at least 1, "
                          f"got {n_refits!r}")
    dataset = load_data(data, behaviour.model)
    rng = np.random.default_rng(np.random.SeedSequence([int(seed), 15]))
    out = []
    for b in range(int(n_refits)):  # a loop over replicates: each is a whole fit
        idx = rng.integers(0, dataset.n_sequences, size=dataset.n_sequences)
        part = dataset.sequences(idx, f"bootstrap replicate {b}")
        out.append(fit(behaviour.model, part, criterion="ml", max_states=behaviour.n_states,
                       restarts=1, moves=False, seed=int(rng.integers(2**31)),
                       max_iter=max_iter, tol=1e-6))
    return out


# ---- the entry point ------------------------------------------------------------------------

def evaluate_offline(result, data, *, behaviour=None, estimators=None, n_boot: int = 1000,
                     n_episodes: int = 4000, n_rollouts: int = 16, seed: int = 0,
                     ess_fraction: float = ESS_FRACTION, model_boot=50) -> OfflineEvaluation:
    """Estimate, from logged trajectories, the discounted value of `result`'s deployed agent.

    Parameters
    ----------
    result
        The target: a `FitResult` (its belief-weighted policy, `fabdsl.agent.AgentBatch`).
    data
        The logs: a data file path, a dict of arrays or a `Dataset` with ``observations``,
        ``actions``, and, if recorded, ``rewards`` and ``propensities`` (docs/file-formats.md).
    behaviour
        The model of the logs (a `FitResult`): its initial, transition, observation and
        reward terms are the fitted POMDP of the model-based estimate and of Q̂, and its state
        policies are the behaviour in the model-marginal weights. Use a fit that describes
        the behaviour (a FIC or ML fit of the logs); None uses `result` itself, which is
        right only when `result` was fitted without reward weights.
    estimators
        Names from `ESTIMATORS` (None: every estimator the logs allow).
    n_boot
        Bootstrap replicates over sequences for the intervals.
    n_episodes
        Simulated episodes of the model-based estimate.
    n_rollouts
        Rollouts per logged step for Q̂ and V̂ of the doubly robust estimators.
    seed
        Seed of every draw (bootstrap, simulation, rollouts).
    ess_fraction
        Warn when the effective sample size at a step falls below this share of the
        sequences running there.
    model_boot
        The model-based estimate's interval: an integer B (default 50) refits the behaviour
        model on B bootstrap resamples of the sequences (`bootstrap_refits`, B fits: the
        cost) and simulates the agent in each; a list of such refits, made once and shared
        by several targets; or 0 for its Monte-Carlo interval only, which ignores the
        fitted model's estimation error.

    Returns
    -------
    OfflineEvaluation
        Per estimator: value, 95 % interval, ESS per step, warnings; `default` names the
        estimator `fabdsl evaluate --data` marks (`DEFAULT`, the model-based estimate, or
        the doubly robust one when it was not asked for).
    """
    from .agent import check_compatible
    from .api import load_data
    from .result import FitResult

    if not isinstance(result, FitResult):
        raise FabdslError(f"evaluate_offline: result must be a FitResult (fd.fit or "
                          f"fd.load_result), got {type(result).__name__}")
    behaviour = result if behaviour is None else behaviour
    if not isinstance(behaviour, FitResult):
        raise FabdslError(f"evaluate_offline: behaviour must be a FitResult, got "
                          f"{type(behaviour).__name__}")
    for name, v in (("n_boot", n_boot), ("n_episodes", n_episodes), ("n_rollouts", n_rollouts)):
        if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
            raise FabdslError(f"evaluate_offline: {name} must be an integer of at least 1, "
                              f"got {v!r}")
    if not (isinstance(seed, (int, np.integer)) and seed >= 0):
        raise FabdslError(f"evaluate_offline: seed must be an integer of at least 0, "
                          f"got {seed!r}")
    if result.model.policy is None:
        raise FabdslError(f"evaluate_offline: model {result.model.name!r} declares no action")
    check_compatible(result.model, behaviour.model)
    if behaviour.model.reward_kind != "expression":
        raise FabdslError(
            f"evaluate_offline: the behaviour model {behaviour.model.name!r} has no reward "
            f"expression ({behaviour.model.reward_kind} rewards); the model-based and doubly "
            f"robust estimates simulate rewards: declare model.reward(expression)")
    dataset = load_data(data, result.model)
    if not isinstance(data, type(dataset)):  # the behaviour model validates the logs too
        load_data(data, behaviour.model)
    has_props = dataset.propensities is not None
    wanted = list(ESTIMATORS) if estimators is None else list(estimators)
    unknown = [e for e in wanted if e not in ESTIMATORS]
    if unknown:
        raise FabdslError(f"evaluate_offline: unknown estimator(s) {unknown}; choose from "
                          f"{', '.join(ESTIMATORS)}")
    needs = [e for e in wanted if ESTIMATORS[e][1]]
    if needs and not has_props:
        if estimators is not None:
            raise DataError(f"{dataset.source}: estimator(s) {', '.join(needs)} need the "
                            f"logger's propensities, but key 'propensities' is missing")
        wanted = [e for e in wanted if not ESTIMATORS[e][1]]

    seeds = np.random.SeedSequence(int(seed)).spawn(3)
    boot_rng, sim_rng, roll_rng = (np.random.default_rng(s) for s in seeds)
    target, terms = log_terms(result, behaviour, dataset)
    mask = dataset.mask
    n, T = mask.shape
    beta = float(result.model.discount)
    lengths = np.asarray(dataset.lengths)
    mm = marginal_weights(terms, lengths)
    w, state_filter = mm.weights, mm.state_filter

    if dataset.rewards is not None:
        r, reward_source = dataset.rewards, "logged"
    else:  # E_e[r(s_t, a_t) | x_{1:t}] from the filter without policy terms (spec §5b)
        r = np.where(mask, np.nansum(state_filter * terms.reward_expected, axis=2), 0.0)
        reward_source = "model-expected (not logged)"

    counts = bootstrap_counts(n, n_boot, boot_rng)
    boot_note = f"percentile bootstrap over sequences, {n_boot} replicates"
    estimates: dict[str, Estimate] = {}

    def weights_warnings(rho, kind):
        ess = effective_sample_size(rho, mask)
        running = mask.sum(axis=0)
        low = ess < ess_fraction * running
        notes = []
        if low.any():
            t = int(np.argmax(low))
            notes.append(f"the effective sample size of the {kind} falls below "
                         f"{ess_fraction:.0%} of the sequences running (threshold "
                         f"{ess_fraction:g} x n) from step {t + 1} (ESS {ess[t]:.1f} of "
                         f"{int(running[t])}); the importance-sampling estimates are unreliable")
        return ess, notes

    def add_is(name, rho, kind, extra_notes=()):
        ess, notes = weights_warnings(rho, kind)
        notes = list(extra_notes) + notes
        if name.endswith("wpdis"):
            value = float(wpdis_value(rho, r, mask, beta))
            reps = wpdis_value(rho, r, mask, beta, counts)
        else:
            terms_i = pdis_terms(rho, r, mask, beta)
            value = float(terms_i.mean())
            reps = counts @ terms_i / n
        estimates[name] = Estimate(name, ESTIMATORS[name][0], value, percentile_interval(reps),
                                   boot_note, ess, notes, ESTIMATORS[name][2])

    mm_notes = []
    if terms.unmatched_rewards:
        mm_notes.append(f"{terms.unmatched_rewards} logged rewards match no fitted state; "
                        f"their reward term was left out of both prefix likelihoods")
    if mm.impossible.any():
        mm_notes.append(f"{int(mm.impossible.sum())} steps are impossible under the behaviour "
                        f"model; their weights were set to 0")
    rho = None
    if has_props:
        rho = cumulative_ratios(terms.log_target, np.log(np.where(mask, dataset.propensities,
                                                                     1.0)), mask)
    for name in ("pdis", "wpdis"):
        if name in wanted:
            add_is(name, rho, "recorded-propensity weights")
    for name in ("mm_pdis", "mm_wpdis"):
        if name in wanted:
            add_is(name, w, "model-marginal weights", mm_notes)
    if "history_wpdis" in wanted:
        # p̂_b(a_t | h_t): the behaviour model's predictive of the action given the
        # observations and earlier actions (no rewards): confounded when it saw the state
        norm_h, _ = forward_stages([terms.env, terms.policy], terms.log_p0, terms.A,
                                   terms.index, lengths)
        rho_h = cumulative_ratios(terms.log_target, norm_h[1], mask)
        add_is("history_wpdis", rho_h, "history-propensity weights",
               ["confounded when the behaviour acted on the hidden state: biased (spec §5b); "
                "shown as a negative control only"])

    if "model_based" in wanted:
        g = model_based_returns(result, behaviour, lengths, n_episodes, sim_rng)
        se = float(g.std(ddof=1) / math.sqrt(len(g))) if len(g) > 1 else math.nan
        refits = model_boot
        if isinstance(model_boot, (int, np.integer)) and not isinstance(model_boot, bool) \
                and model_boot > 0:
            refits = bootstrap_refits(behaviour, dataset, int(model_boot), seed)
        if isinstance(refits, (list, tuple)) and refits:
            # each replicate: the agent in a refit POMDP; their spread is the estimation
            # error of the model plus the simulation's noise of one replicate
            reps = np.array([model_based_returns(result, refit, lengths, n_episodes,
                                                 sim_rng).mean() for refit in refits])
            sd = float(reps.std(ddof=1)) if len(reps) > 1 else math.nan
            interval = (float(g.mean() - 1.96 * sd), float(g.mean() + 1.96 * sd))
            method = (f"normal bootstrap: estimate ± 1.96 sd of {len(reps)} replicates, each "
                      f"a maximum-likelihood refit of the behaviour model at K = "
                      f"{behaviour.n_states} on resampled sequences ({n_episodes} episodes "
                      f"each); K's selection is held fixed")
            notes = []
        elif isinstance(model_boot, (int, np.integer)) and not isinstance(model_boot, bool) \
                and model_boot == 0:
            interval = (float(g.mean() - 1.96 * se), float(g.mean() + 1.96 * se))
            method = (f"Monte-Carlo only: mean ± 1.96 standard errors over {n_episodes} "
                      f"simulated episodes; it ignores the fitted model's estimation error "
                      f"(model_boot=B refits per bootstrap replicate)")
            notes = ["the interval covers only the simulation's noise, not the error of the "
                     "fitted model (model_boot=B, --model-boot B, adds it)"]
        else:
            raise FabdslError(f"evaluate_offline: model_boot must be an integer of at least "
                              f"0 or a non-empty list of refits, got {model_boot!r}")
        estimates["model_based"] = Estimate(
            "model_based", ESTIMATORS["model_based"][0], float(g.mean()), interval, method,
            None, notes)
    dr_wanted = [e for e in ("dr", "mm_dr") if e in wanted]
    if dr_wanted:
        q, v = rollout_q_v(result, behaviour, dataset, state_filter, target.belief,
                           n_rollouts, roll_rng)
        for name in dr_wanted:
            weights = rho if name == "dr" else w
            kind = "recorded-propensity weights" if name == "dr" else "model-marginal weights"
            ess, notes = weights_warnings(weights, kind)
            terms_i = dr_terms(weights, r, q, v, mask, beta)
            estimates[name] = Estimate(
                name, ESTIMATORS[name][0], float(terms_i.mean()),
                percentile_interval(counts @ terms_i / n),
                boot_note + f" (Q̂ and V̂ from {n_rollouts} rollouts per step, held fixed)",
                ess, (mm_notes if name == "mm_dr" else []) + notes)

    order = [e for e in ESTIMATORS if e in estimates]
    estimates = {e: estimates[e] for e in order}
    default = next((e for e in (DEFAULT, *FALLBACK) if e in estimates), order[0])
    if "model_based" in estimates and "dr" in estimates:
        mb, (lo, hi) = estimates["model_based"].value, estimates["dr"].interval
        if not lo <= mb <= hi:
            # DR with the logger's propensities is unbiased whatever the model: a model-based
            # value outside its interval points at a wrong fitted POMDP
            estimates["model_based"].warnings.append(
                f"the model-based estimate {mb:.4f} lies outside the doubly robust interval "
                f"[{lo:.4f}, {hi:.4f}], which does not rest on the fitted model: the "
                f"fitted POMDP may be wrong")
    for e in estimates.values():
        for note in e.warnings:
            if "effective sample size" in note:
                warnings.warn(f"{e.name}: {note}", FabdslWarning, stacklevel=2)
    return OfflineEvaluation(
        estimates, default, n, T, beta, int(seed), reward_source, has_props,
        f"fitted model {result.model.name!r} (K = {result.n_states}, {result.criterion})",
        f"{behaviour.model.name!r} (K = {behaviour.n_states}, {behaviour.criterion})"
        + (" (the result itself)" if behaviour is result else ""),
        {"n_boot": n_boot, "n_episodes": n_episodes, "n_rollouts": n_rollouts,
         "ess_fraction": ess_fraction,
         "model_boot": model_boot if isinstance(model_boot, (int, np.integer))
         else len(model_boot)})
