"""``make_env``: the paper's environments as TorchRL envs, with MaxCondDiv attached."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch
from torchrl.envs import Compose, DoubleToFloat, GymEnv, Transform, TransformedEnv

from torchrl_maxconddiv.envs.registration import (
    ANT_ID,
    HALFCHEETAH_ID,
    HOPPER_ID,
    MAZE_ID,
    MOUNTAINCAR_ID,
    OPEN_GRID_ID,
)
from torchrl_maxconddiv.transforms import MaxCondDivTransform, RoundTransform

__all__ = ["ENV_NAMES", "PAPER_CCSD", "make_env", "paper_ccsd"]

#: The paper's Table 2: ``(sigma, 2 * tau)`` of the CCSD estimate, per env.
PAPER_CCSD: dict[str, tuple[float, int]] = {
    "thought": (1.0, 50),
    "mountaincar": (0.1, 400),
    "maze": (0.1, 50),
    "hopper": (1.0, 400),
    "halfcheetah": (1.0, 100),
    "ant": (2.0, 50),
}


@dataclass(frozen=True)
class _EnvInfo:
    env_id: str
    discrete: bool  # discrete actions: not rounded
    ccsd: str  # key of PAPER_CCSD
    has_health: bool  # accepts terminate_when_unhealthy


_ENVS: dict[str, _EnvInfo] = {
    "maze": _EnvInfo(MAZE_ID, True, "maze", False),
    "open_grid": _EnvInfo(OPEN_GRID_ID, True, "maze", False),
    "mountaincar": _EnvInfo(MOUNTAINCAR_ID, True, "mountaincar", False),
    "hopper": _EnvInfo(HOPPER_ID, False, "hopper", True),
    "halfcheetah": _EnvInfo(HALFCHEETAH_ID, False, "halfcheetah", False),
    "ant": _EnvInfo(ANT_ID, False, "ant", True),
}

#: The names :func:`make_env` accepts.
ENV_NAMES: tuple[str, ...] = tuple(_ENVS)


def _info(name: str) -> _EnvInfo:
    if name not in _ENVS:
        raise ValueError(f"Unknown env name {name!r}; valid names: {list(ENV_NAMES)}.")
    return _ENVS[name]


def paper_ccsd(name: str) -> tuple[float, int]:
    """The paper's ``(sigma, tau)`` for an env name of :data:`ENV_NAMES`.

    ``tau`` is half Table 2's window ``2 tau``; ``open_grid`` uses the maze's.

    Examples:
        >>> paper_ccsd("mountaincar")
        (0.1, 200)
        >>> paper_ccsd("open_grid") == paper_ccsd("maze")
        True
    """
    sigma, window = PAPER_CCSD[_info(name).ccsd]
    return sigma, window // 2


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
    3. if ``maxconddiv``: :class:`~torchrl_maxconddiv.MaxCondDivTransform`
       ``(tau, sigma, replace_reward=replace_reward)``, with the paper's Table 2
       values (:data:`PAPER_CCSD`) unless ``tau`` / ``sigma`` are given.

    Discrete actions use TorchRL's default one-hot encoding; pass
    ``categorical_action_encoding=True`` for indices. The function is picklable
    (``functools.partial(make_env, "ant", seed=1)`` works as a ``ParallelEnv`` or
    collector constructor), and each call builds a new transform.

    Args:
        name: one of :data:`ENV_NAMES`: ``"maze"``, ``"open_grid"``,
            ``"mountaincar"``, ``"hopper"``, ``"halfcheetah"``, ``"ant"``.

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
    info = _info(name)
    if not maxconddiv and (tau is not None or sigma is not None):
        raise ValueError("tau and sigma are MaxCondDiv options: maxconddiv is False.")
    gym_kwargs = dict(kwargs)
    if info.has_health:
        gym_kwargs["terminate_when_unhealthy"] = bool(terminate_when_unhealthy)
    elif terminate_when_unhealthy:
        raise ValueError(
            f"terminate_when_unhealthy=True: {name!r} has no health condition "
            "(only 'hopper' and 'ant' have one)."
        )
    base = GymEnv(info.env_id, device=device, **gym_kwargs)
    transforms: list[Transform] = []
    if base.observation_spec["observation"].dtype == torch.float64:
        transforms.append(DoubleToFloat(in_keys=["observation"]))
    if rounding:
        action_keys = [] if info.discrete else ["action"]
        transforms.append(RoundTransform(2, action_keys=action_keys))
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
