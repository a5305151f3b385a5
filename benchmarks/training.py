"""Frames per second of the DQN and PPO training loops, fast update path
against the reference one, and where a frame's time goes.

    python -m benchmarks.training [--out results/benchmarks] [--repeats 2]

Each case trains with ``torchrl_maxconddiv.trainers.train`` (the whole loop:
collector, reward, update, logs, one checkpoint; no checkpoint evaluation)
and reads ``frames_per_second`` from its metrics. Three variants run in
alternation, each run in a fresh process, ``--repeats`` times each: ``before`` (the
code before this change: ``update_path="reference"``, TorchRL's pieces called
as they were, and the CPU kernel's parallel entry at one thread, which starts
numba's threads: ``_cpu_kernel.SERIAL_TWINS = False``), ``reference_update``
(the same update path with the kernel's serial twins) and ``fast`` (the
default now); the table gives each variant's best run and fast / before.

The breakdown runs the fast path once more under ``cProfile`` and reports the
cumulative time of the functions that make up a frame (profiling inflates
Python-heavy parts, so shares are indicative): the collector's rollout, and
inside it the batched env's step (sub-envs and their transforms) and the
intrinsic reward's own ``_step``; the update, and inside it replay-buffer
sampling, backward passes, optimiser steps, gradient clipping and target
updates (the rest of the update is the loss forward and Python); the logging
of each batch.

Writes ``<out>/training.json`` and ``<out>/training.md``.
"""

from __future__ import annotations

import argparse
import cProfile
import json
import logging
import pstats
import subprocess
import sys
import tempfile
from pathlib import Path

import torch

from benchmarks.run import machine, write_json
from torchrl_maxconddiv import _cpu_kernel as kernel
from torchrl_maxconddiv.trainers import DQNConfig, PPOConfig, train

QUIET = dict(eval_steps=50, checkpoint_eval_steps=0, progress_every=0)

CASES = {
    "dqn_mountaincar": lambda path: DQNConfig(
        env="mountaincar",
        frames=3000,
        init_random_frames=500,
        checkpoint_every=10**9,
        update_path=path,
        **QUIET,
    ),
    "ppo_halfcheetah": lambda path: PPOConfig(
        env="halfcheetah",
        frames=8000,
        checkpoint_every=10**9,
        update_path=path,
        **QUIET,
    ),
}

#: (label, file suffix, function name) whose cumulative time is reported.
PARTS = (
    ("collection", "collectors/_single.py", "rollout"),
    ("  env step (sub-envs, their transforms)", "envs/batched_envs.py", "_step"),
    ("  intrinsic reward (its _step)", "torchrl_maxconddiv/intrinsic.py", "_step"),
    ("update", "torchrl_maxconddiv/trainers/dqn.py", "update"),
    ("update", "torchrl_maxconddiv/trainers/ppo.py", "update"),
    ("  replay-buffer sampling", "replay_buffers/base.py", "sample"),
    ("  advantages (GAE)", "objectives/value/advantages.py", "forward"),
    ("  backward", "torch/_tensor.py", "backward"),
    ("  optimiser step", "torch/optim/adam.py", "step"),
    ("  gradient clipping", "torch/nn/utils/clip_grad.py", "clip_grad_norm_"),
    ("  target update", "torchrl/objectives/utils.py", "step"),
    ("  target update", "tensordict/base.py", "lerp_"),
    ("logging", "torchrl_maxconddiv/trainers/logs.py", "log_batch"),
)


#: The variants timed: (update path, the kernel's serial twins on).
VARIANTS = {
    "before": ("reference", False),  # the code before this change
    "reference_update": ("reference", True),  # only the kernel's twins
    "fast": ("fast", True),  # the default now
    "profile": ("fast", True),  # the default, under cProfile
}


def run_case(name: str, variant: str, folder: Path) -> dict:
    """One training run in a fresh process (numba's threads, once started by
    the ``before`` variant, would stay in this one and slow the others)."""
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "benchmarks.training",
            "--one",
            name,
            variant,
            str(folder),
        ],
        capture_output=True,
        text=True,
        check=True,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def _one(name: str, variant: str, folder: str) -> None:
    path, twins = VARIANTS[variant]
    kernel.SERIAL_TWINS = twins
    if variant == "profile":
        print(json.dumps(breakdown(CASES[name](path), Path(folder))))
        return
    metrics = train(CASES[name](path), folder)
    print(
        json.dumps({"frames": metrics["frames"], "fps": metrics["frames_per_second"]})
    )


def breakdown(config, folder: Path) -> list[dict]:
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
        "# Training loops: frames/s, fast vs reference update path",
        "",
        f"Machine: {result['machine']['cpu']}, {result['machine']['cores']} cores; "
        f"torch {result['machine']['torch']}.",
        "Command: `python -m benchmarks.training`.",
        "",
        "frames/s, best of the runs; `before`: the reference update path with the",
        "kernel's parallel entry at one thread (the code before this change);",
        "`reference_update`: the reference update path with the kernel's serial",
        "twins; `fast`: the default now.",
        "",
        "| loop | frames per run | before | reference_update | fast | fast / before |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for name, case in result["cases"].items():
        best = case["best_fps"]
        lines.append(
            f"| {name} | {case['frames']} | {best['before']:.0f} | "
            f"{best['reference_update']:.0f} | {best['fast']:.0f} | "
            f"{case['speedup']:.2f}x |"
        )
    for name, case in result["cases"].items():
        lines += [
            "",
            f"## Where a frame goes: {name}, fast path (cProfile)",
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


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/benchmarks")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--cases", nargs="*", default=list(CASES))
    parser.add_argument("--one", nargs=3, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one:
        logging.getLogger("torchrl").setLevel(logging.WARNING)
        return _one(*args.one)
    cases = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.cases:
            runs = {variant: [] for variant in VARIANTS if variant != "profile"}
            for r in range(args.repeats):
                for variant in runs:
                    folder = Path(tmp) / f"{name}_{variant}_{r}"
                    got = run_case(name, variant, folder)
                    runs[variant].append(got["fps"])
                    print(f"{name} {variant}: {got['fps']:.0f} frames/s", flush=True)
            best = {variant: max(fps) for variant, fps in runs.items()}
            cases[name] = {
                "frames": got["frames"],
                "runs_fps": runs,
                "best_fps": best,
                "speedup": best["fast"] / best["before"],
                "breakdown": run_case(name, "profile", Path(tmp) / f"{name}_prof"),
            }
            print(f"{name}: x{cases[name]['speedup']:.2f}", flush=True)
    result = {"machine": machine(), "threads": torch.get_num_threads(), "cases": cases}
    print(write_json(args.out, "training.json", result))
    (Path(args.out) / "training.md").write_text(markdown(result))
    return result


if __name__ == "__main__":
    main()
