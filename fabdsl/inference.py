"""Posterior inference with known parameters: filtering, smoothing, Viterbi, scores,
the deployed agent's next action, and simulation.

This is plain hidden-Markov (POMDP) inference with the parameters as given, fitted or
known: no FAB factor, no reward weight. The chain's emission at step t is the joint
density of what the data record there, p(o_t | s_t) π_{s_t}(a_t) (the policy term only
for a model with actions; a missing observation contributes 1), its transitions are the
model's p(s_t | s_{t-1}, a_{t-1}), its start p0. So

* `Decoder.filter` gives p(s_t | o_{0..t}, a_{0..t}),
* `Decoder.smooth` gives p(s_t | the whole sequence),
* `Decoder.viterbi` gives argmax_s p(s, data) and its log joint probability,
* `Decoder.score_samples` gives log p(data) of each sequence, which sums to
  `FitResult.log_likelihood`.

The per-step log-densities come from the engine (`fabdsl.engine.fabps.Engine.
emission_logs`), so whatever emissions a model declares (plain families, mixtures, user
families) are evaluated by their compiled log-density; smoothing runs the engine's
compiled forward-backward kernel when numba is installed (its numpy forward-backward
otherwise), and the filter and Viterbi the recursions of `fabdsl.engine.decoding`.
Every array is (n, T, ...) over sequences padded to the longest: zero (or -1 for state
indices) past a sequence's length.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .engine import decoding as kern
from .errors import FabdslError

__all__ = ["ActionForecast", "Decoder", "Decoding"]


@dataclass
class Chain:
    """A hidden Markov chain on one data set: what every recursion takes."""

    log_e: np.ndarray  # (n, T, K) log-density of each step's data under each state
    log_p0: np.ndarray  # (K,)
    A: np.ndarray  # (M, K, K) transition matrices
    index: np.ndarray | None  # (n, T) matrix of each step (None when M = 1)
    lengths: np.ndarray  # (n,)

    @property
    def mask(self) -> np.ndarray:
        return np.arange(self.log_e.shape[1])[None, :] < self.lengths[:, None]

    def args(self) -> tuple:
        return self.log_e, self.log_p0, self.A, self.index, self.lengths


@dataclass
class Decoding:
    """Everything `fabdsl decode` writes, for one data set.

    Attributes
    ----------
    filtered, smoothed : (n, T, K) float
        p(s_t | data up to t) and p(s_t | the whole sequence); zero past a length.
    map_states : (n, T) int
        The MAP path as 0-based indices into `state_values`; -1 past a length.
    map_log_prob : (n,) float
        log p(MAP path, data) of each sequence.
    log_likelihood : (n,) float
        log p(data) of each sequence.
    state_values : (K,) float
        The value of each state of the decoded model.
    """

    filtered: np.ndarray
    smoothed: np.ndarray
    map_states: np.ndarray
    map_log_prob: np.ndarray
    log_likelihood: np.ndarray
    state_values: np.ndarray

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays by the names of the decoded file's keys."""
        return {"filtered": self.filtered, "smoothed": self.smoothed,
                "map_states": self.map_states, "map_log_prob": self.map_log_prob,
                "log_likelihood": self.log_likelihood, "state_values": self.state_values}


@dataclass
class ActionForecast:
    """The deployed agent's next-action distribution at every step of logged sequences.

    At step t the agent has seen the observations up to t and the actions up to t - 1;
    its belief b_t is the filter of `fabdsl.agent.AgentBatch` (the actions' policy term is
    not in it: the agent chose them itself), and its action is drawn from
    Σ_k b_t(k) π_k(a).

    Attributes
    ----------
    belief : (n, T, K) float
        b_t; zero past a sequence's length.
    probs : (n, T, n_actions) float or None
        Σ_k b_t(k) π_k(a) for each category a of a discrete action space; None for a
        continuous one (use `log_density`).
    """

    belief: np.ndarray
    probs: np.ndarray | None
    _policy: object
    _values: np.ndarray
    _params: dict

    def log_density(self, actions) -> np.ndarray:
        """log Σ_k b_t(k) π_k(a_t) of given actions (n, T) or (n, T, width): (n, T),
        -inf where the belief is zero (past a length)."""
        a = np.asarray(actions, dtype=float)
        a = a[..., None] if a.ndim == 2 else a
        n, T = self.belief.shape[:2]
        if a.shape[:2] != (n, T):
            raise FabdslError(f"actions need shape ({n}, {T}, ...), got {np.shape(actions)}")
        flat = self._policy.log_density(a.reshape(n * T, -1), self._values, self._params)
        with np.errstate(divide="ignore"):
            log_b = np.log(self.belief).reshape(n * T, -1)
        top = np.max(flat + log_b, axis=1, keepdims=True)
        safe = np.where(np.isfinite(top), top, 0.0)
        out = safe[:, 0] + np.log(np.sum(np.exp(flat + log_b - safe), axis=1))
        return out.reshape(n, T)


class Decoder:
    """Posterior inference with a model's parameters, fitted or known (no FAB factors).

    Parameters
    ----------
    source
        A `FitResult`, or a model (file path, `fd.Model`, compiled model) given with
        `params`.
    params
        With a model: a dict, or the path of a result file or of a parameter file (the
        JSON that ``fabdsl simulate --params`` reads, docs/file-formats.md).

    Attributes
    ----------
    model : CompiledModel
    states : (K,) int
        The decoded states, as indices into the model's declared state values.
    state_values : (K,) float
    """

    def __init__(self, source, params=None):
        from .agent import resolve_parameters

        self.model, states, self.params, self.label = resolve_parameters(
            source, params, "decoder")
        self.states = np.asarray(states)
        self.state_values = self.model.values[self.states]
        self._source = source if params is None else None  # a FitResult, for the agent

    @property
    def n_states(self) -> int:
        return len(self.states)

    # ---- the chain -----------------------------------------------------------------------
    def data(self, data):
        """`data` (a path, a list of shard paths, a dict of arrays or a `Dataset`) validated
        against the model, as `fd.load_data` does."""
        from .api import load_data

        return load_data(data, self.model)

    def chain(self, data) -> Chain:
        """The chain's arrays on `data`: log emissions from the engine's log-densities."""
        from .engine.fabps import Engine, FitOptions

        dataset = self.data(data)
        bound = self.model.bind(dataset)
        try:  # the engine evaluates each emission's exact log-density, as for a fit
            engine = Engine(bound, FitOptions(criterion="ml", kernel="numpy"))
        except ValueError as exc:
            raise FabdslError(f"{self.model.where}: {exc}") from None
        logs = engine.emission_logs(self.states, self.params).parts[0]
        log_e = logs[0] if len(logs) == 1 else sum(logs)
        A, index = bound.transition.indexed(self.params["transition"], self.state_values)
        log_p0 = bound.initial.log_probs(self.params["initial"])
        return Chain(np.asarray(log_e, dtype=float), np.asarray(log_p0, dtype=float),
                     np.asarray(A, dtype=float), index, np.asarray(dataset.lengths))

    # ---- inference -----------------------------------------------------------------------
    def filter(self, data) -> np.ndarray:
        """Filtered posteriors p(s_t | o_{0..t}, a_{0..t}).

        Parameters
        ----------
        data
            A data file path, a list of shard paths, a dict of arrays or a `Dataset`.

        Returns
        -------
        (n, T, K) array
            Rows sum to one inside each sequence, zero past its length.
        """
        return _filter(self.chain(data))[0]

    def smooth(self, data) -> np.ndarray:
        """Smoothed posteriors p(s_t | the whole sequence).

        Parameters
        ----------
        data
            As for `filter`.

        Returns
        -------
        (n, T, K) array
            Zero past each sequence's length.
        """
        return _smooth(self.chain(data))[0]

    def viterbi(self, data) -> tuple[np.ndarray, np.ndarray]:
        """The most probable state path of each sequence (max-product, in log space).

        Parameters
        ----------
        data
            As for `filter`.

        Returns
        -------
        path : (n, T) int
            0-based indices into `state_values`, -1 past each sequence's length.
        log_prob : (n,) float
            log p(path, data) of each sequence.

        Notes
        -----
        On long data (`fabdsl.inference_fused.FUSED_MIN_STEPS`) a model whose every
        emission is a closed-form plain family runs the fused pass, which evaluates the
        log-densities inside the recursion (`fabdsl.inference_fused`).
        """
        from .inference_fused import FUSED_MIN_STEPS, fused_viterbi

        dataset = self.data(data)
        if dataset.n_steps >= FUSED_MIN_STEPS:
            out = fused_viterbi(self, dataset)
            if out is not None:
                return out
        return _viterbi(self.chain(dataset))

    def score_samples(self, data) -> np.ndarray:
        """log p(data) of each sequence (observations, and actions for a model with them).

        Parameters
        ----------
        data
            As for `filter`.

        Returns
        -------
        (n,) array
            Their sum is `FitResult.log_likelihood(data)`.
        """
        return _filter(self.chain(data))[1]

    def decode(self, data) -> Decoding:
        """Filter, smoother, Viterbi path and scores of `data`, from one chain.

        Parameters
        ----------
        data
            As for `filter`.

        Returns
        -------
        Decoding
        """
        chain = self.chain(data)
        filtered, log_lik = _filter(chain)
        smoothed, _ = _smooth(chain)
        path, log_prob = _viterbi(chain)
        return Decoding(filtered, smoothed, path, log_prob, log_lik, self.state_values.copy())

    def predict_action(self, data) -> ActionForecast:
        """The deployed agent's next-action distribution at every logged step.

        Parameters
        ----------
        data
            As for `filter`; the model must declare an action.

        Returns
        -------
        ActionForecast
            The agent's beliefs b_t, and Σ_k b_t(k) π_k(a) (`probs` for discrete actions,
            `log_density` for any).
        """
        from .agent import AgentBatch

        if self.model.policy is None:
            raise FabdslError(f"predict_action: model {self.model.name!r} declares no action")
        dataset = self.data(data)
        agents = AgentBatch(self._agent_source(), self._agent_params(),
                            n_agents=dataset.n_sequences)
        belief = agents.beliefs(dataset.observations, dataset.actions, dataset.lengths)
        belief = belief * dataset.mask[..., None]
        policy, pp = self.model.policy, self.params["emissions"][1]
        space = policy.variable.space
        probs = None
        if space.discrete:
            cats = np.arange(space.n, dtype=float)[:, None]
            probs = belief @ np.exp(policy.log_density(cats, self.state_values, pp)).T
        return ActionForecast(belief, probs, policy, self.state_values, pp)

    def _agent_source(self):
        return self._source if self._source is not None else self.model

    def _agent_params(self):
        if self._source is not None:
            return None
        from .io.params import params_to_json

        return params_to_json(self.model, self.states, self.params)

    def sample(self, n: int, T: int, seed: int = 0) -> dict[str, np.ndarray]:
        """Simulate `n` sequences of `T` steps from the model with these parameters.

        Parameters
        ----------
        n, T
            Sequences and steps per sequence, both at least 1.
        seed
            Seed of every draw.

        Returns
        -------
        dict of arrays
            The data file's keys: ``observations``, ``actions`` (for a model with an
            action), and ``states``: the true states as indices into `state_values`.
        """
        from .simulate import simulate

        for name, v in (("n", n), ("T", T)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 1:
                raise FabdslError(f"sample: {name} must be an integer of at least 1, got {v!r}")
        if not (isinstance(seed, (int, np.integer)) and seed >= 0):
            raise FabdslError(f"sample: seed must be an integer of at least 0, got {seed!r}")
        out = simulate(self.model, self.states, self.params, int(n), int(T),
                       np.random.default_rng(seed))
        # simulate names states by the declared values; here, by the decoded ones
        position = np.full(len(self.model.values), -1, dtype=np.int64)
        position[self.states] = np.arange(self.n_states)
        out["states"] = position[out["states"]]
        return out


# ---- the recursions, on the compiled kernels where numba is installed ----------------------

def _filter(chain: Chain) -> tuple[np.ndarray, np.ndarray]:
    run = kern.filter_compiled if kern.numba_available() else kern.filter_numpy
    return run(*chain.args())


def _viterbi(chain: Chain) -> tuple[np.ndarray, np.ndarray]:
    run = kern.viterbi_compiled if kern.numba_available() else kern.viterbi_numpy
    return run(*chain.args())


def _smooth(chain: Chain) -> tuple[np.ndarray, np.ndarray]:
    """(q, log_z): the engine's forward-backward, compiled where numba is installed."""
    from .engine import fb_compiled
    from .engine.forward_backward import forward_backward

    if fb_compiled.available():
        q, log_z, _ = fb_compiled.forward_backward_indexed(*chain.args(), pair_counts=False)
        return q, log_z
    A, index = chain.A, chain.index

    def matrices(t0, t1):
        if index is None or A.shape[0] == 1:
            return A[:1][None]
        return A[index[:, t0:t1]]

    return forward_backward(chain.log_e, chain.log_p0, matrices, chain.lengths)
