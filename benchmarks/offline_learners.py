"""Gradient steps of the offline learners and the online SAC: vmap against a loop.

    python -m benchmarks.offline_learners [--algos cql iql td3bc sac]
                                          [--steps 20] [--rounds 3] [--out DIR]

TorchRL's continuous losses evaluate their Q ensembles with ``vmap`` by
default (``deactivate_vmap=False``); the package's CQL
(:func:`~torchrl_maxconddiv.offline.build_learner`) loops over its two
Q-networks instead, the other learners keep ``vmap``. This times one gradient step
(loss, backward, Adam, target update) of each, both ways, in this process,
taking turns round by round, one thread, on fresh random batches of Hopper's
sizes (11-d observations, 3-d actions, the learners' default 256 x 256
networks and batches of 256). Writes ``offline_learners.json`` and
``offline_learners.md`` to ``--out``: the best round's milliseconds per step
of each, and the ratio vmap / loop.
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict
from torchrl.objectives import SoftUpdate

from benchmarks.run import machine, write_report
from torchrl_maxconddiv.envs import make_env
from torchrl_maxconddiv.offline import OfflineConfig, build_learner
from torchrl_maxconddiv.offline import online as online_mod
from torchrl_maxconddiv.offline.learners import Learner

OBS_DIM, ACT_DIM, BATCH = 11, 3, 256


def random_batch(gen: torch.Generator) -> TensorDict:
    """A batch of random transitions with Hopper's sizes (never all zeros)."""
    flags = torch.zeros(BATCH, 1, dtype=torch.bool)
    return TensorDict(
        {
            "observation": torch.randn(BATCH, OBS_DIM, generator=gen),
            "action": torch.rand(BATCH, ACT_DIM, generator=gen) * 2 - 1,
            "next": {
                "observation": torch.randn(BATCH, OBS_DIM, generator=gen),
                "reward": torch.randn(BATCH, 1, generator=gen),
                "done": flags,
                "terminated": flags.clone(),
            },
        },
        [BATCH],
    )


def sac_learner() -> Learner:
    """The online reference's SAC loss, stepped like an offline learner."""
    config = online_mod.OnlineConfig(env="hopper")
    env = make_env("hopper", seed=0, maxconddiv=False, observe_position=False)
    _, _, loss, terms, _ = online_mod._sac(config, env)
    env.close()
    return Learner(
        None,
        loss,
        torch.optim.Adam(loss.parameters(), lr=config.lr),
        SoftUpdate(loss, tau=config.target_tau),
        dict.fromkeys(terms, 1.0),
    )


def make(algo: str, vmap: bool) -> Learner:
    """``algo``'s learner with its loss's Q ensemble through vmap or a loop."""
    torch.manual_seed(0)
    if algo == "sac":
        learner = sac_learner()
    else:
        spec = make_env("hopper", seed=0, maxconddiv=False).action_spec_unbatched
        learner = build_learner(
            OfflineConfig(algo=algo),
            OBS_DIM,
            spec,
            torch.zeros(OBS_DIM),
            torch.ones(OBS_DIM),
        )
    # TorchRL's switch (the constructor's ``deactivate_vmap``), set afterwards
    # so that every loss is built as the package builds it
    learner.loss.deactivate_vmap = not vmap
    learner.loss._make_vmap()
    return learner


def ms_per_step(learner: Learner, steps: int, seed: int) -> float:
    gen = torch.Generator().manual_seed(seed)
    batches = [random_batch(gen) for _ in range(steps + 2)]
    for batch in batches[:2]:  # warm-up
        learner.step(batch)
    start = time.perf_counter()
    for batch in batches[2:]:
        learner.step(batch)
    return 1e3 * (time.perf_counter() - start) / steps


def measure(algos, steps: int, rounds: int) -> list[dict]:
    torch.set_num_threads(1)
    rows = []
    for algo in algos:
        learners = {"vmap": make(algo, True), "loop": make(algo, False)}
        times: dict[str, list[float]] = {"vmap": [], "loop": []}
        for r in range(rounds):
            for name, learner in learners.items():
                times[name].append(ms_per_step(learner, steps, seed=r))
        row = {
            "algo": algo,
            "vmap_ms": min(times["vmap"]),
            "loop_ms": min(times["loop"]),
            "rounds_vmap_ms": times["vmap"],
            "rounds_loop_ms": times["loop"],
        }
        row["ratio"] = row["vmap_ms"] / row["loop_ms"]
        rows.append(row)
        print(row, flush=True)
    return rows


def markdown(result: dict) -> str:
    m = result["machine"]
    lines = [
        "# Offline learners and the online SAC: a gradient step, vmap against a loop",
        "",
        f"Command: `{result['command']}`. Machine: {m['cpu']}, {m['cores']} cores, "
        f"torch {m['torch']}; one thread. Milliseconds per gradient step (loss, "
        "backward, Adam, target update), best of the rounds, the two ways taking "
        "turns in one process; `vmap`: TorchRL's default, `loop`: "
        "`deactivate_vmap=True` (the package's CQL).",
        "",
        "| algo | vmap (ms) | loop (ms) | vmap / loop | rounds, vmap | rounds, loop |",
        "| --- | ---: | ---: | ---: | --- | --- |",
    ]
    for r in result["rows"]:
        lines.append(
            f"| {r['algo']} | {r['vmap_ms']:.1f} | {r['loop_ms']:.1f} "
            f"| {r['ratio']:.2f}x "
            f"| {' / '.join(f'{t:.1f}' for t in r['rounds_vmap_ms'])} "
            f"| {' / '.join(f'{t:.1f}' for t in r['rounds_loop_ms'])} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algos", nargs="+", default=["cql", "iql", "td3bc", "sac"])
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--out", default="results/benchmarks")
    args = parser.parse_args(argv)
    rows = measure(args.algos, args.steps, args.rounds)
    result = {
        "command": "python -m benchmarks.offline_learners "
        f"--algos {' '.join(args.algos)} --steps {args.steps} --rounds {args.rounds}",
        "machine": machine(),
        "rows": rows,
    }
    write_report(args.out, "offline_learners", result, markdown)
    return result


if __name__ == "__main__":
    main()
