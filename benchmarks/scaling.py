"""Frames per second of ``train`` against the collector and its workers.

    python -m benchmarks.scaling [--out results/benchmarks] [--repeats 2]
        [--frames 4000] [--collectors local multi ray distributed]

Each case runs the random baseline on MountainCar (``method="random"``: uniform
actions, MaxCondDiv's reward computed in the env, nothing learns, so the
collection is all there is) with 4 sub-envs and ``--frames`` frames in batches
of 400, through ``torchrl_maxconddiv.trainers.train`` (the whole loop: the
collector, logs, one checkpoint at the end; no checkpoint evaluation, a
50-step final evaluation). The collectors: ``local`` (one ``Collector``, the
default), and ``multi``, ``ray`` and ``distributed`` with 1, 2 and 4 workers
(``docs/distributed.md``). The cases run in alternation, ``--repeats`` rounds,
in this one process (a local Ray is started once for the ``ray`` cases, 4
CPUs, and stopped at the end).

Two numbers per case, best of the rounds: ``frames_per_second`` from the run's
metrics (frames / the loop's time: the workers' start-up is not in it) and the
wall time of the whole ``train`` call (start-up and shutdown included).

Writes ``<out>/scaling.json`` and ``<out>/scaling.md``.
"""

from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
import warnings
from pathlib import Path

from benchmarks.run import machine, write_json
from torchrl_maxconddiv.trainers import default_config, train

NUM_ENVS = 4
FRAMES_PER_BATCH = 400
WORKERS = (1, 2, 4)


def cases(collectors: list[str]) -> list[tuple[str, int]]:
    """``(collector, workers)`` of each case, ``local`` first."""
    out = []
    for collector in collectors:
        if collector == "local":
            out.append(("local", 1))
        else:
            out += [(collector, w) for w in WORKERS]
    return out


def run_case(collector: str, workers: int, frames: int) -> dict:
    config = default_config(
        "mountaincar",
        "random",
        num_envs=NUM_ENVS,
        frames=frames,
        frames_per_batch=FRAMES_PER_BATCH,
        collector=collector,
        workers=workers,
        checkpoint_every=frames,
        checkpoint_eval_steps=0,
        eval_steps=50,
        progress_every=0,
    )
    with tempfile.TemporaryDirectory() as out:
        start = time.perf_counter()
        metrics = train(config, Path(out) / "run")
        wall = time.perf_counter() - start
    return {"frames_per_second": metrics["frames_per_second"], "wall_s": wall}


def to_markdown(result: dict) -> str:
    info = result["machine"]
    lines = [
        "# Collection scaling: frames/s against collector workers",
        "",
        f"Measured with `{result['command']}` on **this {info['cores']}-core "
        f"machine** ({info['cpu']}; torch {info['torch']}): 4 workers on 2 "
        "cores oversubscribe it, so this shows each collector's overhead, not "
        "what a cluster gives (see docs/distributed.md).",
        "",
        f"MountainCar, random baseline (MaxCondDiv's reward in the env), "
        f"{NUM_ENVS} sub-envs, {result['frames']} frames in batches of "
        f"{FRAMES_PER_BATCH}; best of {result['repeats']}. frames/s is the "
        "loop's (workers' start-up excluded); wall is the whole `train` call.",
        "",
        "| collector | workers | frames/s | vs local | wall (s) |",
        "|---|---:|---:|---:|---:|",
    ]
    local = next(
        (r["frames_per_second"] for r in result["rows"] if r["collector"] == "local"),
        None,
    )
    for row in result["rows"]:
        ratio = f"{row['frames_per_second'] / local:.2f}" if local else "-"
        lines.append(
            f"| {row['collector']} | {row['workers']} | "
            f"{row['frames_per_second']:.0f} | {ratio} | {row['wall_s']:.1f} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("results/benchmarks"))
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--frames", type=int, default=4000)
    parser.add_argument(
        "--collectors",
        nargs="+",
        default=["local", "multi", "ray", "distributed"],
        choices=["local", "multi", "ray", "distributed"],
    )
    args = parser.parse_args(argv)
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    warnings.filterwarnings("ignore")
    ray = None
    if "ray" in args.collectors:
        import ray

        ray.init(
            num_cpus=max(WORKERS),
            num_gpus=0,
            object_store_memory=100 * 1024**2,
            include_dashboard=False,
            log_to_driver=False,
        )
    todo = cases(args.collectors)
    runs: dict[tuple[str, int], list[dict]] = {case: [] for case in todo}
    try:
        for repeat in range(args.repeats):
            for case in todo:
                result = run_case(*case, args.frames)
                runs[case].append(result)
                print(
                    f"round {repeat + 1} {case[0]:>11} x{case[1]}: "
                    f"{result['frames_per_second']:7.0f} frames/s, "
                    f"{result['wall_s']:5.1f} s",
                    flush=True,
                )
    finally:
        if ray is not None:
            ray.shutdown()
    rows = [
        {
            "collector": collector,
            "workers": workers,
            "frames_per_second": max(r["frames_per_second"] for r in results),
            "wall_s": min(r["wall_s"] for r in results),
            "runs": results,
        }
        for (collector, workers), results in runs.items()
    ]
    given = sys.argv[1:] if argv is None else argv
    command = " ".join(["python -m benchmarks.scaling", *given])
    result = {
        "command": command.strip(),
        "machine": machine(),
        "frames": args.frames,
        "repeats": args.repeats,
        "num_envs": NUM_ENVS,
        "frames_per_batch": FRAMES_PER_BATCH,
        "rows": rows,
    }
    write_json(args.out, "scaling.json", result)
    (args.out / "scaling.md").write_text(to_markdown(result))
    print(to_markdown(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
