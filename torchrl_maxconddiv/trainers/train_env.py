"""The envs of a run: the batched training env with its intrinsic reward, and the
evaluation env.

The training env (:func:`make_train_env`) is one batched env::

    TransformedEnv(
        ResumableVectorEnv(name, num_envs)  # make_env's gymnasium envs, or
        | SerialEnv | ParallelEnv(num_envs, ResumableEnv(name)),  # its GymEnvs
        Compose([DoubleToFloat], RoundTransform(2), [SplitPosition],
                [ScaleObservation | ObservationNorm: reward_obs="scaled"],
                <the intrinsic reward, replace_reward=True>,
                RewardSum, StepCounter, [ObservationNorm], [CatFrames]),
    )

which computes what ``make_env(name)`` computes for each sub-env (the float
conversion of MuJoCo observations, rounding, then the reward on the rounded
values), with the transforms applied once to the batch instead of once per
sub-env. The reward is ``config.method``'s
(:func:`~torchrl_maxconddiv.trainers.rewards.make_reward`).
"""

from __future__ import annotations

import functools
from collections.abc import Mapping, Sequence
from typing import Any

import gymnasium as gym
import torch
from torchrl.data import Bounded, OneHot
from torchrl.envs import (
    CatFrames,
    CatTensors,
    Compose,
    EnvBase,
    GymEnv,
    ObservationNorm,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    Transform,
    TransformedEnv,
)
from torchrl.envs.transforms.rnd import RunningMeanStd
from torchrl.envs.utils import RandomPolicy

from torchrl_maxconddiv._compat import gym_env_of, gym_env_state, load_gym_env_state
from torchrl_maxconddiv.envs import (
    env_facts,
    float_transforms,
    gym_env_args,
    make_env,
    position_transforms,
)
from torchrl_maxconddiv.trainers.config import ConfigError, RunConfig
from torchrl_maxconddiv.trainers.obs_scaling import (
    NORM_KEY,
    SCALED_KEY,
    ScaleObservation,
    reward_observation_key,
)
from torchrl_maxconddiv.trainers.rewards import make_reward
from torchrl_maxconddiv.trainers.vector_env import ResumableVectorEnv
from torchrl_maxconddiv.transforms import RoundTransform

__all__ = [
    "ResumableEnv",
    "eval_state_key",
    "frame_stack",
    "make_eval_env",
    "make_probe_env",
    "make_train_env",
    "policy_in_key",
    "random_policy",
]


class ResumableEnv(GymEnv):
    """The ``GymEnv`` of ``make_env(name)``, whose whole state can be read and
    written.

    A sub-env of the run's batched env: :func:`make_env`'s env without its
    transforms (:func:`make_train_env` applies them to the batch, once per
    step instead of once per sub-env: a sub-env with its own
    ``TransformedEnv`` costs a step's worth of TorchRL plumbing more). Its two
    methods reach the gymnasium env inside, also from a
    :class:`~torchrl.envs.ParallelEnv` worker (TorchRL dispatches unknown
    methods of a batched env to its sub-envs): ``env.get_exact_state()``
    returns one state per sub-env, and ``env.set_exact_state(states)`` gives
    sub-env ``index`` its own.

    Args:
        name (str): an env name of :func:`~torchrl_maxconddiv.envs.make_env`.
        index (int, optional): this sub-env's position in the batch. Defaults
            to 0.
        **kwargs: passed to :func:`~torchrl_maxconddiv.envs.gym_env_args`
            (``terminate_when_unhealthy``) and ``GymEnv``.

    Examples:
        >>> env = ResumableEnv("mountaincar")
        >>> _ = env.set_seed(0)
        >>> td = env.reset()
        >>> td["action"] = torch.tensor([0, 0, 1])  # push right
        >>> state = env.get_exact_state()
        >>> first = env.step(td.clone())["next", "observation"]
        >>> _ = [env.step(td.clone()) for _ in range(10)]  # move on
        >>> env.set_exact_state([state])  # back to where it was
        >>> bool((env.step(td.clone())["next", "observation"] == first).all())
        True
    """

    def __init__(self, name: str, index: int = 0, **kwargs: Any) -> None:
        env_id, gym_kwargs = gym_env_args(name, **kwargs)
        super().__init__(env_id, **gym_kwargs)
        self.index = index

    @property
    def gym_env(self) -> gym.Env:
        """The gymnasium env inside."""
        return gym_env_of(self)

    def get_exact_state(self) -> dict[str, Any]:
        """This sub-env's state: gymnasium's (the sub-env has no transforms)."""
        return {"index": self.index, "gym": gym_env_state(self.gym_env)}

    def set_exact_state(self, states: Sequence[Mapping[str, Any]]) -> None:
        """Takes ``states[self.index]`` (one entry per sub-env of the batch).

        A state saved when sub-envs carried ``make_env``'s transforms also
        holds their (empty) state under ``"transforms"``: it is not needed.
        """
        state = states[self.index]
        if state["index"] != self.index:
            raise RuntimeError(
                f"sub-env {self.index} was given the state of sub-env {state['index']}."
            )
        load_gym_env_state(self.gym_env, state["gym"])


def _obs_bounds(env: EnvBase) -> tuple[torch.Tensor, torch.Tensor] | None:
    spec = env.observation_spec["observation"]
    if not isinstance(spec, Bounded):
        return None
    low, high = spec.space.low, spec.space.high
    if not (torch.isfinite(low).all() and torch.isfinite(high).all()):
        return None
    return low, high


def _observation_norm(probe: EnvBase) -> ObservationNorm | None:
    """Maps a bounded observation box to ``[-1, 1]`` (``None`` if unbounded)."""
    bounds = _obs_bounds(probe)
    if bounds is None:
        return None
    low, high = bounds
    return ObservationNorm(
        loc=(low + high) / 2,
        scale=(high - low) / 2,
        in_keys=["observation"],
        out_keys=[NORM_KEY],
        standard_normal=True,
    )


def make_probe_env(config: RunConfig) -> TransformedEnv:
    """One unseeded sub-env of the run's env with ``make_env``'s float
    conversion (and position split), to read the specs the run's transforms
    see."""
    env = ResumableEnv(config.env)
    transforms = [
        *float_transforms(env),
        *position_transforms(config.env, config.observe_position),
    ]
    return TransformedEnv(env, Compose(*transforms))


def make_train_env(
    config: RunConfig, reward: Transform | None = None
) -> TransformedEnv:
    """The run's batched env (see the module docstring), seeded with ``config.seed``.

    ``reward`` is the intrinsic reward transform (default: ``config.method``'s,
    built by :func:`~torchrl_maxconddiv.trainers.rewards.make_reward`), with
    ``replace_reward=True``: ``("next", "reward")`` holds the intrinsic reward,
    ``("next", "extrinsic_reward")`` the env's; ``RewardSum`` keeps their sums
    over the episode (``episode_intrinsic_reward``, ``episode_extrinsic_reward``)
    and ``StepCounter`` its length (``step_count``). Bounded observations (maze,
    MountainCar) are also given in ``[-1, 1]`` as ``"observation_norm"``, which
    the networks read; ``"observation"`` stays as the env gives it. The map
    comes after the reward, or before it with a DQN's ``reward_obs="scaled"``
    (the reward then reads ``"observation_norm"``; the paper PPO's
    ``"scaled"`` puts its running scaling there instead). With a
    ``frame_stack`` > 1 (DQN, PPO), :func:`frame_stack` adds the last observations
    the networks read as ``"observation_stack"``. The reward
    transform is left in training mode (TorchRL puts a transform in eval mode
    when it is attached; ``RNDTransform`` only updates its statistics in
    training mode).
    """
    # (passed only when set: gym_env_args' own default otherwise)
    health = (
        {"terminate_when_unhealthy": True} if config.terminate_when_unhealthy else {}
    )
    factory = functools.partial(ResumableEnv, config.env, **health)
    per_env = [{"index": i} for i in range(config.num_envs)]
    if config.env_backend == "vector":
        batched = ResumableVectorEnv(config.env, config.num_envs, **health)
    elif config.env_backend == "parallel":
        batched = ParallelEnv(config.num_envs, factory, create_env_kwargs=per_env)
    else:
        batched = SerialEnv(config.num_envs, factory, create_env_kwargs=per_env)
    probe = make_probe_env(config)
    if reward is None:
        reward = make_reward(config, probe).transform
    transforms = [*float_transforms(probe.base_env)]
    if config.rounding:
        discrete = env_facts(config.env).discrete
        transforms.append(RoundTransform(2, action_keys=[] if discrete else None))
    transforms += position_transforms(config.env, config.observe_position)
    norm = _observation_norm(probe)
    reward_key = reward_observation_key(config)
    if reward_key == SCALED_KEY:
        # the window divergence reads the PPO's scaled observations; the
        # policy's ObservationScaler shares (and updates) these statistics
        dim = probe.observation_spec["observation"].shape[-1]
        transforms.append(
            ScaleObservation(RunningMeanStd(shape=(dim,)), config.obs_clip)
        )
    norm_first = reward_key == NORM_KEY
    probe.close()
    if norm_first:
        # the window divergence reads the networks' [-1, 1] observations
        if norm is None:
            raise ConfigError(
                "reward_obs",
                f"'scaled' needs a bounded observation box; {config.env!r} has none.",
            )
        transforms.append(norm)
    transforms += [
        reward,
        RewardSum(
            in_keys=["intrinsic_reward", "extrinsic_reward"],
            out_keys=["episode_intrinsic_reward", "episode_extrinsic_reward"],
        ),
        StepCounter(),
    ]
    if norm is not None and not norm_first:
        transforms.append(norm)
    stack = frame_stack(config, "observation" if norm is None else norm.out_keys[0])
    if stack is not None:
        transforms.append(stack)
    env = TransformedEnv(batched, Compose(*transforms))
    reward.train()
    env.set_seed(config.seed)
    return env


def make_eval_env(config: RunConfig, seed: int) -> TransformedEnv:
    """One env for evaluation: ``make_env(name, maxconddiv=False)`` (+ the norm,
    + the frame stack, + the full state as ``"state"`` when the position is
    split off: :func:`eval_state_key`).

    The evaluation counts states only: it needs no intrinsic reward.
    """
    base = make_env(
        config.env,
        seed=None,
        rounding=config.rounding,
        maxconddiv=False,
        observe_position=config.observe_position,
    )
    norm = _observation_norm(base)
    stack = frame_stack(config, "observation" if norm is None else norm.out_keys[0])
    transforms = [t for t in (norm, stack) if t is not None]
    if eval_state_key(config) != "observation":  # the full state, counted
        transforms.append(
            CatTensors(
                ["position", "observation"],
                eval_state_key(config),
                del_keys=False,
                sort=False,
            )
        )
    env = TransformedEnv(base, Compose(*transforms), auto_unwrap=True)
    env.set_seed(seed)
    return env


def eval_state_key(config: RunConfig) -> str:
    """The key of the states the evaluation counts: ``"observation"``, or
    ``"state"`` (position and observation) when ``config.observe_position``
    is false."""
    return "observation" if config.observe_position else "state"


def frame_stack(config: RunConfig, in_key: str) -> CatFrames | None:
    """``CatFrames`` of the last ``config.frame_stack`` (a DQN and PPO option) values of
    ``in_key`` as ``"observation_stack"``, oldest first (a reset fills the
    stack with the reset observation); ``None`` for 1 or no such option. Its
    buffer is part of the env's ``state_dict``, which checkpoints keep."""
    n = getattr(config, "frame_stack", 1)
    if n == 1:
        return None
    return CatFrames(
        N=n, dim=-1, in_keys=[in_key], out_keys=["observation_stack"], padding="same"
    )


def policy_in_key(env: EnvBase) -> str:
    """The observation the networks read: ``"observation_stack"`` (frame
    stacking), else ``"observation_norm"``, if the env has it."""
    keys = env.observation_spec.keys()
    for key in ("observation_stack", NORM_KEY):
        if key in keys:
            return key
    return "observation"


def random_policy(env: EnvBase) -> RandomPolicy:
    """Uniform random actions in the env's (bounded or one-hot) action spec."""
    spec = env.action_spec
    if not isinstance(spec, (Bounded, OneHot)):
        raise TypeError(f"random actions need a bounded or one-hot spec, got {spec}.")
    return RandomPolicy(spec)
