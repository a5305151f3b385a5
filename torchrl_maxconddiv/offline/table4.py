"""``maxconddiv table4``: the paper's Table 4 protocol, collect -> offline -> online.

For every env: the online reference
(:func:`~torchrl_maxconddiv.offline.online.run_online`, seed 0, and the random
policy's score), then for every method and seed a
dataset (:func:`~torchrl_maxconddiv.offline.collect.collect`) and each offline
algorithm on it (:func:`~torchrl_maxconddiv.offline.run.run_offline`), the
score normalised as ``(score - random) / (online - random)``. The folder::

    OUT/<env>/online/                       the reference run
    OUT/<env>/<method>-seed<S>/dataset/     the dataset
    OUT/<env>/<method>-seed<S>/<algo>/      the offline run
    OUT/table4.{json,csv,md}                the table

A method may be a variant, ``METHOD:KEY=VALUE[:KEY=VALUE...]`` (the explorer
with those config fields, as in ``compare``; its folders write ``+`` for
``:``), e.g. ``maxconddiv:split=newest``.

Run it again to continue: finished parts are read back, an interrupted
collection or offline run resumes. The table gives per env, algorithm and
method the mean normalised final score over seeds with a percentile
bootstrap 95 % interval
(:func:`~torchrl_maxconddiv.experiments.compare.bootstrap_interval`), and the
paper's number (:data:`PAPER_TABLE4`, CQL) beside it.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from torchrl_maxconddiv.envs import ENV_NAMES, env_facts
from torchrl_maxconddiv.experiments.compare import (
    bootstrap_interval,
    parse_method,
    run_name,
)
from torchrl_maxconddiv.offline.collect import collect
from torchrl_maxconddiv.offline.dataset import (
    DatasetError,
    goal_transitions,
    optimal_task_return,
    read_metadata,
)
from torchrl_maxconddiv.offline.learners import (
    ALGOS,
    OfflineConfig,
    legacy_loss_function,
)
from torchrl_maxconddiv.offline.online import OnlineConfig, run_online
from torchrl_maxconddiv.offline.run import normalized, run_offline
from torchrl_maxconddiv.trainers.config import ConfigError
from torchrl_maxconddiv.trainers.run_folder import atomic_write, write_json

__all__ = ["PAPER_TABLE4", "summarize_table4", "table4"]

#: The paper's Table 4 (CQL on each explorer's data, normalised by online
#: SAC): env -> method -> score.
PAPER_TABLE4: dict[str, dict[str, float]] = {
    "mountaincar": {
        "random": 0.0,
        "icm": 0.454,
        "rnd": 0.548,
        "rise": 0.575,
        "msee": 0.521,
        "maxconddiv": 0.587,
    },
    "maze": {
        "random": 0.0,
        "icm": 0.634,
        "rnd": 0.701,
        "rise": 0.712,
        "msee": 0.765,
        "maxconddiv": 0.681,
    },
    "hopper": {
        "random": 0.091,
        "icm": 0.178,
        "rnd": 0.330,
        "rise": 0.117,
        "msee": 0.622,
        "maxconddiv": 0.812,
    },
    "halfcheetah": {
        "random": 0.375,
        "icm": 0.185,
        "rnd": 0.322,
        "rise": 0.239,
        "msee": 0.259,
        "maxconddiv": 0.262,
    },
    "ant": {
        "random": 0.032,
        "icm": 0.094,
        "rnd": 0.161,
        "rise": 0.133,
        "msee": 0.237,
        "maxconddiv": 0.194,
    },
}


def _check(envs, methods, seeds, algos) -> None:
    for name, values, choices in (
        ("envs", envs, ENV_NAMES),
        ("algos", algos, ALGOS),
    ):
        if not values:
            raise ConfigError(name, "must name at least one.")
        for value in values:
            if value not in choices:
                raise ConfigError(
                    name, f"must be among {', '.join(choices)}, got {value!r}."
                )
    if not methods:
        raise ConfigError("methods", "must name at least one.")
    if len(set(methods)) != len(methods):
        raise ConfigError("methods", f"names one twice: {list(methods)!r}.")
    for env in envs:
        for label in methods:
            _variant(env, label)
    if not seeds or any(not isinstance(s, int) or s < 0 for s in seeds):
        raise ConfigError("seeds", f"must be integers >= 0, got {list(seeds)!r}.")


def _variant(env: str, label: str) -> tuple[str, dict[str, Any]]:
    """``(method, explorer options)`` of a method label: a method of
    :data:`~torchrl_maxconddiv.trainers.METHODS` or a variant of one,
    ``METHOD:KEY=VALUE[:KEY=VALUE...]``
    (:func:`~torchrl_maxconddiv.experiments.compare.parse_method`), e.g.
    ``maxconddiv:split=newest``; a bad label is a :class:`ConfigError`
    naming ``methods``."""
    try:
        return parse_method(env, label)
    except ValueError as exc:
        reason = str(exc).removeprefix("methods: ")
        raise ConfigError("methods", reason) from None


def table4(
    envs: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    out: str | os.PathLike,
    *,
    frames: int,
    steps: int,
    algos: Sequence[str] = ("cql",),
    online_frames: int | None = None,
    collect_options: Mapping[str, Any] | None = None,
    offline_options: Mapping[str, Any] | None = None,
    online_options: Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    """Runs (or continues) the whole protocol into ``out``; returns the table.

    ``frames``: each dataset's size; ``steps``: each offline run's gradient
    steps; ``online_frames``: the online reference's budget (default
    ``frames``). The options dicts go to the explorer's config, the
    :class:`~torchrl_maxconddiv.offline.learners.OfflineConfig` and the
    :class:`~torchrl_maxconddiv.offline.online.OnlineConfig`. ``td3bc`` is
    skipped on the discrete envs.
    """
    _check(envs, methods, seeds, algos)
    out = Path(out)
    say = progress or (lambda _: None)
    for env in envs:
        online_cfg = OnlineConfig(
            env=env,
            frames=online_frames or frames,
            **{
                "init_random_frames": min(5_000, (online_frames or frames) // 2),
                **dict(online_options or {}),
            },
        )
        say(f"{env}: online reference")
        online = run_online(online_cfg, out / env / "online", progress=progress)
        reference = _reference(online)
        for label in methods:
            method, overrides = _variant(env, label)
            for seed in seeds:
                folder = out / env / run_name(label, seed)
                dataset = folder / "dataset"
                if _is_dataset(dataset):
                    _check_env_options(
                        dataset, {**dict(collect_options or {}), **overrides}
                    )
                else:
                    say(f"{env}: collect {label} seed {seed}")
                    collect(
                        env,
                        method,
                        frames,
                        dataset,
                        seed=seed,
                        options={**dict(collect_options or {}), **overrides},
                    )
                for algo in _algos_for(env, algos):
                    say(f"{env}: {algo} on {label} seed {seed}")
                    config = OfflineConfig(
                        algo=algo, steps=steps, seed=seed, **dict(offline_options or {})
                    )
                    run_offline(
                        dataset,
                        config,
                        folder / algo,
                        reference=reference,
                        progress=progress,
                    )
    return summarize_table4(out, envs, methods, seeds, algos)


def _reference(online: Mapping[str, Any]) -> dict[str, float]:
    """The scores an online run's ``metrics.json`` normalises by."""
    return {"online": online["score"], "random": online["random_score"]}


def _algos_for(env: str, algos: Sequence[str]) -> list[str]:
    discrete = env_facts(env).discrete
    return [a for a in algos if not (a == "td3bc" and discrete)]


def _is_dataset(folder: Path) -> bool:
    try:
        read_metadata(folder)
    except DatasetError:
        return False
    return True


def _check_env_options(dataset: Path, options: Mapping[str, Any]) -> None:
    """A dataset already in ``out`` must come from the env asked for (a
    dataset written before the key was recorded ran without termination)."""
    wanted = bool(options.get("terminate_when_unhealthy", False))
    held = bool(read_metadata(dataset).get("terminate_when_unhealthy", False))
    if held != wanted:
        raise FileExistsError(
            f"{dataset} was collected with terminate_when_unhealthy={held}, this "
            f"table asks for {wanted}: use another --out."
        )


def _read_json(path: Path) -> dict[str, Any]:
    return json.loads(path.read_text())


def _loss_functions(runs: Sequence[Path], algo: str, env: str) -> str:
    """The TD loss of offline runs, ``"/"``-joined if they differ (a run
    saved before the option: the loss its code used; ``"?"``: a run folder
    without its ``config.json``)."""
    names = []
    for run in runs:
        if not (run / "config.json").is_file():  # metrics alone: unknown
            name = "?"
        else:
            offline = _read_json(run / "config.json")["offline"]
            name = offline.get("loss_function") or legacy_loss_function(
                algo, env_facts(env).discrete
            )
        if name not in names:
            names.append(name)
    return "/".join(names)


def summarize_table4(
    out: str | os.PathLike,
    envs: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    algos: Sequence[str] = ("cql",),
    finished_only: bool = False,
) -> dict[str, Any]:
    """Reads the finished runs of ``out`` and writes ``table4.{json,csv,md}``.

    ``finished_only``: a table of what has finished so far (a protocol still
    running): each row over the seeds whose offline run has its
    ``metrics.json`` (listed in the row's ``seeds``), rows and envs with none
    left out; otherwise every run must be there. ``complete`` in the table:
    every run asked for is there (the page then says nothing of a protocol
    still running, ``finished_only`` or not). Every score is normalised by
    the online run in ``out/<env>/online`` as it is now, from the runs' raw
    scores: a reference trained again (a longer budget) re-scores the finished
    runs without training them again.
    """
    out = Path(out)
    if not out.is_dir():
        raise ConfigError("out", f"{out} is not a folder of table4 runs.")
    rows, complete = [], True
    for env in envs:
        online_metrics = out / env / "online" / "metrics.json"
        if finished_only and not online_metrics.is_file():
            complete = False
            continue
        online = _read_json(online_metrics)
        random = online["random_score"]
        reference = _reference(online)
        optimal = optimal_task_return(env)
        for algo in _algos_for(env, algos):
            for method in methods:
                paths = {
                    s: out / env / run_name(method, s) / algo / "metrics.json"
                    for s in seeds
                }
                done = [s for s, p in paths.items() if p.is_file() or not finished_only]
                complete = complete and len(done) == len(paths)
                if not done:
                    continue
                runs = [_read_json(paths[s]) for s in done]
                raw = [r["score"] for r in runs]
                # by the online run in ``out`` now, whatever reference a run
                # was first scored against (one trained longer since, say)
                scores = [normalized(score, reference) for score in raw]
                mean, low, high = _mean_interval(scores)
                by_optimal = (
                    [
                        normalized(score, {"online": optimal, "random": random})
                        for score in raw
                    ]
                    if optimal is not None
                    else None
                )
                opt_mean, opt_low, opt_high = (
                    (None,) * 3 if by_optimal is None else _mean_interval(by_optimal)
                )
                rows.append(
                    {
                        "env": env,
                        "algo": algo,
                        "method": method,
                        "seeds": done,
                        "normalized_scores": scores,
                        "raw_scores": raw,
                        "mean": mean,
                        "ci_low": low,
                        "ci_high": high,
                        "optimal_normalized_scores": by_optimal,
                        "optimal_mean": opt_mean,
                        "optimal_ci_low": opt_low,
                        "optimal_ci_high": opt_high,
                        "paper": PAPER_TABLE4.get(env, {}).get(method)
                        if algo == "cql"
                        else None,
                        "online_score": online["score"],
                        "random_score": random,
                        "optimal_score": optimal,
                        "online_budget": online["budget"],
                        "dataset_frames": runs[0]["dataset_frames"],
                        "goal_transitions": [
                            _goal_transitions(out / env / run_name(method, s))
                            for s in done
                        ],
                        "offline_steps": runs[0]["steps"],
                        "loss_function": _loss_functions(
                            [paths[s].parent for s in done], algo, env
                        ),
                    }
                )
    table = {"rows": rows, "finished_only": finished_only, "complete": complete}
    write_json(out / "table4.json", table)
    _write(out / "table4.csv", _csv(rows))
    _write(out / "table4.md", _markdown(rows, running=not complete))
    return table


def _goal_transitions(folder: Path) -> int | None:
    """:func:`goal_transitions` of ``folder``'s dataset; ``None`` without one
    (a table of runs written by hand)."""
    dataset = folder / "dataset"
    return goal_transitions(dataset) if _is_dataset(dataset) else None


def _mean_interval(scores: Sequence[float | None]) -> tuple[float, float, float]:
    """The mean of the finite ``scores`` and its bootstrap 95 % interval
    (``nan`` for none)."""
    finite = [s for s in scores if s is not None and math.isfinite(s)]
    if not finite:
        return math.nan, math.nan, math.nan
    low, high = bootstrap_interval(finite)
    return sum(finite) / len(finite), low, high


def _write(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


_CSV_KEYS = (
    "env",
    "algo",
    "method",
    "mean",
    "ci_low",
    "ci_high",
    "paper",
    "optimal_mean",
    "optimal_ci_low",
    "optimal_ci_high",
    "loss_function",
    "online_score",
    "random_score",
    "optimal_score",
    "dataset_frames",
    "offline_steps",
)


def _csv(rows: list[dict[str, Any]]) -> str:
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=_CSV_KEYS, extrasaction="ignore")
    writer.writeheader()
    writer.writerows(rows)
    return buffer.getvalue()


def _fmt(value: float | None) -> str:
    if value is None:
        return "–"
    return "nan" if not math.isfinite(value) else f"{value:.3f}"


def _markdown(rows: list[dict[str, Any]], running: bool = False) -> str:
    lines = [
        "# Table 4 (ExORL protocol)",
        "",
        "Normalised final score `(score - random) / (online - random)`: mean "
        "over seeds [bootstrap 95 % interval]; the paper's CQL number beside it. "
        "On the grid worlds also `(score - random) / (optimal - random)`, "
        "`optimal` the exact best return (a shortest path, then staying on the "
        "goal); `nan` where the reference scores no better than random. The last "
        "column: per seed, the dataset's transitions that reach the goal (the "
        "maze's goal cell, MountainCar's flag).",
        "",
        *(
            [
                "The runs finished so far (the protocol is still running): each "
                "row over the seeds listed.",
                "",
            ]
            if running
            else []
        ),
        "| env | algo | method | ours | paper | ours / optimal | seeds | TD loss "
        "| online | random | optimal | frames | steps "
        "| goal transitions in the data |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        ours = f"{_fmt(r['mean'])} [{_fmt(r['ci_low'])}, {_fmt(r['ci_high'])}]"
        by_optimal = (
            f"{_fmt(r['optimal_mean'])} [{_fmt(r['optimal_ci_low'])}, "
            f"{_fmt(r['optimal_ci_high'])}]"
            if r["optimal_score"] is not None
            else "–"
        )
        optimal = "–" if r["optimal_score"] is None else f"{r['optimal_score']:.4g}"
        goals = " / ".join("–" if g is None else str(g) for g in r["goal_transitions"])
        lines.append(
            f"| {r['env']} | {r['algo']} | {r['method']} | {ours} | "
            f"{_fmt(r['paper'])} | {by_optimal} | {','.join(map(str, r['seeds']))} | "
            f"{r['loss_function']} | {r['online_score']:.4g} | "
            f"{r['random_score']:.4g} | {optimal} | "
            f"{r['dataset_frames']} | {r['offline_steps']} | {goals} |"
        )
    budgets = sorted({f"{r['env']}: {r['online_budget']}" for r in rows})
    lines += ["", "Online reference budgets:", ""]
    lines += [f"- {b}" for b in budgets]
    return "\n".join(lines) + "\n"
