"""``maxconddiv compare``: every method at every seed on one env, resumable, and
a summary with bootstrap confidence intervals.

Each (method, seed) is one run of :func:`~torchrl_maxconddiv.trainers.train`
in ``<out>/runs/<method>-seed<seed>``, with the same options for every method
(``default_config(env, method, seed=seed, **options)``: DQN on the discrete
envs, PPO on MuJoCo, the random baseline for ``"random"``, which takes only
the options it has: not the learner's). Calling
:func:`compare` again continues where it stopped: finished runs are read, an
unfinished run resumes from its newest checkpoint that loads, one killed
before its first checkpoint starts again. Then :func:`summarize` writes
``summary.json``, ``summary.csv`` and ``summary.md``: per method and metric,
the mean over seeds with a percentile bootstrap 95 % interval (the seeds
resampled with replacement; one env, so the stratified bootstrap of rliable
is this plain one), and, when ``"random"`` is among the methods,
each method's difference of means to it with its interval; and two figures,
``curves.png`` (visited cells over training, mean and range over seeds) and
``visits.png`` (each method's evaluation states on the env's grid).

Examples:
    >>> import tempfile
    >>> with tempfile.TemporaryDirectory() as out:
    ...     summary = compare(
    ...         "maze", ["maxconddiv", "random"], [0], out,
    ...         options=dict(frames=100, num_envs=2, frames_per_batch=50,
    ...                      init_random_frames=50, eval_steps=50,
    ...                      checkpoint_eval_steps=0, progress_every=0),
    ...         progress=None,
    ...     )
    >>> sorted(summary["methods"])
    ['maxconddiv', 'random']
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import shutil
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from torchrl_maxconddiv.envs import env_facts
from torchrl_maxconddiv.evaluation import TASK_METRICS
from torchrl_maxconddiv.trainers import (
    METHODS,
    MIXTURE_METHODS,
    ConfigError,
    RunFolder,
    config_class,
    config_from_dict,
    default_config,
    extend,
    train,
)
from torchrl_maxconddiv.trainers.config import parse_field
from torchrl_maxconddiv.trainers.logs import read_scalars
from torchrl_maxconddiv.trainers.plots import plot_method_curves, plot_method_visits
from torchrl_maxconddiv.trainers.run_folder import (
    EVAL_STATES,
    atomic_write,
    load_episodes,
)

__all__ = ["METRICS", "bootstrap_interval", "compare", "parse_method", "summarize"]

#: Metrics summarised for every env, then each task's own.
METRICS = (
    "visited_cells",
    "visited_pct",
    "entropy",
    "train_visited_cells",
    "train_episodes",
    "us_per_frame",
    "reward_nonfinite_count",
    "kernel_share",
)


def run_name(method: str, seed: int) -> str:
    """The folder name of ``method``'s run (a method or a variant label, see
    :func:`parse_method`) at ``seed``: ``<label>-seed<seed>``, the label's
    ``:`` written ``+`` (``maxconddiv+split=newest-seed0``)."""
    return f"{method.replace(':', '+')}-seed{seed}"


def run_folder(out: str | os.PathLike, method: str, seed: int) -> Path:
    """Where ``compare`` puts the run of ``method`` at ``seed``:
    ``runs/<run_name(method, seed)>``."""
    return Path(out) / "runs" / run_name(method, seed)


def parse_method(env: str, label: str) -> tuple[str, dict[str, Any]]:
    """The method and the options of a ``compare`` method label.

    A label is a method name (:data:`~torchrl_maxconddiv.trainers.METHODS`)
    or a variant of one, ``METHOD:KEY=VALUE[:KEY=VALUE...]``: the method with
    those config fields (parsed as the field's type, as ``--set`` does) over
    the comparison's options, so that one folder can hold, say, both splits
    of MaxCondDiv beside the baselines (``maxconddiv:split=newest``).

    Raises ``ValueError`` naming the label, the unknown method (with the
    choices) or the field.
    """
    method, *pairs = label.split(":")
    if method not in METHODS:
        raise ValueError(
            f"methods: {label!r}: unknown method {method!r}; choose from "
            f"{', '.join(METHODS)}."
        )
    cls = config_class(env, method)
    names = {f.name for f in dataclasses.fields(cls)}
    overrides: dict[str, Any] = {}
    for pair in pairs:
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise ValueError(f"methods: {label!r}: expected KEY=VALUE, got {pair!r}.")
        if key in ("env", "method", "seed"):
            raise ValueError(f"methods: {label!r}: {key!r} is set by compare itself.")
        if key not in names:
            raise ValueError(
                f"methods: {label!r}: {key!r} is not an option of {method!r} on {env}."
            )
        if key in overrides:
            raise ValueError(f"methods: {label!r}: {key!r} is given twice.")
        try:
            overrides[key] = parse_field(cls, key, text)
        except ValueError as exc:
            message = f"methods: {label!r}: {key} {exc}, got {text!r}."
            raise ValueError(message) from None
    return method, overrides


#: Options that do not change what a run computes.
_NOT_CHECKED = ("progress_every",)


def _as_json(value: Any) -> Any:
    return json.loads(json.dumps(value))


def _check_same_run(folder: Path, config: Any, keys: Sequence[str]) -> None:
    """Raises ``ValueError`` if the run in ``folder`` (finished, or with a
    checkpoint to resume from) has another value than ``config`` for one of
    ``keys`` (the options the comparison sets): a run of another budget or
    variant is never mixed in."""
    saved = RunFolder(folder).read_config().get("config", {})
    for key in keys:
        if key in _NOT_CHECKED:
            continue
        wanted = _as_json(getattr(config, key))
        if key in saved and saved[key] != wanted:
            raise ValueError(
                f"{folder}: the run there has {key}={saved[key]!r}, this comparison "
                f"{wanted!r}; use another --out or remove the run."
            )


def _extendable(
    root: str | os.PathLike | None, label: str, seed: int, config: Any
) -> Path | None:
    """The finished run of ``root`` that ``config`` (a larger budget) can
    continue: ``label`` at ``seed``, the same config but fewer frames, a
    checkpoint before its end, not a mixture method; else ``None``."""
    if root is None or config.method in MIXTURE_METHODS:
        return None
    source = RunFolder(run_folder(root, label, seed))
    if not source.is_finished() or len(source.checkpoint_paths()) < 2:
        return None
    saved = config_from_dict(source.read_config())
    if saved.frames >= config.frames:
        return None
    return (
        source.path
        if dataclasses.replace(saved, frames=config.frames) == config
        else None
    )


def compare(
    env: str,
    methods: Sequence[str],
    seeds: Sequence[int],
    out: str | os.PathLike,
    *,
    options: Mapping[str, Any] | None = None,
    progress: Callable[[str], None] | None = print,
    extend_from: str | os.PathLike | None = None,
) -> dict[str, Any]:
    """Trains every ``method`` at every seed on ``env``, then summarises.

    Args:
        env (str): an env name of :func:`~torchrl_maxconddiv.envs.make_env`.
        methods (sequence of str): ``--method`` names
            (:data:`~torchrl_maxconddiv.trainers.METHODS`) or variants of
            them, ``METHOD:KEY=VALUE[:KEY=VALUE...]`` (:func:`parse_method`),
            each its own row of the summary.
        seeds (sequence of int): the seeds, the same for every method.
        out (path): the comparison folder (``runs/``, the summaries).

    Keyword Args:
        options (mapping, optional): config fields for every run
            (``frames``, ``eval_steps``...); each run takes those of its config
            class, and one that no compared config has raises ``ConfigError``.
            Defaults to none (the defaults).
        progress (callable, optional): called with one line per run started,
            resumed or found finished. ``None``: quiet. Defaults to ``print``.
        extend_from (path, optional): a comparison folder of a smaller budget:
            a run not started here whose twin there is finished, with the same
            config but fewer ``frames``, continues it
            (:func:`~torchrl_maxconddiv.trainers.extend`: the same run as one
            from scratch) instead of starting from nothing. The others train
            from scratch. Defaults to none.

    Returns:
        the summary (also in ``<out>/summary.json``).
    """
    if not methods or not seeds:
        raise ValueError("compare needs at least one method and one seed.")
    if len(set(methods)) != len(methods) or len(set(seeds)) != len(seeds):
        raise ValueError(f"methods and seeds must not repeat: {methods}, {seeds}.")
    env_facts(env)  # a clear error for an unknown env, before any run
    options = dict(options or {})
    for key in ("env", "method", "seed"):
        if key in options:
            raise ValueError(f"options: {key!r} is set by compare itself.")
    variants = {label: parse_method(env, label) for label in methods}
    classes = {label: config_class(env, m) for label, (m, _) in variants.items()}
    fields = {m: {f.name for f in dataclasses.fields(c)} for m, c in classes.items()}
    for key in options:
        if not any(key in names for names in fields.values()):
            raise ConfigError(key, "is not an option of any compared method.")
    configs, keys = {}, {}
    for label, (method, overrides) in variants.items():
        # each gets the options it has (the random baseline: no DQN's), then
        # its variant's own
        own = {k: v for k, v in options.items() if k in fields[label]} | overrides
        keys[label] = list(own)
        for seed in seeds:
            configs[label, seed] = default_config(env, method, seed=seed, **own)
    for (label, _), config in configs.items():  # all valid before the first run
        try:
            config.check()
        except ConfigError as exc:
            if exc.field not in variants[label][1]:
                raise
            message = f"methods: {label!r}: {exc.field} {exc.reason}"
            raise ValueError(message) from None
    for (label, seed), config in configs.items():
        run = RunFolder(run_folder(out, label, seed))
        if run.is_finished() or run.latest_checkpoint() is not None:
            _check_same_run(run.path, config, keys[label])
    say = progress or (lambda line: None)
    total = len(configs)
    for i, ((label, seed), config) in enumerate(configs.items(), 1):
        folder = run_folder(out, label, seed)
        run = RunFolder(folder)
        tag = f"[{i}/{total}] {label} seed {seed}"
        if run.is_finished():
            say(f"{tag}: finished, read from {folder}")
            continue
        if run.latest_checkpoint() is not None:
            say(f"{tag}: resuming {folder}")
            train(config, folder, resume=True)
            continue
        if folder.exists():  # killed before its first checkpoint
            shutil.rmtree(folder)
        source = _extendable(extend_from, label, seed, config)
        if source is not None:
            say(f"{tag}: extending {source} into {folder}")
            extend(source, folder, config.frames)
            continue
        say(f"{tag}: training into {folder}")
        train(config, folder)
    return summarize(out, env=env, methods=methods, seeds=seeds, options=options)


def _resampled_means(
    values: np.ndarray, rng: np.random.Generator, samples: int
) -> np.ndarray:
    """``samples`` means of ``values`` resampled with replacement."""
    draws = rng.integers(0, values.size, size=(samples, values.size))
    return values[draws].mean(axis=1)


def _interval(means: np.ndarray) -> tuple[float, float]:
    low, high = np.percentile(means, [2.5, 97.5])
    return float(low), float(high)


def bootstrap_interval(
    values: Sequence[float], *, samples: int = 10_000, seed: int = 0
) -> tuple[float, float]:
    """The percentile bootstrap 95 % interval of the mean of ``values``.

    ``values`` are resampled with replacement ``samples`` times (a seeded
    generator: the same interval every call). One value gives ``(v, v)``.
    """
    values = np.asarray(values, dtype=np.float64)
    if values.ndim != 1 or values.size == 0:
        raise ValueError(f"values must be a non-empty 1-d sequence, got {values!r}.")
    rng = np.random.default_rng(seed)
    return _interval(_resampled_means(values, rng, samples))


def _difference_interval(
    values: np.ndarray, baseline: np.ndarray, samples: int = 10_000
) -> tuple[float, float]:
    """Bootstrap 95 % interval of ``mean(values) - mean(baseline)``, each
    resampled on its own (the runs of two methods are not paired)."""
    rng = np.random.default_rng(1)
    a = _resampled_means(values, rng, samples)
    return _interval(a - _resampled_means(baseline, rng, samples))


def summarize(
    out: str | os.PathLike,
    *,
    env: str,
    methods: Sequence[str],
    seeds: Sequence[int],
    options: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """Reads the finished runs of ``compare`` and writes the summaries.

    Raises ``FileNotFoundError`` naming the first run that is not finished.
    """
    out = Path(out)
    keys = METRICS + TASK_METRICS[env_facts(env).task]
    runs, per_method = [], {}
    for method in methods:
        rows = []
        for seed in seeds:
            run = RunFolder(run_folder(out, method, seed))
            if not run.is_finished():
                raise FileNotFoundError(f"{run.path} is not a finished run.")
            metrics = run.read_metrics()
            row = {"method": method, "seed": seed, "frames": metrics["frames"]}
            # wall time per frame of training (all sub-envs' frames)
            metrics["us_per_frame"] = 1e6 / metrics["frames_per_second"]
            row |= {k: metrics.get(k) for k in keys}
            rows.append(row)
        runs += rows
        per_method[method] = {}
        for key in keys:
            values = [float(r[key]) for r in rows if r[key] is not None]
            if not values:
                continue
            low, high = bootstrap_interval(values)
            per_method[method][key] = {
                "mean": float(np.mean(values)),
                "ci95": [low, high],
                "values": values,
            }
    if "random" in methods:
        for method in methods:
            for key, stats in per_method[method].items():
                base = per_method["random"].get(key)
                if method == "random" or base is None:
                    continue
                values, baseline = np.array(stats["values"]), np.array(base["values"])
                stats["minus_random"] = {
                    "mean": float(values.mean() - baseline.mean()),
                    "ci95": list(_difference_interval(values, baseline)),
                }
    summary = {
        "env": env,
        "methods": list(methods),
        "seeds": list(seeds),
        "options": dict(options or {}),
        "metrics": list(keys),
        "runs": runs,
        "per_method": per_method,
    }
    summary["figures"] = _figures(out, env, methods, seeds)
    _write_text(out / "summary.json", json.dumps(summary, indent=2) + "\n")
    atomic_write(out / "summary.csv", lambda tmp: _write_csv(tmp, per_method, keys))
    _write_text(out / "summary.md", _markdown(summary))
    return summary


def _figures(
    out: Path, env: str, methods: Sequence[str], seeds: Sequence[int]
) -> list[str]:
    """``curves.png`` (visited cells over training, from the CSV logs) and
    ``visits.png`` (each method's evaluation states, all seeds pooled) where
    the runs have what they need; the names of those written."""
    folders = {m: [RunFolder(run_folder(out, m, s)) for s in seeds] for m in methods}
    written = []
    if all(read_scalars(f) for runs in folders.values() for f in runs):
        plot_method_curves(folders, out / "curves.png")
        written.append("curves.png")
    states_files = [f.path / EVAL_STATES for runs in folders.values() for f in runs]
    if all(path.is_file() for path in states_files):
        states = {
            method: np.concatenate(
                [np.concatenate(load_episodes(f.path / EVAL_STATES)) for f in runs]
            )
            for method, runs in folders.items()
        }
        plot_method_visits(env, states, out / "visits.png")
        written.append("visits.png")
    return written


def _write_text(path: Path, text: str) -> None:
    atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def _write_csv(path: str, per_method: Mapping, keys: Sequence[str]) -> None:
    """One row per method: ``method``, ``seeds``, then ``<metric>_mean``,
    ``<metric>_ci_low``, ``<metric>_ci_high`` (and ``<metric>_minus_random``
    with its interval) for every metric."""
    rows = []
    for method, stats in per_method.items():
        row: dict[str, Any] = {"method": method}
        row["seeds"] = max((len(s["values"]) for s in stats.values()), default=0)
        for key in keys:
            s = stats.get(key, {})
            row[f"{key}_mean"] = s.get("mean", "")
            row[f"{key}_ci_low"] = s.get("ci95", ["", ""])[0]
            row[f"{key}_ci_high"] = s.get("ci95", ["", ""])[1]
            diff = s.get("minus_random", {})
            row[f"{key}_minus_random"] = diff.get("mean", "")
            row[f"{key}_minus_random_ci_low"] = diff.get("ci95", ["", ""])[0]
            row[f"{key}_minus_random_ci_high"] = diff.get("ci95", ["", ""])[1]
        rows.append(row)
    with open(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)


def _fmt(value: float) -> str:
    return "nan" if not math.isfinite(value) else f"{value:.4g}"


def _markdown(summary: Mapping[str, Any]) -> str:
    keys = list(summary["metrics"])
    lines = [
        f"# Comparison on {summary['env']}",
        "",
        f"Methods: {', '.join(summary['methods'])}; seeds: "
        f"{', '.join(map(str, summary['seeds']))}; options: "
        f"`{json.dumps(summary['options'])}`.",
        "",
        "Mean over seeds [bootstrap 95 % interval].",
        "",
        "| method | " + " | ".join(keys) + " |",
        "|---|" + "---|" * len(keys),
    ]
    for method, stats in summary["per_method"].items():
        cells = []
        for key in keys:
            s = stats.get(key)
            cells.append(
                ""
                if s is None
                else f"{_fmt(s['mean'])} [{_fmt(s['ci95'][0])}, {_fmt(s['ci95'][1])}]"
            )
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    figures = summary.get("figures", [])
    if figures:
        lines += ["", " ".join(f"![{name}]({name})" for name in figures)]
    if "random" in summary["methods"]:
        lines += [
            "",
            "Difference of means to `random` [bootstrap 95 % interval; the runs "
            "of two methods resampled apart].",
            "",
            "| method | " + " | ".join(keys) + " |",
            "|---|" + "---|" * len(keys),
        ]
        for method, stats in summary["per_method"].items():
            if method == "random":
                continue
            cells = []
            for key in keys:
                d = stats.get(key, {}).get("minus_random")
                cells.append(
                    ""
                    if d is None
                    else f"{_fmt(d['mean'])} [{_fmt(d['ci95'][0])}, "
                    f"{_fmt(d['ci95'][1])}]"
                )
            lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
