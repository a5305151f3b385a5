"""Frames per second of the DQN and PPO training loops against the code before
the throughput work, and where a frame's time goes.

    python -m benchmarks.training [--out results/benchmarks] [--repeats 3]

Each case trains with ``torchrl_maxconddiv.trainers.train`` (the whole loop:
collector, reward, update, logs, one checkpoint; no checkpoint evaluation)
and reads ``frames_per_second`` from its metrics. Three variants run in
alternation, each run in a fresh process, ``--repeats`` times each:

- ``before``: the package as it was at ``--before`` (default
  :data:`BEFORE`, the last commit before this work; for the cases of
  :data:`CASE_BEFORE` their own commit: the paper's PPO against its first
  version), extracted from git into a temporary folder and imported from there;
- ``serial_env``: the package now with ``env_backend="serial"`` (each sub-env
  a ``GymEnv`` of a ``SerialEnv``, the layout before the vector backend);
- ``reference_update``: the package now with ``update_path="reference"``
  (TorchRL's pieces called per step as before), to tell the update's share
  from the rest (the env layout, the kernel's threads);
- ``fast``: the package now, defaults;
- ``fast_compiled`` (PPO only, one run): ``compile=True``, whose compilation
  counts in the run's time, as it does for a user.

The table gives each variant's best run (the first run of ``before`` also
compiles its numba kernels) and fast / before.

The breakdown runs the fast variant once more under ``cProfile`` and reports
the cumulative time of the functions that make up a frame (profiling inflates
Python-heavy parts, so shares are indicative): the collector's rollout, and
inside it the batched env's step (its sub-envs) and the intrinsic reward's own
``_step``; the update, and inside it replay-buffer sampling, advantages,
backward passes, optimiser steps, gradient clipping; the logging of each
batch.

Writes ``<out>/training.json`` and ``<out>/training.md``.
"""

from __future__ import annotations

import argparse
import cProfile
import dataclasses
import json
import logging
import os
import pstats
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

from benchmarks.run import machine, write_json

#: The last commit before the throughput work (issue 17).
BEFORE = "c5f4e00"
REPO = Path(__file__).resolve().parents[1]

QUIET = dict(eval_steps=50, checkpoint_eval_steps=0, progress_every=0)
CASES = {
    "dqn_mountaincar": (
        "DQNConfig",
        dict(env="mountaincar", frames=4000, init_random_frames=500),
    ),
    # the PPO of the issue (4 envs, tanh-Normal); ``variant`` is set where the
    # package has it (the code before had only this PPO, with 4 envs by
    # default: the paper variant's default is 1)
    "ppo_halfcheetah": (
        "PPOConfig",
        dict(env="halfcheetah", frames=8000, variant="tanh_normal", num_envs=4),
    ),
    # the paper's PPO (the default since issue 13; one env), against its own
    # first version
    "ppo_paper_hopper": ("PPOConfig", dict(env="hopper", frames=6000)),
}
#: Cases whose "before" is another commit than ``--before``.
CASE_BEFORE = {"ppo_paper_hopper": "f5e7f82"}
VARIANTS = ("before", "reference_update", "serial_env", "fast")

#: (label, file suffix, function name) whose cumulative time is reported.
PARTS = (
    ("collection", "collectors/_single.py", "rollout"),
    ("  batched env step (the sub-envs)", "envs/batched_envs.py", "_step"),
    ("  vector env step (the sub-envs)", "gymnasium/vector/sync_vector_env.py", "step"),
    ("  intrinsic reward (its _step)", "torchrl_maxconddiv/intrinsic.py", "_step"),
    ("update", "torchrl_maxconddiv/trainers/dqn.py", "update"),
    ("update", "torchrl_maxconddiv/trainers/ppo.py", "update"),
    ("  replay-buffer sampling", "replay_buffers/base.py", "sample"),
    ("  advantages (GAE)", "objectives/value/advantages.py", "forward"),
    ("  backward", "torch/_tensor.py", "backward"),
    ("  optimiser step", "torch/optim/adam.py", "step"),
    ("  gradient clipping", "torch/nn/utils/clip_grad.py", "clip_grad_norm_"),
    ("logging", "torchrl_maxconddiv/trainers/logs.py", "log_batch"),
)


def make_config(name: str, variant: str):
    import torchrl_maxconddiv.trainers as trainers

    cls, options = CASES[name]
    cls = getattr(trainers, cls)
    options = {**options, **QUIET, "checkpoint_every": 10**9}
    fields = {f.name for f in dataclasses.fields(cls)}
    options = {k: v for k, v in options.items() if k in fields}
    if variant == "reference_update":
        options["update_path"] = "reference"
    if variant == "serial_env":
        options["env_backend"] = "serial"
    if variant == "fast_compiled":
        options["compile"] = True
    return cls(**options)


def _one(name: str, variant: str, folder: str) -> None:
    """One run, in this process (called by :func:`run_case`); prints JSON."""
    import torchrl_maxconddiv
    from torchrl_maxconddiv.trainers import train

    config = make_config(name, "fast" if variant == "profile" else variant)
    if variant == "profile":
        print(json.dumps(breakdown(config, Path(folder))))
        return
    metrics = train(config, folder)
    package = str(Path(torchrl_maxconddiv.__file__).parent)
    result = {"frames": metrics["frames"], "fps": metrics["frames_per_second"]}
    print(json.dumps({**result, "package": package}))


def run_case(name: str, variant: str, folder: Path, before_tree: Path | None):
    """One run in a fresh process; ``before`` imports the package from
    ``before_tree`` (its working folder), the benchmarks from this repo."""
    env = dict(os.environ)
    cwd = REPO
    if variant == "before":
        cwd = before_tree
        env["PYTHONPATH"] = os.pathsep.join(
            filter(None, [str(REPO), env.get("PYTHONPATH")])
        )
    command = [sys.executable, "-m", "benchmarks.training", "--one", name, variant]
    out = subprocess.run(
        [*command, str(folder)],
        capture_output=True,
        text=True,
        check=True,
        cwd=cwd,
        env=env,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def extract_before(revision: str, into: Path) -> Path:
    """The package at ``revision``, written under ``into`` (from ``git archive``)."""
    into.mkdir(parents=True)
    archive = subprocess.run(
        ["git", "-C", str(REPO), "archive", revision, "torchrl_maxconddiv"],
        capture_output=True,
        check=True,
    ).stdout
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def breakdown(config, folder: Path) -> list[dict]:
    from torchrl_maxconddiv.trainers import train

    profile = cProfile.Profile()
    profile.enable()
    metrics = train(config, folder)
    profile.disable()
    stats = pstats.Stats(profile).stats
    total = metrics["train_seconds"]
    seconds: dict[str, float] = {}
    for (file, _, name), (_, _, _, cumulative, _) in stats.items():
        for label, suffix, function in PARTS:
            if name == function and file.endswith(suffix):
                seconds[label] = seconds.get(label, 0.0) + cumulative
    frames = metrics["frames"]
    rows = [
        {
            "part": label,
            "us_per_frame": 1e6 * seconds[label] / frames,
            "share_of_loop": seconds[label] / total,
        }
        for label in dict.fromkeys(label for label, _, _ in PARTS)
        if label in seconds
    ]
    rows.append(
        {
            "part": "loop (profiled)",
            "us_per_frame": 1e6 * total / frames,
            "share_of_loop": 1.0,
        }
    )
    return rows


def markdown(result: dict) -> str:
    lines = [
        "# Training loops: frames/s now against the code before",
        "",
        f"Machine: {result['machine']['cpu']}, {result['machine']['cores']} cores; "
        f"torch {result['machine']['torch']}.",
        "Command: `python -m benchmarks.training` (before: "
        + ", ".join(f"{n} `{r}`" for n, r in result["case_before"].items())
        + ").",
        "",
        "Frames/s, best of the runs (each in a fresh process, in alternation).",
        "`before`: the package at the commit above; `reference_update`: the",
        'package now with `update_path="reference"`; `serial_env`: the package',
        'now with `env_backend="serial"`; `fast`: the package now.',
        "",
        "| loop | frames per run | before | reference_update | serial_env | fast "
        "| fast / before |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, case in result["cases"].items():
        best = case["best_fps"]
        lines.append(
            f"| {name} | {case['frames']} | {best['before']:.0f} | "
            f"{best['reference_update']:.0f} | {best.get('serial_env', 0):.0f} | "
            f"{best['fast']:.0f} | {case['speedup']:.2f}x |"
        )
    if "note" in result:
        lines += ["", result["note"]]
    for name, case in result["cases"].items():
        if "fast_compiled" in case["best_fps"]:
            lines += [
                "",
                f"{name} with `compile=True` (one run, compilation included): "
                f"{case['best_fps']['fast_compiled']:.0f} frames/s.",
            ]
    for name, case in result["cases"].items():
        lines += [
            "",
            f"## Where a frame goes: {name}, fast (cProfile)",
            "",
            "| part | us per frame | share of the loop |",
            "| --- | ---: | ---: |",
        ]
        for row in case["breakdown"]:
            part = row["part"]
            if part.startswith("  "):  # inside the part above
                part = "&nbsp;&nbsp;" + part.strip()
            lines.append(
                f"| {part} | {row['us_per_frame']:.0f} | "
                f"{100 * row['share_of_loop']:.1f} % |"
            )
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict | None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--before", default=BEFORE)
    parser.add_argument("--cases", nargs="*", default=list(CASES))
    parser.add_argument("--one", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one:
        logging.getLogger("torchrl").setLevel(logging.WARNING)
        _one(*args.one)
        return None
    cases = {}
    with tempfile.TemporaryDirectory() as tmp:
        trees = {}
        for name in args.cases:
            revision = CASE_BEFORE.get(name, args.before)
            if revision not in trees:
                trees[revision] = extract_before(revision, Path(tmp) / revision)
            before_tree = trees[revision]
            runs = {variant: [] for variant in VARIANTS}
            packages = {}
            for r in range(args.repeats):
                for variant in VARIANTS:
                    folder = Path(tmp) / f"{name}_{variant}_{r}"
                    got = run_case(name, variant, folder, before_tree)
                    runs[variant].append(got["fps"])
                    packages[variant] = got["package"]
                    print(f"{name} {variant}: {got['fps']:.0f} frames/s", flush=True)
            if packages["before"] == packages["fast"]:
                raise RuntimeError("the before runs imported the current package.")
            if CASES[name][0] == "PPOConfig":  # once: compile=True at this budget
                folder = Path(tmp) / f"{name}_compiled"
                runs["fast_compiled"] = [
                    run_case(name, "fast_compiled", folder, None)["fps"]
                ]
                print(f"{name} fast_compiled: {runs['fast_compiled'][0]:.0f}")
            best = {variant: max(fps) for variant, fps in runs.items()}
            profile = run_case(name, "profile", Path(tmp) / f"{name}_prof", None)
            cases[name] = {
                "frames": got["frames"],
                "runs_fps": runs,
                "best_fps": best,
                "speedup": best["fast"] / best["before"],
                "breakdown": profile,
            }
            print(f"{name}: x{cases[name]['speedup']:.2f}", flush=True)
    result = {
        "machine": machine(),
        "threads": torch.get_num_threads(),
        "before": args.before,
        "case_before": {n: CASE_BEFORE.get(n, args.before) for n in args.cases},
        "cases": cases,
    }
    print(write_json(args.out, "training.json", result))
    (Path(args.out) / "training.md").write_text(markdown(result))
    return result


if __name__ == "__main__":
    main()
