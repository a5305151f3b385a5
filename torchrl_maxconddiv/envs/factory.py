"""``make_env``: the paper's environments as TorchRL envs, with MaxCondDiv attached."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torchrl.envs import Compose, DoubleToFloat, GymEnv, Transform, TransformedEnv

from torchrl_maxconddiv.envs.maze import MAZE_SIZE
from torchrl_maxconddiv.envs.registration import (
    ANT_ID,
    HALFCHEETAH_ID,
    HOPPER_ID,
    MAZE_ID,
    MAZE_LOOPS_ID,
    MOUNTAINCAR_ID,
    OPEN_GRID_ID,
)
from torchrl_maxconddiv.grid import Grid
from torchrl_maxconddiv.transforms import (
    MaxCondDivTransform,
    RoundTransform,
    SplitPosition,
)

__all__ = [
    "CONTINUOUS_ENVS",
    "DISCRETE_ENVS",
    "ENV_FACTS",
    "ENV_NAMES",
    "PAPER_CCSD",
    "EnvFacts",
    "env_facts",
    "float_transforms",
    "full_state",
    "gym_env_args",
    "make_env",
    "paper_ccsd",
    "position_transforms",
]


@dataclass(frozen=True)
class EnvFacts:
    """What the package knows about one env name: every table reads this one.

    Attributes:
        env_id (str): the gymnasium id (see ``docs/envs.md``).
        discrete (bool): discrete (one-hot) actions, which are never rounded.
        trainer (str): the paper's oracle for it: ``"dqn"`` (Q-learning) or
            ``"ppo"``.
        sigma (float): the kernel width of the paper's Table 2.
        window (int): Table 2's window ``2 tau``.
        has_health (bool): accepts ``terminate_when_unhealthy``.
        grid_cells (bool): a grid world (one observation per cell).
        grid (Grid): the evaluation grid (``docs/evaluation.md``): the state
            dimensions counted and their cells.
        task (str): the env's own signal in the evaluation metrics:
            ``"flag_rate"``, ``"maze"``, ``"open_grid"`` (coverage of the
            free cells), ``"x_displacement"`` or ``"xy_distance"``.
        layout (str): a grid world's ``MazeEnv`` layout (a key of
            :data:`~torchrl_maxconddiv.envs.maze.LAYOUT_WALLS`: the walls its
            coverage counts the free cells of); ``""`` elsewhere.
        position_dims (int): how many leading observation entries are the
            root's position (x; Ant: x, y), which the paper's observations
            leave out (``make_env(observe_position=False)``); 0: none.
    """

    env_id: str
    discrete: bool
    trainer: str
    sigma: float
    window: int
    has_health: bool = False
    grid_cells: bool = False
    grid: Grid | None = None
    task: str = ""
    layout: str = ""
    position_dims: int = 0


_CELLS = Grid((0, 1), (-0.5, -0.5), (19.5, 19.5), (MAZE_SIZE, MAZE_SIZE))
#: The env names of :func:`make_env` and their facts.
ENV_FACTS: dict[str, EnvFacts] = {
    # grid: (row, col), one cell per integer position.
    "maze": EnvFacts(
        MAZE_ID,
        True,
        "dqn",
        0.1,
        50,
        grid_cells=True,
        grid=_CELLS,
        task="maze",
        layout="maze",
    ),
    "open_grid": EnvFacts(
        OPEN_GRID_ID,
        True,
        "dqn",
        0.1,
        50,
        grid_cells=True,
        grid=_CELLS,
        task="open_grid",
        layout="open",
    ),
    # grid: (x, v), gymnasium's observation bounds.
    "mountaincar": EnvFacts(
        MOUNTAINCAR_ID,
        True,
        "dqn",
        0.1,
        400,
        grid=Grid((0, 1), (-1.2, -0.07), (0.6, 0.07), (12, 11)),
        task="flag_rate",
    ),
    # grid: obs[0] = root x (qpos[0]), obs[6] = root x velocity (qvel[0]).
    "hopper": EnvFacts(
        HOPPER_ID,
        False,
        "ppo",
        1.0,
        400,
        has_health=True,
        grid=Grid((0, 6), (-15.0, -5.0), (15.0, 5.0), (20, 15)),
        task="x_displacement",
        position_dims=1,
    ),
    # grid: obs[0] = root x (qpos[0]), obs[9] = root x velocity (qvel[0]).
    "halfcheetah": EnvFacts(
        HALFCHEETAH_ID,
        False,
        "ppo",
        1.0,
        100,
        grid=Grid((0, 9), (-50.0, -5.0), (50.0, 5.0), (20, 15)),
        task="x_displacement",
        position_dims=1,
    ),
    # grid: obs[0], obs[1] = torso x, y (qpos[0], qpos[1]).
    "ant": EnvFacts(
        ANT_ID,
        False,
        "ppo",
        2.0,
        50,
        has_health=True,
        grid=Grid((0, 1), (-20.0, -20.0), (20.0, 20.0), (20, 20)),
        task="xy_distance",
        position_dims=2,
    ),
    # not in the paper: the maze with 20 walls removed (loops), the maze's
    # Table 2 values and evaluation
    "maze_loops": EnvFacts(
        MAZE_LOOPS_ID,
        True,
        "dqn",
        0.1,
        50,
        grid_cells=True,
        grid=_CELLS,
        task="maze",
        layout="loops",
    ),
}

#: The names :func:`make_env` accepts.
ENV_NAMES: tuple[str, ...] = tuple(ENV_FACTS)
#: Names with discrete actions (DQN's), and with continuous ones (PPO's).
DISCRETE_ENVS: tuple[str, ...] = tuple(n for n, f in ENV_FACTS.items() if f.discrete)
CONTINUOUS_ENVS: tuple[str, ...] = tuple(
    n for n, f in ENV_FACTS.items() if not f.discrete
)

#: The paper's Table 2: ``(sigma, 2 * tau)`` of the CCSD estimate, per env of the
#: paper (read from :data:`ENV_FACTS`; ``open_grid`` and ``maze_loops`` are not
#: in the paper).
PAPER_CCSD: dict[str, tuple[float, int]] = {
    "thought": (1.0, 50),
    **{
        name: (facts.sigma, facts.window)
        for name, facts in ENV_FACTS.items()
        if name not in ("open_grid", "maze_loops")
    },
}


def env_facts(name: str) -> EnvFacts:
    """The :class:`EnvFacts` of ``name``; ``ValueError`` naming the valid ones.

    Examples:
        >>> env_facts("ant").trainer, env_facts("maze").discrete
        ('ppo', True)
    """
    if name not in ENV_FACTS:
        raise ValueError(f"Unknown env name {name!r}; valid names: {list(ENV_NAMES)}.")
    return ENV_FACTS[name]


def paper_ccsd(name: str) -> tuple[float, int]:
    """The paper's ``(sigma, tau)`` for an env name of :data:`ENV_NAMES`.

    ``tau`` is half Table 2's window ``2 tau``; ``open_grid`` and
    ``maze_loops`` use the maze's.

    Examples:
        >>> paper_ccsd("mountaincar")
        (0.1, 200)
        >>> paper_ccsd("open_grid") == paper_ccsd("maze")
        True
    """
    facts = env_facts(name)
    return facts.sigma, facts.window // 2


def gym_env_args(
    name: str, *, terminate_when_unhealthy: bool = False, **kwargs: Any
) -> tuple[str, dict[str, Any]]:
    """The gymnasium id and the ``GymEnv`` keyword arguments of ``name``'s env.

    What :func:`make_env` builds its ``GymEnv`` with (``kwargs`` pass
    through); ``terminate_when_unhealthy`` as there.

    Examples:
        >>> gym_env_args("hopper")
        ('MaxCondDiv/Hopper-v0', {'terminate_when_unhealthy': False})
    """
    info = env_facts(name)
    gym_kwargs = dict(kwargs)
    if info.has_health:
        gym_kwargs["terminate_when_unhealthy"] = bool(terminate_when_unhealthy)
    elif terminate_when_unhealthy:
        raise ValueError(
            f"terminate_when_unhealthy=True: {name!r} has no health condition "
            "(only 'hopper' and 'ant' have one)."
        )
    return info.env_id, gym_kwargs


def float_transforms(env) -> list[Transform]:
    """``[DoubleToFloat(["observation"])]`` if ``env`` gives float64 observations
    (gymnasium's MuJoCo envs), else ``[]``: the first of :func:`make_env`'s
    transforms."""
    if env.observation_spec["observation"].dtype == torch.float64:
        return [DoubleToFloat(in_keys=["observation"])]
    return []


def full_state(tensordict) -> torch.Tensor:
    """The full state of a (root or ``"next"``) tensordict: its
    ``"observation"``, with the ``"position"`` that
    :class:`~torchrl_maxconddiv.SplitPosition` moved out put back in front
    (the layout the evaluation grids index)."""
    obs = tensordict.get("observation")
    position = tensordict.get("position", None)
    if position is None:
        return obs
    return torch.cat([position.to(obs.dtype), obs], dim=-1)


def position_transforms(name: str, observe_position: bool) -> list[Transform]:
    """``[SplitPosition(dims)]`` when ``observe_position`` is false (the root's
    position leaves ``"observation"`` for ``"position"``), else ``[]``.

    ``ValueError`` for an env with no position in its observation (every env
    but ``"hopper"``, ``"halfcheetah"`` and ``"ant"``).
    """
    if observe_position:
        return []
    dims = env_facts(name).position_dims
    if dims == 0:
        with_position = [n for n, f in ENV_FACTS.items() if f.position_dims]
        raise ValueError(
            f"observe_position=False: {name!r} has no root position in its "
            f"observation (only {with_position} have one)."
        )
    return [SplitPosition(dims)]


def make_env(
    name: str,
    *,
    seed: int | None = 0,
    rounding: bool = True,
    maxconddiv: bool = True,
    tau: int | None = None,
    sigma: float | None = None,
    replace_reward: bool = True,
    terminate_when_unhealthy: bool = False,
    observe_position: bool = True,
    device: str = "cpu",
    **kwargs: Any,
) -> TransformedEnv:
    """Builds one of the paper's environments as a TorchRL env, ready to explore.

    The env is ``GymEnv(<id>)`` (ids in ``docs/envs.md``) followed, in order, by

    1. ``DoubleToFloat(["observation"])`` for the MuJoCo envs (gymnasium gives
       float64 observations there; policies are float32);
    2. if ``rounding``: :class:`~torchrl_maxconddiv.RoundTransform` ``(2)``, the
       paper's noise (observations and continuous actions to two decimals;
       discrete actions are left alone);
    3. if not ``observe_position``: :class:`~torchrl_maxconddiv.SplitPosition`,
       which moves the root's position out of ``"observation"`` into
       ``"position"`` (the paper's observations);
    4. if ``maxconddiv``: :class:`~torchrl_maxconddiv.MaxCondDivTransform`
       ``(tau, sigma, replace_reward=replace_reward)``, with the paper's Table 2
       values (:data:`PAPER_CCSD`) unless ``tau`` / ``sigma`` are given.

    Discrete actions use TorchRL's default one-hot encoding; pass
    ``categorical_action_encoding=True`` for indices. The function is picklable
    (``functools.partial(make_env, "ant", seed=1)`` works as a ``ParallelEnv`` or
    collector constructor), and each call builds a new transform.

    Args:
        name: one of :data:`ENV_NAMES`: ``"maze"``, ``"open_grid"``,
            ``"maze_loops"``, ``"mountaincar"``, ``"hopper"``, ``"halfcheetah"``,
            ``"ant"``.

    Keyword Args:
        seed: passed to ``env.set_seed`` (``None``: not seeded). Default 0.
        rounding: add the two-decimal rounding. Default ``True``.
        maxconddiv: add the intrinsic reward. Default ``True``.
        tau: half window of the CCSD estimate; default from :data:`PAPER_CCSD`.
        sigma: kernel width; default from :data:`PAPER_CCSD`.
        replace_reward: ``("next", "reward")`` holds the intrinsic reward and the
            env's reward moves to ``("next", "extrinsic_reward")`` (reward-free
            training). Default ``True``.
        terminate_when_unhealthy: for ``"hopper"`` and ``"ant"``, end the episode
            when the robot falls (gymnasium's default is ``True``; ours is
            ``False``, see ``docs/envs.md``). The other envs have no health
            condition: ``True`` raises ``ValueError`` there.
        observe_position: for the MuJoCo envs, keep the root's position (x;
            Ant: x, y) in ``"observation"``, where the policy and the reward
            see it (default ``True``, see ``docs/envs.md``); ``False`` moves
            it to ``"position"`` (gymnasium's and the paper's observations:
            Hopper 11-d, HalfCheetah 17-d, Ant 27-d). The other envs have no
            position there: ``False`` raises ``ValueError``.
        device: the env's device. Default ``"cpu"``.
        **kwargs: passed to ``GymEnv`` (its own options, e.g.
            ``categorical_action_encoding``, and gymnasium ``make`` kwargs, e.g.
            ``reset_noise_scale``).

    Examples:
        >>> env = make_env("maze", seed=0)
        >>> rollout = env.rollout(3)
        >>> rollout["observation"].shape, rollout["action"].shape
        (torch.Size([3, 2]), torch.Size([3, 4]))
        >>> sorted(rollout["next"].keys())  # doctest: +NORMALIZE_WHITESPACE
        ['done', 'extrinsic_reward', 'intrinsic_reward', 'observation', 'reward',
         'terminated', 'truncated']
        >>> make_env("ant", maxconddiv=False).observation_spec["observation"].shape
        torch.Size([29])
    """
    info = env_facts(name)
    if not maxconddiv and (tau is not None or sigma is not None):
        raise ValueError("tau and sigma are MaxCondDiv options: maxconddiv is False.")
    env_id, gym_kwargs = gym_env_args(
        name, terminate_when_unhealthy=terminate_when_unhealthy, **kwargs
    )
    base = GymEnv(env_id, device=device, **gym_kwargs)
    transforms: list[Transform] = float_transforms(base)
    if rounding:
        action_keys = [] if info.discrete else ["action"]
        transforms.append(RoundTransform(2, action_keys=action_keys))
    transforms += position_transforms(name, observe_position)
    if maxconddiv:
        paper_sigma, paper_tau = paper_ccsd(name)
        transforms.append(
            MaxCondDivTransform(
                paper_tau if tau is None else tau,
                paper_sigma if sigma is None else sigma,
                replace_reward=replace_reward,
            )
        )
    env = TransformedEnv(base, Compose(*transforms))
    if seed is not None:
        env.set_seed(seed)
    return env
