r"""The mixture baselines: MSEE (Hazan et al. 2019) and MaxRényi (Zhang et al. 2021).

Both grow a mixture of policies, each trained on the entropy gradient of the
mixture before it, as in Hazan et al.'s code (``abbyvansoest/maxent``):

1. The first policy is the uniform random one.
2. Before each trained policy, the current mixture runs ``density_steps``
   steps on a fresh env (at each step one of its policies, drawn uniformly,
   acts; ``done`` is ignored), and its visits are counted on the env's grid
   (the evaluation grid): the state cells (MSEE), or the state cells times
   the action cells (MaxRényi).
3. A new policy (the env's trainer, DQN or PPO, from scratch: new networks,
   optimiser, replay buffer and exploration schedule) is trained on the
   per-cell reward of :mod:`torchrl_maxconddiv.density`,
   :math:`1/(p+\varepsilon)` (MSEE) or the Rényi gradient (MaxRényi),
   read by :class:`~torchrl_maxconddiv.cell_rewards.CellRewardTransform` in
   the training env; then it joins the mixture.

The run's ``frames`` count every env step: the ``mixture_policies - 1``
density rollouts and the training of the ``mixture_policies - 1`` trained
policies, which share the rest equally. The policy evaluated (and saved) is
the whole mixture with uniform weights, drawn per step as in their
``execute_average_policy``.

:func:`build_mixture` is what the trainer's ``build`` (``build_dqn``,
``build_ppo``) returns for these methods: the same loop
(:func:`~torchrl_maxconddiv.trainers.loop.train_loop`), checkpoints and
resume serve the mixture (its checkpoint holds every finished
policy, the current one's whole training state, and the reward table).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import EnvBase, StepCounter
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_maxconddiv.cell_rewards import CellRewardTransform
from torchrl_maxconddiv.density import (
    action_cells,
    cell_distribution,
    default_eps,
    grid_cells,
    msee_reward,
    renyi_reward,
)
from torchrl_maxconddiv.trainers.config import RunConfig
from torchrl_maxconddiv.trainers.loop import Algorithm

__all__ = [
    "MixturePolicy",
    "reward_table",
    "build_mixture",
]


#: Offset of the density rollouts' seeds (beside the evaluation's 10,000).
DENSITY_SEED_OFFSET = 20_000


class MixturePolicy(TensorDictModuleBase):
    """A uniform mixture of the random policy and ``members``, drawn per step.

    At every step and for every env of the batch, one of the ``len(members) +
    1`` policies is drawn uniformly; index 0 is the uniform random policy
    (``action_spec.rand``). Writes ``"action"`` only.

    Its ``state_dict`` lists the members' states; ``load_state_dict`` makes
    as many members with ``make_member()`` and loads them.

    Args:
        action_spec: the unbatched action spec.
        make_member: ``() -> policy``, a fresh member of the right shape.
    """

    def __init__(self, action_spec, make_member: Callable[[], nn.Module]) -> None:
        super().__init__()
        self.action_spec = action_spec
        self.make_member = make_member
        self.members = nn.ModuleList()
        self.in_keys = []
        self.out_keys = ["action"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        batch = tensordict.batch_size
        choice = torch.randint(len(self.members) + 1, batch)
        action = self.action_spec.rand(batch)
        for index, member in enumerate(self.members, start=1):
            mask = choice == index
            if mask.any():
                chosen = member(tensordict.copy()).get("action")
                action = torch.where(mask.unsqueeze(-1), chosen, action)
        tensordict.set("action", action)
        return tensordict

    def state_dict(self, *args, **kwargs) -> dict[str, Any]:  # noqa: D102
        return {"members": [member.state_dict() for member in self.members]}

    def load_state_dict(self, state: Mapping[str, Any], *args, **kwargs) -> None:  # noqa: D102
        self.members = nn.ModuleList()
        for member_state in state["members"]:
            member = self.make_member()
            member.load_state_dict(member_state)
            self.members.append(member)


class _CurrentPolicy(TensorDictModuleBase):
    """The collector's policy: the mixture's newest member, whichever it is."""

    def __init__(self, mixture: MixturePolicy, in_keys, out_keys) -> None:
        super().__init__()
        self._mixture = [mixture]  # not a submodule: no state of its own
        self.in_keys = list(in_keys)
        self.out_keys = list(out_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._mixture[0].members[-1](tensordict)


class _MixtureTrainer:
    """The state and the update of a mixture run (see the module docstring)."""

    def __init__(self, config: RunConfig, env: EnvBase, inner_build) -> None:
        from torchrl_maxconddiv.trainers.train_env import make_eval_env

        self.config = config
        self.env = env
        self.inner_build = inner_build
        self.make_eval_env = make_eval_env
        self.reward = _cell_reward_of(env)
        self.spec = env.action_spec_unbatched
        self.mixture = MixturePolicy(self.spec, lambda: inner_build(config, env).policy)
        trained = config.mixture_policies - 1
        self.collect_frames = config.frames - trained * config.density_steps
        self.stage_frames = math.ceil(self.collect_frames / trained)
        self.stage_start = 0
        self.density_frames = 0
        self.pending: list[tuple[int, TensorDictBase]] = []  # Algorithm.rollouts
        self._estimate_density([])  # of the random policy alone
        self.inner = inner_build(config, env)
        self.mixture.members.append(self.inner.policy)

    @property
    def stage(self) -> int:
        """The trained policy being trained now, counted from 1."""
        return len(self.mixture.members)

    def _estimate_density(self, members: list[nn.Module]) -> None:
        """Rolls out the mixture of the random policy and ``members``; sets the
        reward table from its visits."""
        config = self.config
        finished = MixturePolicy(self.spec, self.mixture.make_member)
        finished.members.extend(members)
        seed = config.seed + DENSITY_SEED_OFFSET + len(members)
        env = self.make_eval_env(config, seed)
        env.append_transform(StepCounter())  # the datasets' "step" (offline)
        exploration = {
            "random": ExplorationType.RANDOM,
            "deterministic": ExplorationType.DETERMINISTIC,
        }[config.eval_exploration]
        try:
            with (
                torch.random.fork_rng(devices=[]),
                torch.no_grad(),
                set_exploration_type(exploration),
            ):
                torch.manual_seed(seed)
                data = env.rollout(
                    config.density_steps, finished, break_when_any_done=False
                )
        finally:
            env.close()
        self.density_frames += config.density_steps
        self.reward.set_table(reward_table(config, self.reward, data))
        self.pending.append((len(members), data))

    def rollouts(self) -> list[tuple[int, TensorDictBase]]:
        """The density rollouts since the last call, as ``(members, data)``:
        the rollout of the random policy and ``members`` trained ones."""
        pending, self.pending = self.pending, []
        return pending

    def update(self, batch: TensorDictBase, frames: int) -> dict[str, float]:
        local = frames - self.stage_start
        metrics = {}
        if self.inner.update is not None:
            metrics.update(self.inner.update(batch, local))
        metrics["train/mixture_policy"] = float(self.stage)
        last = self.stage >= self.config.mixture_policies - 1
        if local >= self.stage_frames and not last:
            self._next_policy(frames)
        return metrics

    def _next_policy(self, frames: int) -> None:
        self._estimate_density(list(self.mixture.members))  # all finished
        self.inner = self.inner_build(self.config, self.env)
        self.mixture.members.append(self.inner.policy)
        self.stage_start = frames

    def counts(self) -> dict[str, int]:
        return {
            "mixture_policies": self.stage + 1,
            "density_frames": self.density_frames,
        }

    def state_dict(self) -> dict[str, Any]:
        inner = {name: holder.state_dict() for name, holder in self.inner.state.items()}
        return {
            "stage_start": self.stage_start,
            "density_frames": self.density_frames,
            "table": self.reward.table.clone(),
            "inner": inner,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        # The "policy" entry (loaded first) rebuilt the members; the newest is
        # trained on with the rest of its state.
        self.inner = self.inner_build(self.config, self.env)
        for name, holder in self.inner.state.items():
            holder.load_state_dict(state["inner"][name])
        self.mixture.members[-1] = self.inner.policy
        self.stage_start = state["stage_start"]
        self.density_frames = state["density_frames"]
        self.reward.set_table(state["table"])


def reward_table(
    config: RunConfig, reward: CellRewardTransform, data: TensorDictBase
) -> torch.Tensor:
    """The reward table of the visits of a rollout ``data`` (``[T]``).

    MSEE: :func:`~torchrl_maxconddiv.density.msee_reward` of the distribution
    of the next states' cells; MaxRényi:
    :func:`~torchrl_maxconddiv.density.renyi_reward` of the distribution of
    the ``(s_t, a_t)`` cells. ``eps``: ``config.density_eps``, else
    ``1 / sqrt(cells)``.
    """
    grid, eps = reward.grid, config.density_eps
    if config.method == "maxrenyi":
        states = grid_cells(data.get("observation"), grid)
        actions, n_actions = action_cells(
            data.get("action"),
            low=reward.action_low,
            high=reward.action_high,
            bins=reward.action_bins,
        )
        n_cells = grid.n_cells * n_actions
        p = cell_distribution(states * n_actions + actions, n_cells)
        eps = default_eps(n_cells) if eps is None else eps
        table = renyi_reward(p, config.renyi_alpha, eps)
        return table.reshape(grid.n_cells, n_actions).float()
    cells = grid_cells(data.get(("next", "observation")), grid)
    p = cell_distribution(cells, grid.n_cells)
    eps = default_eps(grid.n_cells) if eps is None else eps
    return msee_reward(p, eps).float()


def _cell_reward_of(env: EnvBase) -> CellRewardTransform:
    for transform in env.transform:
        if isinstance(transform, CellRewardTransform):
            return transform
    raise ValueError("the mixture methods need a CellRewardTransform in the env.")


def build_mixture(
    config: RunConfig,
    env: EnvBase,
    inner_build: Callable[[RunConfig, EnvBase], Algorithm],
) -> Algorithm:
    """The :class:`Algorithm` of a mixture run whose policies ``inner_build``
    trains (the env's trainer: ``build_dqn`` or ``build_ppo`` call it)."""
    trainer = _MixtureTrainer(config, env, inner_build)
    inner = trainer.inner
    current = _CurrentPolicy(
        trainer.mixture, inner.policy.in_keys, inner.policy.out_keys
    )
    return Algorithm(
        current,
        inner.frames_per_batch,
        trainer.update,
        state={"policy": trainer.mixture, "mixture": trainer},
        collector_kwargs=inner.collector_kwargs,
        frames=trainer.collect_frames,
        eval_policy=trainer.mixture,
        counts=trainer.counts,
        rollouts=trainer.rollouts,
    )
