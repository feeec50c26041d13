"""The ``fabdsl`` command line: fit, simulate, decode, evaluate, plot, check. A thin layer
over `fabdsl.api`, `fabdsl.inference`, `fabdsl.agent` and `fabdsl.baselines`.

This module imports only the standard library at first: `main` installs the interrupt
handler (`fabdsl.interrupt`) before numpy, sympy and numba are imported, so that a Ctrl-C
at any point ends the run the same way.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path

from . import __version__, interrupt
from .errors import FabdslError, FabdslWarning, one_line
from .io.atomic import check_target, write_json, write_npz
from .progress import Progress


def _show_warning(message, category, filename, lineno, file=None, line=None):
    """Every warning as one line, as docs/cli.md promises: fabdsl's own as they are worded,
    any other (Python's about a model file, a library's) with its place and kind."""
    if issubclass(category, FabdslWarning):
        text = str(message)
    else:
        text = f"{filename}:{lineno}: {category.__name__}: {message}"
    print(f"fabdsl: warning: {one_line(text)}", file=sys.stderr)


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit code (0, 2 for a user error).

    An interrupt (Ctrl-C) ends the process at once with exit code 130 and writes nothing
    (`fabdsl.interrupt`)."""
    previous = interrupt.install()
    try:
        return _main(argv)
    finally:
        interrupt.restore(previous)


def _main(argv) -> int:
    warnings.showwarning = _show_warning
    parser = build_parser()
    args = parser.parse_args(argv)
    if not hasattr(args, "run"):
        parser.print_help()
        return 2
    try:
        return args.run(args) or 0
    except FabdslError as exc:
        print(f"fabdsl: error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except SystemExit as exc:  # a model file that exits: an error, not a silent success
        print(f"fabdsl: error: the run was ended by sys.exit({exc.code!r}) before it "
              f"finished; nothing was written", file=sys.stderr)
        return 2


def _seed(text: str) -> int:
    """argparse type of --seed: numpy's generators take a non-negative integer."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{value}: expected an integer of at least 0 (a "
                                         f"random generator's seed is non-negative)")
    return value


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fabdsl",
        description="Factorized Asymptotic Bayesian Policy Search for POMDPs. A model file "
                    "is Python code and runs when loaded: use only files you trust.")
    parser.add_argument("--version", action="version", version=f"fabdsl {__version__}")
    sub = parser.add_subparsers(metavar="COMMAND")

    p = sub.add_parser("fit", help="fit a model to data and select the number of states")
    p.add_argument("model", metavar="MODEL", help="model file (.py)")
    p.add_argument("data", metavar="DATA", nargs="+",
                   help="data file (.npz, or a long table: .csv, .tsv, .parquet), or "
                        "several: shards of sequences, taken in order")
    _table_columns(p)
    p.add_argument("--out", "-o", metavar="RESULT", help="write the result file (.json)")
    p.add_argument("--max-states", type=int, metavar="K", help="start from K states")
    p.add_argument("--criterion", choices=["wfic", "fic", "ml", "bic", "cv"], default="wfic",
                   help="bic and cv: the baselines, ML fits over a grid of K (and J)")
    p.add_argument("--k-range", type=int, nargs=2, metavar=("KMIN", "KMAX"),
                   help="bic/cv: numbers of states to fit (default 1 to --max-states or the "
                        "model's maximum)")
    p.add_argument("--j-range", type=int, nargs=2, metavar=("JMIN", "JMAX"),
                   help="bic/cv with a mixture policy: components per state (default 1 to "
                        "its max_components)")
    p.add_argument("--folds", type=int, default=5, metavar="F",
                   help="cv: folds over sequences (default 5)")
    p.add_argument("--restarts", type=int, default=3, metavar="R")
    p.add_argument("--seed", type=_seed, default=0, metavar="S")
    p.add_argument("--max-iter", type=int, default=300, metavar="N")
    p.add_argument("--tol", type=float, default=1e-7, metavar="X",
                   help="relative change of the criterion that counts as converged")
    p.add_argument("--no-moves", action="store_true",
                   help="FAB shrinkage only: no delete or merge moves")
    p.add_argument("--merge", action="store_true",
                   help="also try merge moves (two states into one) after delete moves")
    p.add_argument("--jobs", "-j", type=int, default=1, metavar="N",
                   help="processes for restarts and move candidates (same result as 1)")
    p.add_argument("--kernel", choices=["auto", "compiled", "numpy", "fused"], default="auto",
                   help="forward-backward: compiled (numba, the 'fast' extra), numpy, fused "
                        "(the emissions and their statistics inside the compiled pass; "
                        "closed-form families only), or auto (compiled when "
                        "numba is installed, fused from 2^18 steps where possible)")
    p.add_argument("--dask", metavar="ADDRESS",
                   help="run the E-step and the M-step's sums on this Dask scheduler "
                        "(tcp://host:8786); the workers read the DATA shards, so the paths "
                        "must be valid on them (the 'dask' extra)")
    p.add_argument("--quiet", "-q", action="store_true", help="no progress and no summary")
    p.add_argument("--reproducible", action="store_true",
                   help="leave out of the result file the fields that differ between "
                        "identical runs (seconds, options.jobs), so that two runs compare "
                        "equal with cmp")
    p.set_defaults(run=run_fit)

    p = sub.add_parser("simulate", help="simulate data from a model with given parameters")
    p.add_argument("model", metavar="MODEL")
    p.add_argument("--params", required=True, metavar="JSON",
                   help="parameters: a truth file or a result file")
    p.add_argument("--n", type=int, required=True, help="number of sequences")
    p.add_argument("--T", type=int, required=True, help="steps per sequence")
    p.add_argument("--seed", type=_seed, default=0)
    p.add_argument("--record-rewards", action="store_true",
                   help="also write the rewards of the true states as 'rewards'")
    p.add_argument("--no-propensities", dest="propensities", action="store_false",
                   help="do not write 'propensities', the logger's probability or density "
                        "of each action (written by default, for fabdsl evaluate --data)")
    p.add_argument("-o", "--out", required=True, metavar="DATA", help="output .npz")
    p.set_defaults(run=run_simulate)

    p = sub.add_parser("evaluate",
                       help="value of a fitted model's belief-driven agent: in the true "
                            "environment (--env, --params) or from logs alone (--data)")
    p.add_argument("result", metavar="RESULT", help="result file (.json) of fabdsl fit")
    p.add_argument("--env", metavar="ENV_MODEL",
                   help="model file of the true environment (with a reward expression)")
    p.add_argument("--params", metavar="JSON",
                   help="the environment's true parameters: a truth or result file")
    p.add_argument("--model", metavar="MODEL",
                   help="model file RESULT was fitted with (default: ENV_MODEL; required "
                        "with --data)")
    p.add_argument("--data", metavar="LOGS", nargs="+",
                   help="off-policy evaluation from logged trajectories (.npz or a table; "
                        "'propensities' used when present): docs/offline-evaluation.md")
    _table_columns(p, "with --data: ")
    p.add_argument("--behaviour", metavar="JSON",
                   help="with --data: result file of a fit of the logs that describes the "
                        "behaviour (a FIC or ML fit), fitted with --model; default RESULT")
    p.add_argument("--estimator", metavar="NAME",
                   help="with --data: the estimator marked '*' and written as 'value' "
                        "(default model_based)")
    p.add_argument("--boot", type=int, default=1000, metavar="B",
                   help="with --data: bootstrap replicates (default 1000)")
    p.add_argument("--model-boot", type=int, default=50, metavar="B",
                   help="with --data: refits of the behaviour model for the model-based "
                        "interval (default 50; 0: its Monte-Carlo interval only)")
    p.add_argument("--agents", type=int, default=100, metavar="N", help="agents (default 100)")
    p.add_argument("--steps", type=int, default=100, metavar="T",
                   help="steps per agent (default 100)")
    p.add_argument("--seed", type=_seed, default=0, metavar="S")
    p.add_argument("--oracle", action="store_true",
                   help="also evaluate the true policy of the state (it sees the state)")
    p.add_argument("--json", metavar="OUT", help="write the evaluation (.json)")
    p.set_defaults(run=run_evaluate)

    p = sub.add_parser("plot", help="draw a result's criterion trace, transitions and densities "
                                    "(PNG files; needs matplotlib: pip install 'fabdsl[plot]')")
    p.add_argument("result", metavar="RESULT", help="result file (.json) of fabdsl fit")
    p.add_argument("--truth", metavar="TRUTH",
                   help="truth file whose policies are drawn beside the fitted ones")
    p.add_argument("--out", default=".", metavar="DIR",
                   help="folder for the PNG files (default: the current one)")
    p.add_argument("--data", metavar="DATA",
                   help="also draw one sequence of this data file with its smoothed "
                        "posterior (posterior.png) and, for a model with actions, the "
                        "agent's filtered belief (sequence.png); needs --model")
    p.add_argument("--model", metavar="MODEL",
                   help="model file RESULT was fitted with: the policy and observation "
                        "densities of any family (policies.png, observations.png)")
    p.add_argument("--sequence", type=int, default=0, metavar="I",
                   help="with --data: the sequence to draw (default 0)")
    p.set_defaults(run=run_plot)

    p = sub.add_parser("decode",
                       help="filter, smooth and Viterbi-decode data with a result's (or known) "
                            "parameters")
    p.add_argument("model", metavar="MODEL", help="model file (.py)")
    p.add_argument("data", metavar="DATA", nargs="+",
                   help="data file (.npz, or a long table: .csv, .tsv, .parquet), or "
                        "several: shards of sequences, taken in order")
    _table_columns(p)
    p.add_argument("--params", required=True, metavar="JSON",
                   help="a result file of fabdsl fit, or a parameter file as simulate reads")
    p.add_argument("--out", "-o", required=True, metavar="DECODED",
                   help="output .npz: filtered, smoothed, map_states, map_log_prob, "
                        "log_likelihood, state_values")
    p.set_defaults(run=run_decode)

    p = sub.add_parser("check", help="compile a model and print what was derived")
    p.add_argument("model", metavar="MODEL")
    p.set_defaults(run=run_check)
    return parser


def _table_columns(p, prefix: str = "") -> None:
    """The options naming a long table's sequence and order columns."""
    p.add_argument("--sequence", metavar="COLUMN",
                   help=f"{prefix}a table's column of sequence ids (default: the table is one "
                        "sequence)")
    p.add_argument("--order", metavar="COLUMN",
                   help=f"{prefix}a table's column that orders the steps of a sequence "
                        "(default: the rows' order)")


def run_fit(args) -> int:
    from . import api, guards
    from .io.tables import is_table_path

    if args.max_states is not None:
        _at_least(1, ("--max-states", args.max_states))
    # named as the user typed them (the API's own checks name its keyword arguments)
    _at_least(1, ("--restarts", args.restarts), ("--max-iter", args.max_iter),
              ("--jobs", args.jobs))
    if args.criterion == "cv":
        _at_least(2, ("--folds", args.folds))
    if not args.tol >= 0:  # NaN too
        raise FabdslError(f"--tol {args.tol}: expected a number of at least 0")
    inputs = [("model file", args.model)] + [("data file", d) for d in args.data]
    if args.out:
        check_target(args.out, "result file", inputs, ".json")
    if args.dask and (args.sequence or args.order or any(map(is_table_path, args.data))):
        raise FabdslError("--dask reads .npz shards on the workers; convert a table to "
                          ".npz shards first, or fit it without --dask")
    model = api.load_model(args.model)
    # on a cluster the workers read the shards; here they are read and checked at once
    data = args.data if args.dask else api.load_data(args.data, model, sequence=args.sequence,
                                                     order=args.order)
    if not args.dask:
        guards.check_fit_memory(model, data, args.max_states)
    extra = {**_baseline_options(args), "jobs": args.jobs, "kernel": args.kernel}
    if args.dask:
        extra["dask"] = args.dask
    progress = None if args.quiet else Progress(restarts=args.restarts)
    try:
        result = api.fit(model, data, criterion=args.criterion, max_states=args.max_states,
                         restarts=args.restarts, seed=args.seed, max_iter=args.max_iter,
                         tol=args.tol, moves=not args.no_moves, progress=progress, **extra)
    except BaseException:
        if progress is not None:
            progress.close()
        raise
    if progress is not None:
        progress.finish(result)  # the last line is the selected model
    if args.out:
        result.save(args.out, reproducible=args.reproducible, inputs=inputs)
    if not args.quiet:
        print(result.summary())
        if args.out:
            print(f"result written to {args.out}")
    return 0


def _baseline_options(args) -> dict:
    """The options of the chosen criterion; grid options without a baseline are errors."""
    baseline = args.criterion in ("bic", "cv")
    for flag, value in (("--k-range", args.k_range), ("--j-range", args.j_range)):
        if value is not None and not baseline:
            raise FabdslError(f"{flag} needs --criterion bic or cv (the grid baselines)")
    if not baseline:
        return {"merge": args.merge}
    if args.merge or args.no_moves:
        raise FabdslError(f"--criterion {args.criterion} fits each grid point by plain EM "
                          f"without moves; drop --merge and --no-moves")
    out = {}
    for key, value in (("k_range", args.k_range), ("j_range", args.j_range)):
        if value is not None:
            lo, hi = value
            if not 1 <= lo <= hi:
                raise FabdslError(f"--{key.replace('_', '-')} {lo} {hi}: expected "
                                  f"1 <= min <= max")
            out[key] = range(lo, hi + 1)
    if args.criterion == "cv":
        out["folds"] = args.folds
    return out


def run_evaluate(args) -> int:
    from . import agent, api

    if args.data:
        return run_evaluate_offline(args)
    if not args.env or not args.params:
        raise FabdslError("evaluate needs the true environment (--env ENV_MODEL --params "
                          "JSON) or logs to judge the agent from (--data LOGS --model MODEL)")
    _at_least(1, ("--agents", args.agents), ("--steps", args.steps))
    env_model = api.load_model(args.env)
    _acts_and_rewards(env_model, f"environment model file {args.env}",
                      " space, so agents cannot act in it", ", so a simulated step has no reward")
    agent_model = api.load_model(args.model) if args.model else env_model
    inputs = [("result file", args.result), ("environment model file", args.env),
              ("parameters file", args.params), ("model file", args.model)]
    if args.json:
        check_target(args.json, "evaluation file", inputs, ".json")
    evaluation = agent.evaluate(args.result, env_model, args.params, n_agents=args.agents,
                                n_steps=args.steps, seed=args.seed, model=agent_model)
    print(f"agent: {evaluation.agent}")
    print(f"environment: {evaluation.environment}")
    print(evaluation.summary())
    out = {"agent": evaluation.to_dict()}
    if args.oracle:
        oracle = agent.evaluate_oracle(env_model, args.params, n_agents=args.agents,
                                       n_steps=args.steps, seed=args.seed)
        print("oracle (sees the true state): " + oracle.summary())
        out["oracle"] = oracle.to_dict()
    if args.json:
        write_json(args.json, out, what="evaluation file", inputs=inputs)
        print(f"evaluation written to {args.json}")
    return 0


def _acts_and_rewards(model, file: str, no_action: str, no_reward: str) -> None:
    """Refuse, naming `file`, a model that `evaluate` cannot use: it must declare an action
    and a reward expression; `no_action` and `no_reward` say what each is needed for."""
    if model.policy is None:
        raise FabdslError(f"evaluate: {file} declares no action{no_action}")
    if model.reward_kind != "expression":
        declared = ("only the data's recorded rewards" if model.reward_kind == "recorded"
                    else "only the data's recorded rewards, if any")
        raise FabdslError(f"evaluate: {file} declares no reward expression ({declared})"
                          f"{no_reward}: declare model.reward(expression)")


def run_evaluate_offline(args) -> int:
    from . import api, persist
    from .offline import ESTIMATORS, evaluate_offline

    if args.env or args.params:
        raise FabdslError("evaluate: give either --data (judge from logs) or --env and "
                          "--params (run in the true environment), not both")
    if not args.model:
        raise FabdslError("evaluate --data needs --model MODEL: the model file RESULT was "
                          "fitted with")
    if args.estimator is not None and args.estimator not in ESTIMATORS:
        raise FabdslError(f"--estimator {args.estimator}: choose from {', '.join(ESTIMATORS)}")
    _at_least(1, ("--agents", args.agents), ("--boot", args.boot))
    _at_least(0, ("--model-boot", args.model_boot))
    inputs = [("result file", args.result), ("model file", args.model),
              ("behaviour file", args.behaviour)] + [("data file", d) for d in args.data]
    if args.json:
        check_target(args.json, "evaluation file", inputs, ".json")
    model = api.load_model(args.model)
    _acts_and_rewards(model, f"model file {args.model}",
                      ", so a result fitted with it has no policy to judge from the logs",
                      "; the model-based and doubly robust estimates simulate rewards")
    result = persist.load_result(args.result, model)
    behaviour = persist.load_result(args.behaviour, model) if args.behaviour else None
    data = api.load_data(args.data, model, sequence=args.sequence, order=args.order)
    ev = evaluate_offline(result, data, behaviour=behaviour, n_boot=args.boot,
                          seed=args.seed, model_boot=args.model_boot)
    if args.estimator is not None:
        if args.estimator not in ev.estimates:
            raise FabdslError(f"--estimator {args.estimator} needs the logger's "
                              f"propensities, which the logs do not record")
        ev.default = args.estimator
    print(ev.summary())
    if args.json:
        out = ev.to_dict()
        out["value"] = ev.value
        write_json(args.json, out, what="evaluation file", inputs=inputs)
        print(f"evaluation written to {args.json}")
    return 0


def _at_least(minimum: int, *options: tuple[str, int]) -> None:
    """Refuse a count option below `minimum`: ``(flag, value)`` pairs, checked in order."""
    for flag, value in options:
        if value < minimum:
            raise FabdslError(f"{flag} {value}: expected an integer of at least {minimum}")


def run_simulate(args) -> int:
    import numpy as np

    from . import api

    _at_least(1, ("--n", args.n), ("--T", args.T))
    inputs = [("model file", args.model), ("parameters file", args.params)]
    check_target(args.out, "data file", inputs, ".npz")
    model = api.load_model(args.model)
    arrays = api.simulate(model, args.params, n=args.n, T=args.T, seed=args.seed,
                          record_rewards=args.record_rewards,
                          record_propensities=args.propensities and model.policy is not None)
    arrays["seed"] = np.array(args.seed)
    write_npz(args.out, arrays, what="data file", inputs=inputs)
    print(f"wrote {args.n} sequences of {args.T} steps to {args.out}")
    return 0


def run_decode(args) -> int:
    from . import api
    from .inference import Decoder

    inputs = [("model file", args.model), ("parameters file", args.params)] + \
        [("data file", d) for d in args.data]
    check_target(args.out, "decoded file", inputs, ".npz")
    model = api.load_model(args.model)
    decoder = Decoder(model, args.params)
    data = api.load_data(args.data, model, sequence=args.sequence, order=args.order)
    decoded = decoder.decode(data)
    write_npz(args.out, decoded.arrays(), what="decoded file", inputs=inputs)
    print(f"decoded {data.n_sequences} sequences ({data.n_steps} steps) with {decoder.label}")
    print(f"log-likelihood {decoded.log_likelihood.sum():.2f}   MAP path log-probability "
          f"{decoded.map_log_prob.sum():.2f}   states {_values(decoded.state_values)}")
    print(f"wrote {args.out}")
    return 0


def _values(values) -> str:
    return ", ".join(f"{v:g}" for v in values)


def run_plot(args) -> int:
    from . import api, persist, plot  # matplotlib only when plotting

    result = api.read_result(args.result)
    truth = api.read_result(args.truth, what="truth file") if args.truth else None
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise FabdslError(f"--out {out}: not a folder")
    try:  # a folder of figures, named by the user: made as `mkdir -p` would
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise FabdslError(f"--out {out}: cannot create the folder ({exc.strerror})") from None
    if args.data is not None and args.model is None:
        raise FabdslError("--data needs --model: the sequence plots need the model the result "
                          "was fitted with")
    inputs = [("result file", args.result), ("truth file", args.truth),
              ("data file", args.data), ("model file", args.model)]
    model = api.load_model(args.model) if args.model else None
    # the model's figures share one fit, checked against the model (and its version) once
    fitted = persist.load_result(args.result, model, what="plot") if model else None
    data = None
    if args.data is not None:  # read once for every figure, and the sequence checked
        data = api.load_data(args.data, model)
        if not 0 <= args.sequence < data.n_sequences:
            raise FabdslError(f"--sequence {args.sequence}: data file {args.data} holds "
                              f"sequences 0 to {data.n_sequences - 1}")
    malformed = _Malformed(f"result file {args.result}" + (f" or truth file {args.truth}"
                                                           if args.truth else ""))
    with malformed:  # which figures there are depends on the file's fields too
        drawings = _plot_drawings(plot, result, truth, fitted, data, args.sequence)
    for name, _ in drawings:
        check_target(out / name, "figure", inputs)
    plot._matplotlib()  # the install hint before any work
    # every figure drawn and rendered before any is written: a field that breaks the
    # last one (an absurd value breaks matplotlib's ticks at rendering) leaves no file
    with malformed:
        rendered = [(plot.render_png(draw()), out / name) for name, draw in drawings]
    for png, path in rendered:
        plot.write_png(png, path, inputs=inputs)
        print(f"wrote {path}")
    return 0


def _plot_drawings(plot, result: dict, truth, fitted, data, i: int) -> list:
    """(file name, function returning the figure) of every figure `plot` draws: the trace
    and the transitions always; with the fit (`fitted`, the result read with its model),
    each state's policy and observation
    densities from the compiled log-densities (any family), else the policy from the
    file's loc and scale where it has them; with data, the smoothed posterior of one
    sequence and, for a model with actions, the agent's filtered belief."""
    def on_axes(draw):
        def make():
            fig, ax = plot.new_figure()
            draw(ax)
            return fig
        return make

    out = [("trace.png", on_axes(lambda ax: plot.plot_trace(result, ax=ax))),
           ("transitions.png", lambda: plot.plot_transitions(result))]
    if fitted is not None:
        model = fitted.model
        for name, role, fam in (("policies.png", "policy", model.policy),
                                ("observations.png", "observation", model.observation)):
            if fam is None:
                continue
            reason = plot.undrawable(fam)
            if reason is not None:
                print(f"no {name}: the {role} family is not drawn: {reason}")
                continue
            out.append((name, on_axes(lambda ax, role=role: plot.plot_densities(
                fitted, role, truth=truth, ax=ax))))
    elif any("loc" in (s.get("policy") or {}) or "components" in (s.get("policy") or {})
             for s in result.get("states", [])):
        out.append(("policies.png", on_axes(lambda ax: plot.plot_policies(result, truth,
                                                                          ax=ax))))
    else:
        print("no policies.png: the result has no Normal or Laplace policy to draw from the "
              "file alone; give --model MODEL to draw any family's densities")
    if data is not None:
        out.append(("posterior.png", lambda: plot.plot_posterior(fitted, data, i=i)))
        if fitted.model.policy is not None:
            out.append(("sequence.png", lambda: plot.plot_sequence(fitted, data, i=i)))
    return out


class _Malformed:
    """Errors of reading a hand-edited or damaged result's fields, as a FabdslError.

    `plot` reads a result file's fields as the drawing goes (history entries, state
    policies); a field that is null, missing or of the wrong type raises one of these."""

    ERRORS = (KeyError, TypeError, ValueError, IndexError, AttributeError)

    def __init__(self, what: str):
        self.what = what

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        if kind is not None and issubclass(kind, self.ERRORS):
            raise FabdslError(f"{self.what}: a field is missing or malformed "
                              f"({kind.__name__}: {exc}); expected the layout of "
                              f"docs/file-formats.md") from None
        return False


def run_check(args) -> int:
    from . import api

    model = api.load_model(args.model)
    print(model.describe())
    return 0


if __name__ == "__main__":
    sys.exit(main())

