"""The ``maxconddiv`` command line: train, compare, sweep, evaluate,
thought-experiment, plot.

``maxconddiv train --env mountaincar`` trains the paper's agent on MaxCondDiv's
reward (DQN for MountainCar and the maze, PPO for MuJoCo) into a run folder;
``--method`` trains the same agent on another intrinsic reward (``maxjdiv``,
``kl``, ``cmmd``, ``re3``, ``rise``, ``icm``, ``rnd``), and ``--method random``
runs the random baseline with the same budget and evaluation. ``maxconddiv
compare`` trains several methods at several seeds and summarises them;
``maxconddiv sweep`` one kernel reward over a grid of ``sigma`` x ``2 tau``.
``maxconddiv <command> --help`` lists each command's options, and
``docs/training.md`` describes the run folder.

Bad arguments exit with code 2 and one line on stderr naming the argument.

Examples:
    >>> main(["train", "--frames", "0"])  # one line on stderr names --frames
    2
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import typing
import warnings
from pathlib import Path
from typing import Any

from torchrl_maxconddiv.envs import ENV_NAMES, env_facts
from torchrl_maxconddiv.evaluation import TASK_METRICS
from torchrl_maxconddiv.experiments import compare, sweep, thought_experiment
from torchrl_maxconddiv.offline import cli as offline_cli
from torchrl_maxconddiv.trainers import (
    METHODS,
    ConfigError,
    RunConfig,
    RunFolder,
    check,
    config_class,
    config_from_dict,
    default_config,
    evaluate_run,
    extend,
    train,
)
from torchrl_maxconddiv.trainers.collectors import CollectorWorkerError
from torchrl_maxconddiv.trainers.config import COLLECTORS, LOGGERS, parse_field
from torchrl_maxconddiv.trainers.evaluate import EVAL_SEED_OFFSET
from torchrl_maxconddiv.trainers.plots import (
    plot_kde,
    plot_learning_curves,
    plot_side_by_side,
    plot_states,
)
from torchrl_maxconddiv.trainers.run_folder import (
    EVAL_STATES,
    CheckpointError,
    CheckpointVersionError,
    save_episodes,
    write_json,
)

__all__ = ["main"]

PROG = "maxconddiv"


class UsageError(Exception):
    """A bad command line; its message is the one line printed."""


class _Parser(argparse.ArgumentParser):
    # One line on stderr and exit code 2 (argparse prints the usage too).
    def error(self, message: str) -> typing.NoReturn:
        raise UsageError(f"{self.prog}: error: {message}")


def _int_at_least(low: int):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"must be an integer, got {text!r}"
            ) from None
        if value < low:
            raise argparse.ArgumentTypeError(f"must be >= {low}, got {value}")
        return value

    parse.__name__ = f"integer >= {low}"
    return parse


# Command-line name of each config field that has its own option.
_OPTIONS = {
    "env": "--env",
    "method": "--method",
    "frames": "--frames",
    "num_envs": "--envs",
    "env_backend": "--backend",
    "seed": "--seed",
    "eval_steps": "--eval-steps",
    "checkpoint_every": "--checkpoint-every",
    "logger": "--logger",
    "progress_every": "--quiet",
    "collector": "--collector",
    "workers": "--workers",
    "ray_address": "--ray-address",
}


def _parser() -> _Parser:
    parser = _Parser(
        prog=PROG,
        description="MaxCondDiv reward-free exploration with TorchRL: train agents "
        "on the intrinsic reward, evaluate and plot them, run the thought experiment.",
    )
    commands = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    train_p = commands.add_parser(
        "train",
        help="train an agent (or the random baseline) into a run folder",
        description="Train on MaxCondDiv's reward alone (DQN for maze, open_grid, "
        "mountaincar; PPO for hopper, halfcheetah, ant) or run the random "
        "baseline with the same budget, then evaluate the policy for "
        "--eval-steps steps. The run folder gets config.json, checkpoints/, "
        "logs/ (CSV), figures/ and, last, metrics.json.",
    )
    train_p.add_argument(
        "--env",
        choices=ENV_NAMES,
        default=None,
        help="environment (default: mountaincar)",
    )
    train_p.add_argument(
        "--method",
        choices=METHODS,
        default=None,
        help="the intrinsic reward trained on: maxconddiv (default), maxjdiv, "
        "kl, cmmd, re3, rise, icm, rnd; or random (uniform actions)",
    )
    train_p.add_argument(
        "--frames",
        type=_int_at_least(1),
        default=None,
        metavar="N",
        help="env steps to collect, all envs together (default 20000)",
    )
    train_p.add_argument(
        "--envs",
        type=_int_at_least(1),
        default=None,
        metavar="K",
        help="envs stepped together (default 4)",
    )
    train_p.add_argument(
        "--backend",
        choices=("vector", "serial", "parallel"),
        default=None,
        help="vector (default: one gymnasium SyncVectorEnv, the fastest on few "
        "cores), serial (SerialEnv of GymEnv) or parallel (ParallelEnv)",
    )
    train_p.add_argument(
        "--seed",
        type=_int_at_least(0),
        default=None,
        metavar="S",
        help="seed (default 0)",
    )
    train_p.add_argument(
        "--eval-steps",
        type=_int_at_least(1),
        default=None,
        metavar="N",
        help="steps of the final evaluation (default 10000)",
    )
    train_p.add_argument(
        "--checkpoint-every",
        type=_int_at_least(1),
        default=None,
        metavar="N",
        help="frames between checkpoints (default 5000)",
    )
    train_p.add_argument(
        "--logger",
        choices=LOGGERS,
        default=None,
        help="csv (default), tensorboard, wandb",
    )
    train_p.add_argument(
        "--collector",
        choices=COLLECTORS,
        default=None,
        help="who steps the envs: local (default, this process), multi (one "
        "process per worker), ray (Ray actors), distributed (torch.distributed); "
        "see docs/distributed.md",
    )
    train_p.add_argument(
        "--workers",
        type=_int_at_least(1),
        default=None,
        metavar="K",
        help="collector workers, a divisor of --envs (default 1)",
    )
    train_p.add_argument(
        "--ray-address",
        default=None,
        metavar="ADDR",
        help="with --collector ray: a running Ray cluster (e.g. auto or "
        "HOST:6379); default: a local Ray started and stopped by the command",
    )
    train_p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any other config field, e.g. --set lr=3e-4 --set hidden=32,32 "
        "(see docs/training.md)",
    )
    train_p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="run folder (default runs/<env>-<method>-seed<S>)",
    )
    train_p.add_argument(
        "--resume",
        action="store_true",
        help="continue the unfinished run in --out from its last checkpoint",
    )
    train_p.add_argument(
        "--extend-from",
        type=Path,
        default=None,
        metavar="RUN",
        help="continue the finished run RUN to --frames into --out: the run "
        "its config gives with --frames from scratch (no other option)",
    )
    train_p.add_argument(
        "--quiet", action="store_true", default=None, help="no progress output"
    )

    compare_p = commands.add_parser(
        "compare",
        help="train several methods at several seeds on one env, and summarise",
        description="Train every --methods at every --seeds on --env with the "
        "same options (runs in DIR/runs/<method>-seed<S>), then write "
        "DIR/summary.{json,csv,md}: per method and metric the mean over seeds "
        "with a bootstrap 95 % interval, and the difference to random. Run it "
        "again to continue an interrupted comparison: finished runs are read, "
        "unfinished ones resume.",
    )
    compare_p.add_argument("--env", choices=ENV_NAMES, required=True)
    compare_p.add_argument(
        "--methods",
        nargs="+",
        required=True,
        metavar="METHOD",
        help=f"methods ({', '.join(METHODS)}), or variants of one: "
        "METHOD:KEY=VALUE[:KEY=VALUE...] (e.g. maxconddiv:split=newest; runs "
        "in DIR/runs/<METHOD+KEY=VALUE...>-seed<S>), each a row of the summary",
    )
    _add_run_options(compare_p, "for every run that has it", eval_every=True)
    compare_p.add_argument(
        "--extend-from",
        type=Path,
        default=None,
        metavar="DIR",
        help="a compare folder of fewer --frames: a run whose twin there is "
        "finished (same options, a smaller budget) continues it, the same run "
        "as from scratch (mixture methods excepted)",
    )

    sweep_p = commands.add_parser(
        "sweep",
        help="one kernel reward over a grid of sigma x 2 tau (Fig. 15)",
        description="Train --method at every --sigmas x --widths (2 tau) and "
        "--seeds on --env (each point a compare folder DIR/sigma<s>-2tau<w>), "
        "then write DIR/sweep.{json,csv,md,png}: per point the mean visited "
        "cells with a bootstrap 95 % interval and the share of non-negligible "
        "kernel entries. Run it again to continue an interrupted sweep.",
    )
    sweep_p.add_argument("--env", choices=ENV_NAMES, required=True)
    sweep_p.add_argument(
        "--method",
        choices=sweep.KERNEL_METHODS,
        default="maxconddiv",
        help="the kernel reward (default maxconddiv)",
    )
    sweep_p.add_argument(
        "--sigmas", nargs="+", type=float, required=True, metavar="SIGMA"
    )
    sweep_p.add_argument(
        "--widths",
        nargs="+",
        type=_int_at_least(2),
        required=True,
        metavar="2TAU",
        help="windows 2 tau (even)",
    )
    sweep_p.add_argument(
        "--baseline",
        default=None,
        metavar="METHOD",
        help="also run METHOD (e.g. random) at the same seeds and options: the "
        "table's reference (DIR/baseline-METHOD)",
    )
    sweep_p.add_argument(
        "--summarize",
        action="store_true",
        help="train nothing: write the table of the points finished so far "
        "(a sweep still running)",
    )
    _add_run_options(sweep_p, "of the runs (not sigma, tau)")

    eval_p = commands.add_parser(
        "evaluate",
        help="evaluate a run's policy again",
        description="Run a trained policy (default: the run's latest checkpoint) "
        "for --eval-steps steps, ignoring done, and write metrics.json, "
        "states.png, states_kde.png and the states (evaluation_states.npz) into "
        "--out.",
    )
    eval_p.add_argument("run", type=Path, metavar="RUN", help="a run folder")
    eval_p.add_argument(
        "--checkpoint",
        type=Path,
        default=None,
        metavar="FILE",
        help="a file of RUN/checkpoints/ (default: the latest)",
    )
    eval_p.add_argument(
        "--eval-steps",
        type=_int_at_least(1),
        default=None,
        metavar="N",
        help="steps (default: the run's eval_steps)",
    )
    eval_p.add_argument(
        "--seed",
        type=_int_at_least(0),
        default=None,
        metavar="S",
        help="seed of the evaluation env and actions (default: the run's seed "
        "+ 10000, as in training)",
    )
    eval_p.add_argument(
        "--exploration",
        choices=("random", "deterministic"),
        default=None,
        help="sample actions as in training, or act greedily (default: the run's)",
    )
    eval_p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="output folder (default RUN/evaluations/seed<S>-steps<N>)",
    )

    commands.add_parser(
        "thought-experiment",
        help="the paper's thought experiment (Section 4.1); see its --help",
        add_help=False,
    )

    plot_p = commands.add_parser(
        "plot",
        help="learning curves of one or several runs",
        description="Visited cells over training (training data and each "
        "checkpoint's policy) and the intrinsic return per episode, from the "
        "runs' CSV logs; several runs are overlaid (e.g. maxconddiv and random). "
        "Several finished runs of one env also get side_by_side.png (their "
        "evaluation heatmaps on the same axes, MountainCar's flag marked, and "
        "their learning curves) and a table of their metrics.",
    )
    plot_p.add_argument("runs", type=Path, nargs="+", metavar="RUN", help="run folders")
    plot_p.add_argument(
        "--out",
        type=Path,
        default=None,
        metavar="DIR",
        help="output folder (default: the first RUN's figures/)",
    )
    offline_cli.add_commands(commands)
    return parser


def _add_run_options(
    parser: argparse.ArgumentParser, set_help: str, *, eval_every: bool = False
) -> None:
    """The options ``compare`` and ``sweep`` share: seeds, budget, --set, out."""
    parser.add_argument(
        "--seeds",
        nargs="+",
        type=_int_at_least(0),
        default=[0, 1, 2],
        metavar="S",
        help="seeds (default 0 1 2)",
    )
    parser.add_argument("--frames", type=_int_at_least(1), default=None, metavar="N")
    parser.add_argument(
        "--eval-steps",
        type=_int_at_least(1),
        default=None,
        metavar="N",
        help="steps of each run's final evaluation (default 10000)",
    )
    if eval_every:
        parser.add_argument(
            "--eval-every",
            type=_int_at_least(1),
            default=None,
            metavar="M",
            help="the paper's Fig. 5 protocol: a checkpoint every M frames, each "
            "with a 10,000-step evaluation of the policy (curves.png; "
            "--set checkpoint_eval_steps=... changes its length)",
        )
    parser.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help=f"any other config field, {set_help}",
    )
    parser.add_argument("--out", type=Path, required=True, metavar="DIR")
    parser.add_argument(
        "--quiet", action="store_true", help="no per-run progress output"
    )


def main(argv: list[str] | None = None) -> int:
    """Runs the command line; returns the exit code (2 for bad arguments)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "thought-experiment":
        return thought_experiment.main(argv[1:], prog=f"{PROG} thought-experiment")
    parser = _parser()
    try:
        args = parser.parse_args(argv)
        command = {
            "train": _train,
            "compare": _compare,
            "sweep": _sweep,
            "evaluate": _evaluate,
            "plot": _plot,
            **offline_cli.COMMANDS,
        }[args.command]
        with warnings.catch_warnings():
            warnings.showwarning = _one_line_warning
            return command(args)
    except SystemExit as exc:  # --help
        return int(exc.code or 0)
    except UsageError as exc:
        print(exc, file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130


def _one_line_warning(message, category, filename, lineno, file=None, line=None):
    """Our own warnings (e.g. a skipped damaged checkpoint) as one line on stderr."""
    print(f"{PROG}: warning: {message}", file=sys.stderr if file is None else file)


# ----------------------------------------------------------------------- train
def _fail(command: str, message: str) -> typing.NoReturn:
    raise UsageError(f"{PROG} {command}: error: {message}")


def _explicit(args: argparse.Namespace) -> dict[str, Any]:
    """The config fields given on the command line (its own options only)."""
    values = {
        "env": args.env,
        "frames": args.frames,
        "num_envs": args.envs,
        "env_backend": args.backend,
        "seed": args.seed,
        "eval_steps": args.eval_steps,
        "checkpoint_every": args.checkpoint_every,
        "logger": args.logger,
        "progress_every": 0 if args.quiet else None,
        "collector": args.collector,
        "workers": args.workers,
        "ray_address": args.ray_address,
    }
    return {k: v for k, v in values.items() if v is not None}


def _overrides(cls: type, pairs: list[str]) -> dict[str, Any]:
    names = {f.name for f in dataclasses.fields(cls)}
    out = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip()
        if not sep:
            _fail("train", f"argument --set: expected KEY=VALUE, got {pair!r}")
        if key not in names:
            _fail(
                "train",
                f"argument --set: {key!r} is not an option of {cls.__name__} "
                f"(options: {', '.join(sorted(names))})",
            )
        if key in _OPTIONS:
            _fail("train", f"argument --set: use {_OPTIONS[key]} for {key!r}")
        try:
            out[key] = parse_field(cls, key, text.strip())
        except ValueError as exc:
            _fail("train", f"argument --set {key}: {exc}, got {text!r}")
    return out


def _option_name(field: str) -> str:
    return _OPTIONS.get(field, f"--set {field}")


def _train(args: argparse.Namespace) -> int:
    if args.extend_from is not None:
        return _extend(args)
    explicit = _explicit(args)
    method = args.method or "maxconddiv"
    env = explicit.get("env", "mountaincar")
    out = args.out
    if out is None:
        out = Path("runs") / f"{env}-{method}-seed{explicit.get('seed', 0)}"
    folder = RunFolder(out)
    if args.resume:
        saved = _saved_config(folder)
        options = {**explicit, **_overrides(type(saved), args.set)}
        address = options.pop("ray_address", saved.ray_address)  # may move
        config = _same_config(saved, args.method, options, out)
        config = dataclasses.replace(config, ray_address=address)
    else:
        options = {**explicit, **_overrides(config_class(env, method), args.set)}
        options.pop("env", None)
        config = default_config(env, method, **options)
    try:
        check(config)
    except ConfigError as exc:
        _fail("train", f"argument {_option_name(exc.field)}: {exc.reason}")
    try:
        if args.resume:
            folder.open_for_resume()
        else:
            folder.check_new()
    except (FileExistsError, FileNotFoundError) as exc:
        _fail("train", f"argument {'--resume' if args.resume else '--out'}: {exc}")
    except OSError as exc:
        _fail("train", f"argument --out: {exc}")
    try:
        metrics = train(config, out, resume=args.resume)
    except (CheckpointVersionError, CheckpointError) as exc:  # before any training
        _fail("train", f"argument --resume: {exc}")
    except CollectorWorkerError as exc:
        print(
            f"{PROG} train: error: {exc} ({PROG} train --out {out} --resume)",
            file=sys.stderr,
        )
        return 1
    except KeyboardInterrupt:
        print(
            f"{PROG} train: interrupted; continue with: {PROG} train --out {out} "
            "--resume",
            file=sys.stderr,
        )
        return 130
    _print_metrics(metrics, folder.path / RunFolder.METRICS)
    return 0


def _extend(args: argparse.Namespace) -> int:
    """``train --extend-from RUN --frames M --out DIR``."""
    others = sorted(set(_explicit(args)) - {"frames"})
    if args.set or args.resume or args.method or others:
        extra = [f"--{k.replace('_', '-')}" for k in others]
        extra += ["--set"] * bool(args.set) + ["--resume"] * bool(args.resume)
        extra += ["--method"] * bool(args.method)
        _fail(
            "train",
            f"argument --extend-from: takes only --frames and --out, not {extra}",
        )
    if args.frames is None or args.out is None:
        _fail("train", "argument --extend-from: needs --frames and --out")
    try:
        metrics = extend(args.extend_from, args.out, args.frames)
    except ConfigError as exc:
        _fail("train", f"argument {_option_name(exc.field)}: {exc.reason}")
    except FileNotFoundError as exc:
        _fail("train", f"argument --extend-from: {exc}")
    except FileExistsError as exc:
        _fail("train", f"argument --out: {exc}")
    except KeyboardInterrupt:
        print(
            f"{PROG} train: interrupted; continue with the same command",
            file=sys.stderr,
        )
        return 130
    _print_metrics(metrics, Path(args.out) / RunFolder.METRICS)
    return 0


def _run_options(
    command: str, args: argparse.Namespace, methods, reserved=()
) -> dict[str, Any]:
    """The run options of ``compare`` / ``sweep``: the budget flags and each
    ``--set KEY=VALUE`` (parsed as the field of a config class that has it)."""
    classes = list(dict.fromkeys(config_class(args.env, m) for m in methods))
    options: dict[str, Any] = {}
    if args.frames is not None:
        options["frames"] = args.frames
    if args.eval_steps is not None:
        options["eval_steps"] = args.eval_steps
    if getattr(args, "eval_every", None) is not None:
        options["checkpoint_every"] = args.eval_every
        options["checkpoint_eval_steps"] = 10_000
    if args.quiet:
        options["progress_every"] = 0
    for pair in args.set:
        key, sep, text = pair.partition("=")
        key = key.strip()
        owners = [c for c in classes if key in {f.name for f in dataclasses.fields(c)}]
        if not sep:
            _fail(command, f"argument --set: expected KEY=VALUE, got {pair!r}")
        if not owners:
            _fail(command, f"argument --set: {key!r} is not an option of any run")
        if key in ("env", "method", "seed", "frames", "eval_steps"):
            _fail(command, f"argument --set: {key!r} has its own option")
        if key in reserved:
            _fail(command, f"argument --set: {key!r} is what {command} varies")
        try:
            options[key] = parse_field(owners[0], key, text.strip())
        except ValueError as exc:
            _fail(command, f"argument --set {key}: {exc}, got {text!r}")
    return options


def _sweep(args: argparse.Namespace) -> int:
    options = _run_options("sweep", args, [args.method], reserved=("sigma", "tau"))
    return _run_experiment(
        "sweep",
        lambda progress: sweep.sweep(
            args.env,
            args.sigmas,
            args.widths,
            args.seeds,
            args.out,
            method=args.method,
            options=options,
            baseline=args.baseline,
            progress=progress,
            summarize_only=args.summarize,
        ),
        Path(args.out) / "sweep.md",
        args.quiet,
    )


def _compare(args: argparse.Namespace) -> int:
    try:
        methods = [compare.parse_method(args.env, label)[0] for label in args.methods]
    except ValueError as exc:
        _fail("compare", f"argument --{exc}")
    options = _run_options("compare", args, methods)
    return _run_experiment(
        "compare",
        lambda progress: compare.compare(
            args.env,
            args.methods,
            args.seeds,
            args.out,
            options=options,
            progress=progress,
            extend_from=args.extend_from,
        ),
        Path(args.out) / "summary.md",
        args.quiet,
    )


def _run_experiment(command: str, run, table: Path, quiet: bool) -> int:
    """Runs ``run(progress)`` (a compare or a sweep), turning bad options into
    one-line errors and an interrupt into exit code 130; prints ``table``."""
    try:
        result = run(None if quiet else print)
    except ConfigError as exc:
        _fail(command, f"argument {_option_name(exc.field)}: {exc.reason}")
    except ValueError as exc:
        _fail(command, str(exc))
    except KeyboardInterrupt:
        print(
            f"{PROG} {command}: interrupted; run the same command again to continue",
            file=sys.stderr,
        )
        return 130
    print(table.read_text(), end="")
    return 0 if result else 1


def _saved_config(folder: RunFolder) -> RunConfig:
    if not (folder.path / RunFolder.CONFIG).is_file():
        _fail("train", f"argument --resume: {folder.path} holds no run to resume")
    try:
        return config_from_dict(folder.read_config())
    except (ValueError, KeyError, TypeError) as exc:
        _fail(
            "train",
            f"argument --resume: {folder.path}/config.json is unreadable: {exc}",
        )


def _same_config(
    saved: RunConfig, method: str | None, options: dict[str, Any], out: Path
) -> RunConfig:
    if method is not None and method != saved.method:
        _fail("train", f"argument --method: the run in {out} is {saved.method!r}")
    for field, value in options.items():
        if getattr(saved, field) != value:
            _fail(
                "train",
                f"argument {_option_name(field)}: {value!r} differs from the run's "
                f"{getattr(saved, field)!r} (config.json); drop it to resume",
            )
    return saved


def _print_metrics(metrics: dict[str, Any], path: Path) -> None:
    shown = ["visited_cells", "visited_pct", "entropy"]
    extras = [
        k
        for k in ("flag_rate", "coverage", "reached_goal", "forward", "backward")
        if k in metrics
    ]
    extras += [k for k in ("xy_distance",) if k in metrics]
    parts = []
    for key in shown + extras:
        value = metrics[key]
        parts.append(
            f"{key} {value:.4g}" if isinstance(value, float) else f"{key} {value}"
        )
    print(f"{metrics.get('env', '')} {metrics.get('method', '')}: " + ", ".join(parts))
    if "frames_per_second" in metrics:
        print(
            f"{metrics['frames']} frames in {metrics['train_seconds']:.1f} s "
            f"({metrics['frames_per_second']:.0f} frames/s), evaluation "
            f"{metrics['eval_seconds']:.1f} s"
        )
    print(f"wrote {path}")


# -------------------------------------------------------------------- evaluate
def _evaluate(args: argparse.Namespace) -> int:
    folder = RunFolder(args.run)
    if not (folder.path / RunFolder.CONFIG).is_file():
        _fail(
            "evaluate", f"argument RUN: {args.run} is not a run folder (no config.json)"
        )
    if args.checkpoint is not None and not args.checkpoint.is_file():
        _fail("evaluate", f"argument --checkpoint: {args.checkpoint} does not exist")
    config = config_from_dict(folder.read_config())
    if config.algorithm != "random" and (
        args.checkpoint is None and folder.latest_policy() is None
    ):
        _fail("evaluate", f"argument RUN: {args.run} holds no checkpoint")
    steps = args.eval_steps or config.eval_steps
    seed = config.seed + EVAL_SEED_OFFSET if args.seed is None else args.seed
    out = args.out or folder.path / "evaluations" / f"seed{seed}-steps{steps}"
    try:
        RunFolder(out).check_writable()
    except OSError as exc:
        _fail("evaluate", f"argument --out: {exc}")
    try:
        metrics, episodes = evaluate_run(
            folder.path,
            checkpoint=args.checkpoint,
            steps=steps,
            seed=seed,
            exploration=args.exploration,
        )
    except CheckpointVersionError as exc:
        named = "RUN" if args.checkpoint is None else "--checkpoint"
        _fail("evaluate", f"argument {named}: {exc}")
    plot_states(config.env, episodes, Path(out) / "states.png")
    plot_kde(config.env, episodes, Path(out) / "states_kde.png")
    save_episodes(episodes, Path(out) / EVAL_STATES)
    result = {
        "run": str(folder.path),
        "checkpoint": str(args.checkpoint or folder.latest_policy() or ""),
        "env": config.env,
        "method": config.method,
        "eval_steps": steps,
        "seed": seed,
        "eval_exploration": args.exploration or config.eval_exploration,
        **{
            k: (v if isinstance(v, (bool, int)) else float(v))
            for k, v in metrics.items()
        },
    }
    write_json(Path(out) / "metrics.json", result)
    _print_metrics(result, Path(out) / "metrics.json")
    return 0


# ------------------------------------------------------------------------ plot
def _plot(args: argparse.Namespace) -> int:
    folders = [RunFolder(path) for path in args.runs]
    for folder in folders:
        if not (folder.path / "logs" / "run" / "scalars").is_dir():
            _fail("plot", f"argument RUN: {folder.path} has no CSV logs")
    out = args.out or folders[0].figures
    name = "learning_curves.png" if len(folders) == 1 else "comparison.png"
    try:
        RunFolder(out).check_writable()
    except OSError as exc:
        _fail("plot", f"argument --out: {exc}")
    path = plot_learning_curves(folders, Path(out) / name)
    print(f"wrote {path}")
    finished = [f for f in folders if f.is_finished()]
    if len(folders) > 1 and len(finished) == len(folders):
        metrics = [f.read_metrics() for f in folders]
        if len({m["env"] for m in metrics}) == 1:
            keys = (
                "visited_cells",
                "entropy",
                *TASK_METRICS[env_facts(metrics[0]["env"]).task],
            )
            width = max(len(f.path.name) for f in folders)
            print(f"{'run':<{width}}  " + "  ".join(f"{k:>13}" for k in keys))
            for f, m in zip(folders, metrics, strict=True):
                cells = "  ".join(f"{_cell(m.get(k)):>13}" for k in keys)
                print(f"{f.path.name:<{width}}  {cells}")
            side = plot_side_by_side(folders, Path(out) / "side_by_side.png")
            print(f"wrote {side}")
    return 0


def _cell(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.3g}"
    return str(value)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
