"""The ``collect``, ``export-minari``, ``offline``, ``online`` and ``table4``
commands of ``maxconddiv``.

:func:`add_commands` adds their parsers to the main parser's subparsers;
:data:`COMMANDS` maps each name to its handler, which returns the exit code:
0, 1 (a run that finished without a table), 2 (bad input: one line on stderr
naming the argument, ``maxconddiv <command>: error: ...``) or 130 (interrupted).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from torchrl_maxconddiv.envs import ENV_NAMES
from torchrl_maxconddiv.offline.collect import collect, collect_with_policy
from torchrl_maxconddiv.offline.dataset import DatasetError
from torchrl_maxconddiv.offline.learners import ALGOS, LOSS_FUNCTIONS, OfflineConfig
from torchrl_maxconddiv.offline.minari_export import export_minari
from torchrl_maxconddiv.offline.online import OnlineConfig, run_online
from torchrl_maxconddiv.offline.run import run_offline
from torchrl_maxconddiv.offline.table4 import summarize_table4, table4
from torchrl_maxconddiv.trainers.config import METHODS, ConfigError, parse_field

__all__ = ["COMMANDS", "add_commands"]

PROG = "maxconddiv"

# Command-line name of each config field that has its own option.
_OPTIONS = {
    "env": "--env",
    "method": "--method",
    "frames": "--frames",
    "seed": "--seed",
    "algo": "--algo",
    "steps": "--steps",
    "eval_episodes": "--eval-episodes",
    "batch_size": "--batch-size",
    "envs": "--envs",
    "methods": "--methods",
    "seeds": "--seeds",
    "algos": "--algos",
    "num_envs": "--num-envs",
}


def _positive(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {value}")
    return value


def _names(choices):
    def parse(text: str) -> list[str]:
        names = [n.strip() for n in text.split(",") if n.strip()]
        bad = [n for n in names if n not in choices]
        if bad or not names:
            raise argparse.ArgumentTypeError(
                f"must be comma-separated names among {', '.join(choices)}, "
                f"got {text!r}"
            )
        return names

    return parse


def _labels(text: str) -> list[str]:
    """Comma-separated method labels (checked by ``table4`` itself)."""
    labels = [n.strip() for n in text.split(",") if n.strip()]
    if not labels:
        raise argparse.ArgumentTypeError(f"must name at least one method, got {text!r}")
    return labels


def _seeds(text: str) -> list[int]:
    try:
        seeds = [_seed(s) for s in text.split(",") if s.strip()]
    except argparse.ArgumentTypeError:
        seeds = []
    if not seeds:
        raise argparse.ArgumentTypeError(
            f"must be comma-separated integers >= 0, got {text!r}"
        )
    return seeds


def _add_loss_function(parser: argparse.ArgumentParser, of: str) -> None:
    parser.add_argument(
        "--loss-function",
        choices=LOSS_FUNCTIONS,
        default="l2",
        help=f"the TD loss of {of} (default l2, as TorchRL's sota scripts; "
        "smooth_l1: TorchRL's loss classes' default)",
    )


def add_commands(commands: Any) -> None:
    """Adds ``collect``, ``export-minari``, ``offline``, ``online`` and
    ``table4`` to ``commands``."""
    c = commands.add_parser(
        "collect",
        help="an explorer's every transition as a dataset (offline RL)",
        description="Train --method's explorer on --env for --frames frames (or "
        "run the policy of a trained run, --policy) and store every transition "
        "with the task reward as a dataset folder (docs/offline.md). Run it "
        "again to continue an interrupted collection.",
    )
    c.add_argument("--env", choices=ENV_NAMES, required=True)
    c.add_argument("--method", choices=METHODS, default=None)
    c.add_argument("--frames", type=_positive, required=True, metavar="N")
    c.add_argument("--out", type=Path, required=True, metavar="DIR")
    c.add_argument("--seed", type=_seed, default=0, metavar="S")
    c.add_argument(
        "--num-envs", type=_positive, default=None, metavar="K", help="sub-envs"
    )
    c.add_argument(
        "--policy",
        type=Path,
        default=None,
        metavar="RUN",
        help="collect with this run's trained policy instead of training",
    )

    m = commands.add_parser(
        "export-minari",
        help="a dataset as a Minari dataset (MinariExperienceReplay reads it)",
        description="Write --dataset as the Minari dataset --dataset-id under "
        "--root (read it back with MINARI_DATASETS_PATH=ROOT: "
        "minari.load_dataset(ID), or TorchRL's MinariExperienceReplay(ID, "
        "batch_size, load_from_local_minari=True)); docs/offline.md.",
    )
    m.add_argument("--dataset", type=Path, required=True, metavar="DIR")
    m.add_argument("--root", type=Path, required=True, metavar="ROOT")
    m.add_argument(
        "--dataset-id",
        default=None,
        metavar="ID",
        help="Minari's name-v<version> (default <env>-<method>-seed<seed>-v0)",
    )
    m.add_argument("--overwrite", action="store_true")

    o = commands.add_parser(
        "offline",
        help="train CQL, IQL or TD3+BC on a dataset, scored on the real env",
        description="Train --algo on --dataset's task reward for --steps "
        "gradient steps, evaluating every steps/10 on the real env; writes "
        "metrics.json (final and best score, normalised with --reference).",
    )
    o.add_argument("--dataset", type=Path, required=True, metavar="DIR")
    o.add_argument("--algo", choices=ALGOS, default="cql")
    o.add_argument("--steps", type=_positive, required=True, metavar="K")
    o.add_argument("--out", type=Path, required=True, metavar="DIR")
    o.add_argument("--seed", type=_seed, default=0, metavar="S")
    o.add_argument("--batch-size", type=_positive, default=None, metavar="B")
    o.add_argument("--eval-episodes", type=_positive, default=None, metavar="E")
    _add_loss_function(o, "the Q and value networks")
    o.add_argument(
        "--reference",
        type=Path,
        default=None,
        metavar="RUN",
        help="an online run folder: normalise by its score and random_score",
    )

    n = commands.add_parser(
        "online",
        help="the online reference agent on the task reward (SAC or DQN)",
        description="Train SAC (MuJoCo) or DQN (discrete envs) on --env's task "
        "reward for --frames env steps; metrics.json holds its score, the random "
        "policy's and the budget.",
    )
    n.add_argument("--env", choices=ENV_NAMES, required=True)
    n.add_argument("--algo", choices=("sac", "dqn"), default=None)
    n.add_argument("--frames", type=_positive, required=True, metavar="N")
    n.add_argument("--out", type=Path, required=True, metavar="DIR")
    n.add_argument("--seed", type=_seed, default=0, metavar="S")
    n.add_argument("--eval-episodes", type=_positive, default=None, metavar="E")
    _add_loss_function(n, "the Q and value networks")
    n.add_argument(
        "--terminate-when-unhealthy",
        action="store_true",
        help="MuJoCo: a fall ends the episode (the standard task), in training "
        "and evaluation",
    )
    n.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="any other OnlineConfig field, e.g. --set init_random_frames=25000 "
        "--set lr=1e-3 (repeatable)",
    )

    t = commands.add_parser(
        "table4",
        help="the paper's Table 4: collect, offline, online; resumable",
        description="For every --envs: the online reference, then per --methods "
        "and --seeds a dataset of --frames and each --algos on it for --steps; "
        "writes DIR/table4.{json,csv,md} (mean normalised score over seeds, "
        "bootstrap 95 % interval, the paper's number beside it). Run it again "
        "to continue.",
    )
    t.add_argument("--envs", type=_names(ENV_NAMES), required=True, metavar="E,..")
    t.add_argument(
        "--methods",
        type=_labels,
        required=True,
        metavar="M,..",
        help="methods, or variants METHOD:KEY=VALUE[:KEY=VALUE...] "
        "(e.g. maxconddiv:split=newest)",
    )
    t.add_argument("--seeds", type=_seeds, default=[0, 1, 2], metavar="S,..")
    t.add_argument("--frames", type=_positive, required=True, metavar="N")
    t.add_argument("--steps", type=_positive, required=True, metavar="K")
    t.add_argument("--algos", type=_names(ALGOS), default=["cql"], metavar="A,..")
    t.add_argument(
        "--online-frames",
        type=_positive,
        default=None,
        metavar="N",
        help="the online reference's budget (default --frames)",
    )
    t.add_argument("--eval-episodes", type=_positive, default=None, metavar="E")
    _add_loss_function(t, "the offline learners and the online reference")
    t.add_argument(
        "--small",
        action="store_true",
        help="small networks and quick evaluations (a smoke run)",
    )
    t.add_argument(
        "--terminate-when-unhealthy",
        action="store_true",
        help="MuJoCo: a fall ends the episode (the standard task), in the "
        "explorers' runs, the online reference and every evaluation",
    )
    t.add_argument("--out", type=Path, required=True, metavar="DIR")
    t.add_argument("--quiet", action="store_true")
    t.add_argument(
        "--summarize",
        action="store_true",
        help="run nothing: write the table of the runs finished so far "
        "(each row over its finished seeds)",
    )


def _handle(command: str, run: Callable[[], int]) -> int:
    """Runs ``run``; bad input -> one line on stderr and exit code 2."""
    try:
        return run()
    except ConfigError as exc:
        return _error(command, f"argument {_option(exc.field, command)}: {exc.reason}")
    except (DatasetError, FileExistsError, FileNotFoundError, ValueError) as exc:
        return _error(command, str(exc).splitlines()[0])
    except KeyboardInterrupt:
        print(
            f"{PROG} {command}: interrupted; run the same command again to continue",
            file=sys.stderr,
        )
        return 130


def _option(field: str, command: str = "") -> str:
    """The flag a config field is given by (``online``: ``--set FIELD`` for
    the fields without one)."""
    if command == "online" and field in _ONLINE_FIELDS:
        return _ONLINE_FLAGS.get(field, f"--set {field}")
    return _OPTIONS.get(field, field)


def _error(command: str, message: str) -> int:
    print(f"{PROG} {command}: error: {message}", file=sys.stderr)
    return 2


def _collect(args: argparse.Namespace) -> int:
    def run() -> int:
        if args.policy is not None:
            if args.method is not None or args.num_envs is not None:
                raise ConfigError("--policy", "takes the run's method and envs.")
            meta = collect_with_policy(
                args.policy, args.frames, args.out, seed=args.seed
            )
        else:
            options = {}
            if args.num_envs is not None:
                options["num_envs"] = args.num_envs
            meta = collect(
                args.env,
                args.method or "maxconddiv",
                args.frames,
                args.out,
                seed=args.seed,
                options=options,
            )
        print(
            f"{meta['env']} {meta['method']}: {meta['transitions']} transitions, "
            f"{meta['episodes']} episodes; wrote {args.out}"
        )
        return 0

    return _handle("collect", run)


def _export_minari(args: argparse.Namespace) -> int:
    def run() -> int:
        folder = export_minari(
            args.dataset,
            args.root,
            dataset_id=args.dataset_id,
            overwrite=args.overwrite,
        )
        print(f"wrote {folder} (Minari dataset {folder.relative_to(args.root)})")
        return 0

    return _handle("export-minari", run)


def _offline(args: argparse.Namespace) -> int:
    def run() -> int:
        options: dict[str, Any] = {"loss_function": args.loss_function}
        if args.batch_size is not None:
            options["batch_size"] = args.batch_size
        if args.eval_episodes is not None:
            options["eval_episodes"] = args.eval_episodes
        config = OfflineConfig(
            algo=args.algo, steps=args.steps, seed=args.seed, **options
        )
        reference = None
        if args.reference is not None:
            path = args.reference / "metrics.json"
            if not path.is_file():
                raise ConfigError("--reference", f"{path} does not exist.")
            online = json.loads(path.read_text())
            reference = {"online": online["score"], "random": online["random_score"]}
        m = run_offline(args.dataset, config, args.out, reference=reference)
        line = f"{m['env']} {m['method']} {m['algo']}: score {m['score']:.4g}"
        line += f", best {m['best_score']:.4g}"
        if m["normalized_score"] is not None:
            line += f", normalised {m['normalized_score']:.3f}"
        print(line)
        print(f"wrote {args.out / 'metrics.json'}")
        return 0

    return _handle("offline", run)


#: The OnlineConfig fields ``online`` has a flag of its own for.
_ONLINE_FLAGS = {
    "env": "--env",
    "algo": "--algo",
    "frames": "--frames",
    "seed": "--seed",
    "eval_episodes": "--eval-episodes",
    "loss_function": "--loss-function",
    "terminate_when_unhealthy": "--terminate-when-unhealthy",
}


_ONLINE_FIELDS = frozenset(f.name for f in dataclasses.fields(OnlineConfig))


def _online_overrides(pairs: list[str]) -> dict[str, Any]:
    """``online --set KEY=VALUE`` pairs as OnlineConfig fields; a bad pair
    raises :class:`ConfigError` naming ``--set`` and the key."""
    names = sorted(_ONLINE_FIELDS)
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        key = key.strip()
        if not sep:
            raise ConfigError("--set", f"expected KEY=VALUE, got {pair!r}")
        if key not in names:
            raise ConfigError(
                "--set",
                f"{key!r} is not an option of OnlineConfig (options: "
                f"{', '.join(n for n in names if n not in _ONLINE_FLAGS)})",
            )
        if key in _ONLINE_FLAGS:
            raise ConfigError("--set", f"use {_ONLINE_FLAGS[key]} for {key!r}")
        try:
            out[key] = parse_field(OnlineConfig, key, text.strip())
        except ValueError as exc:
            raise ConfigError("--set", f"{key}: {exc}, got {text!r}") from None
    return out


def _online(args: argparse.Namespace) -> int:
    def run() -> int:
        options: dict[str, Any] = {"loss_function": args.loss_function}
        if args.eval_episodes is not None:
            options["eval_episodes"] = args.eval_episodes
        if args.terminate_when_unhealthy:
            options["terminate_when_unhealthy"] = True
        options = {
            "init_random_frames": min(5_000, args.frames // 2),
            **options,
            **_online_overrides(args.set),
        }
        config = OnlineConfig(
            env=args.env, algo=args.algo, frames=args.frames, seed=args.seed, **options
        )
        m = run_online(config, args.out)
        print(
            f"{m['env']} {m['algo']}: score {m['score']:.4g}, random "
            f"{m['random_score']:.4g} ({m['budget']})"
        )
        print(f"wrote {args.out / 'metrics.json'}")
        return 0

    return _handle("online", run)


_SMALL = {"hidden": (32,), "batch_size": 64}


def _table4(args: argparse.Namespace) -> int:
    def run() -> int:
        offline: dict[str, Any] = dict(_SMALL) if args.small else {}
        online: dict[str, Any] = dict(_SMALL) if args.small else {}
        collect_options: dict[str, Any] = {}
        if args.small:
            collect_options = {"eval_steps": 100, "checkpoint_eval_steps": 0}
        if args.eval_episodes is not None:
            offline["eval_episodes"] = online["eval_episodes"] = args.eval_episodes
        offline["loss_function"] = online["loss_function"] = args.loss_function
        if args.quiet:
            collect_options["progress_every"] = 0
        if args.terminate_when_unhealthy:
            collect_options["terminate_when_unhealthy"] = True
            online["terminate_when_unhealthy"] = True
        if args.summarize:
            summarize_table4(
                args.out,
                args.envs,
                args.methods,
                args.seeds,
                args.algos,
                finished_only=True,
            )
            print((args.out / "table4.md").read_text(), end="")
            return 0
        table4(
            args.envs,
            args.methods,
            args.seeds,
            args.out,
            frames=args.frames,
            steps=args.steps,
            algos=args.algos,
            online_frames=args.online_frames,
            collect_options=collect_options,
            offline_options=offline,
            online_options=online,
            progress=None if args.quiet else print,
        )
        print((args.out / "table4.md").read_text(), end="")
        return 0

    return _handle("table4", run)


#: Command name -> handler ``(args) -> exit code``.
COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "collect": _collect,
    "export-minari": _export_minari,
    "offline": _offline,
    "online": _online,
    "table4": _table4,
}
