"""Why the maze is hard for Q-learning on MaxCondDiv's reward: measurements.

    python scripts/maze_rewards.py   # results/maze/diagnostics.{json,md}

1. The intrinsic reward (``make_env("maze")``: rounding, Table 2's
   sigma = 0.1, 2 tau = 50) of hand-made behaviours over one 1,000-step
   episode: pushing into a wall, stepping back and forth, a uniform random walk
   (seeds 0-4), and a depth-first sweep of the maze (every free cell, then
   back and forth along the last corridor).
2. For each finished DQN run under ``results/maze/`` (final policy): the
   largest and smallest Q-value over the free cells and actions, and the cells
   that the greedy policy (no epsilon) visits in one episode from the start.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from torchrl_maxconddiv.envs import make_env
from torchrl_maxconddiv.envs.maze import MAZE_WALLS, MOVES, START

OUT = Path("results/maze")
STEPS = 1000


def rewards_of(actions) -> tuple[np.ndarray, int]:
    env = make_env("maze", seed=0)
    td = env.reset()
    rewards, cells = [], set()
    for a in actions:
        td["action"] = torch.nn.functional.one_hot(torch.tensor(int(a)), 4)
        td = env.step(td)
        rewards.append(td["next", "reward"].item())
        cells.add(tuple(int(v) for v in td["next", "observation"].tolist()))
        td = td["next"]
    env.close()
    return np.array(rewards), len(cells)


def free(cell) -> bool:
    r, c = cell
    return 0 <= r < 20 and 0 <= c < 20 and not MAZE_WALLS[r, c]


def dfs_actions(steps: int) -> list[int]:
    visited, stack, actions = {START}, [START], []
    while len(actions) < steps and stack:
        r, c = stack[-1]
        for a, (dr, dc) in enumerate(MOVES):
            nxt = (r + dr, c + dc)
            if free(nxt) and nxt not in visited:
                visited.add(nxt)
                stack.append(nxt)
                actions.append(a)
                break
        else:
            stack.pop()
            if stack:
                pr, pc = stack[-1]
                actions.append(MOVES.index((pr - r, pc - c)))
    while len(actions) < steps:  # then back and forth
        actions += [actions[-1] ^ 1, actions[-1]]
    return actions[:steps]


def behaviours() -> dict:
    out = {}
    cases = {
        "push into the top wall": [0] * STEPS,
        "back and forth (right, left)": [3, 2] * (STEPS // 2),
        "depth-first sweep": dfs_actions(STEPS),
    }
    for name, actions in cases.items():
        r, cells = rewards_of(actions)
        out[name] = {"mean_reward": float(r.mean()), "cells": cells}
    means, cells = [], []
    for seed in range(5):
        r, c = rewards_of(np.random.default_rng(seed).integers(0, 4, STEPS))
        means.append(float(r.mean()))
        cells.append(c)
    out["uniform random walk (seeds 0-4)"] = {
        "mean_reward": float(np.mean(means)),
        "mean_reward_per_seed": means,
        "cells": float(np.mean(cells)),
        "cells_per_seed": cells,
    }
    return out


def q_tables() -> dict:
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from torchrl_maxconddiv.trainers import load_policy
    from torchrl_maxconddiv.trainers.common import make_eval_env

    out = {}
    for run in sorted(OUT.glob("maxconddiv*-seed*")):
        if not (run / "metrics.json").is_file():
            continue
        config, policy = load_policy(run)
        env = make_eval_env(config, config.seed)
        cells = [(r, c) for r in range(20) for c in range(20) if free((r, c))]
        obs = torch.tensor(cells, dtype=torch.float32)
        td = env.reset().expand(len(cells)).clone()
        td["observation"] = obs
        if "observation_norm" in td.keys():
            td["observation_norm"] = obs / 19 * 2 - 1  # the maze's [0, 19] box
        with torch.no_grad():
            q = policy[0](td)["action_value"]
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            rollout = env.rollout(STEPS, policy, break_when_any_done=False)
        path = {tuple(int(v) for v in x) for x in rollout["next", "observation"]}
        env.close()
        out[run.name] = {
            "q_max": float(q.max()),
            "q_min": float(q.min()),
            "greedy_episode_cells": len(path | {START}),
        }
    return out


def main() -> None:
    torch.set_num_threads(1)
    OUT.mkdir(parents=True, exist_ok=True)
    data = {"behaviours": behaviours(), "dqn_final_policies": q_tables()}
    (OUT / "diagnostics.json").write_text(json.dumps(data, indent=2) + "\n")
    lines = [
        "Command: `python scripts/maze_rewards.py`",
        "",
        f"## Intrinsic reward of hand-made behaviours, one {STEPS}-step episode",
        "",
        "| behaviour | mean reward per step | cells visited |",
        "|---|---|---|",
    ]
    for name, v in data["behaviours"].items():
        lines.append(f"| {name} | {v['mean_reward']:.3g} | {v['cells']:.3g} |")
    lines += [
        "",
        "## DQN final policies: Q-values over free cells, greedy episode",
        "",
        "| run | max Q | min Q | cells of one greedy episode |",
        "|---|---|---|---|",
    ]
    for name, v in data["dqn_final_policies"].items():
        lines.append(
            f"| {name} | {v['q_max']:.3g} | {v['q_min']:.3g} | "
            f"{v['greedy_episode_cells']} |"
        )
    (OUT / "diagnostics.md").write_text("\n".join(lines) + "\n")
    print((OUT / "diagnostics.md").read_text())


if __name__ == "__main__":
    main()
