"""The intrinsic reward of each ``--method``: its transform and its learned part.

:func:`make_reward` builds, for a run's config, the reward transform that goes
into the training env (every one on the package's reward contract,
``replace_reward=True``) and, for the rewards that learn (ICM, RND), the
TorchRL :class:`~torchrl.objectives.LossModule` that trains them and its own
optimiser: :class:`IntrinsicReward`. The training loop calls
:meth:`IntrinsicReward.update` on every collected batch and keeps
:meth:`~IntrinsicReward.state_dict` in its checkpoints. A new reward is one more
entry in :data:`REWARDS`.

Examples:
    >>> from torchrl_maxconddiv.trainers import default_config
    >>> from torchrl_maxconddiv.trainers.train_env import make_probe_env
    >>> config = default_config("mountaincar", "icm", reward_hidden=8)
    >>> reward = make_reward(config, make_probe_env(config))
    >>> type(reward.transform).__name__, type(reward.loss).__name__
    ('ICMTransform', 'ICMLoss')
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from torch import nn
from torchrl.envs import EnvBase, Transform
from torchrl.objectives import LossModule

from torchrl_maxconddiv.cell_rewards import CellRewardTransform
from torchrl_maxconddiv.envs import env_facts
from torchrl_maxconddiv.functional import kernel_share
from torchrl_maxconddiv.icm import ICMLoss, ICMModule, ICMTransform
from torchrl_maxconddiv.knn_rewards import RE3Transform, RISETransform
from torchrl_maxconddiv.rnd import make_rnd
from torchrl_maxconddiv.trainers.config import METHODS, RunConfig
from torchrl_maxconddiv.trainers.obs_scaling import reward_observation_key
from torchrl_maxconddiv.transforms import MaxCondDivTransform

__all__ = [
    "REWARDS",
    "IntrinsicReward",
    "KernelRegime",
    "RunningRewardStd",
    "make_reward",
    "register_method",
]


class KernelRegime:
    """The share of non-negligible kernel entries in the windows a run trains
    on (:func:`~torchrl_maxconddiv.functional.kernel_share` of ``x = (s_t,
    a_t)`` at the reward's ``sigma``): per batch, over each sub-env's last
    ``width`` transitions of the batch (the action as collected), and its mean
    over the run's batches (``kernel_share`` in ``metrics.json``).

    Near 0 every sample of a window is isolated at this ``sigma`` and the
    divergence degrades to nearest-neighbour distances.
    """

    def __init__(self, observation_key: str, sigma: float, width: int) -> None:
        self.observation_key, self.sigma, self.width = observation_key, sigma, width
        self.total, self.count = 0.0, 0

    def __call__(self, batch: TensorDictBase) -> float | None:
        """The batch's share (``None`` for a batch of fewer than 2 steps per env)."""
        x = torch.cat(
            [batch.get(self.observation_key), batch.get("action")], -1
        ).double()
        x = x.reshape(-1, *x.shape[-2:]) if x.dim() > 2 else x[None]
        x = x[:, -self.width :]
        if x.shape[1] < 2:
            return None
        share = float(kernel_share(x, self.sigma).mean())
        self.total += share
        self.count += 1
        return share

    @property
    def mean(self) -> float | None:
        return self.total / self.count if self.count else None

    def state_dict(self) -> dict[str, Any]:
        return {"total": self.total, "count": self.count}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.total, self.count = float(state["total"]), int(state["count"])


@dataclass
class IntrinsicReward:
    """A run's intrinsic reward: the env transform and, if it learns, its loss.

    Attributes:
        transform (Transform): appended to the training env; writes
            ``("next", "intrinsic_reward")`` and (``replace_reward``) the reward.
        loss (LossModule, optional): trains the reward's networks on collected
            batches; its ``loss_*`` outputs are summed. ``None``: nothing learns.
        optimizer (torch.optim.Optimizer, optional): ``loss``'s own Adam.
        regime (KernelRegime, optional): the kernel rewards' diagnostic
            (``train/kernel_share``).
    """

    transform: Transform
    loss: LossModule | None = None
    optimizer: torch.optim.Optimizer | None = None
    regime: KernelRegime | None = None

    def update(self, batch: TensorDictBase) -> dict[str, float]:
        """One gradient step of ``loss`` on the batch (flattened); its metrics
        (and the kernel regime's share, for kernel rewards)."""
        metrics = {}
        if self.regime is not None:
            share = self.regime(batch)
            if share is not None:
                metrics["train/kernel_share"] = share
        if self.loss is None:
            return metrics
        out = self.loss(batch.reshape(-1))
        losses = {k: out[k] for k in out.keys() if k.startswith("loss")}
        total = sum(losses.values())
        self.optimizer.zero_grad()
        total.backward()
        self.optimizer.step()
        metrics.update({f"train/reward_{k}": v.item() for k, v in losses.items()})
        metrics["train/reward_loss"] = total.item()
        return metrics

    def run_counts(self) -> dict[str, int]:
        """What the run reports in ``metrics.json`` about its reward:
        ``reward_nonfinite_count``, the non-finite rewards written as 0 (the
        k-NN KL's, ``--method kl``; 0 for the other window divergences), for
        rewards that count them."""
        count = getattr(self.transform, "nonfinite_count", None)
        counts = {} if count is None else {"reward_nonfinite_count": int(count)}
        if self.regime is not None and self.regime.mean is not None:
            counts["kernel_share"] = self.regime.mean
        return counts

    def state_dict(self) -> dict[str, Any]:
        """The loss's parameters and the optimiser's state, the regime's sums."""
        state = {}
        if self.loss is not None:
            state["loss"] = self.loss.state_dict()
            state["optimizer"] = self.optimizer.state_dict()
        if self.regime is not None:
            state["regime"] = self.regime.state_dict()
        return state

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if self.loss is not None:
            self.loss.load_state_dict(state["loss"])
            self.optimizer.load_state_dict(state["optimizer"])
        if self.regime is not None and "regime" in state:  # (older checkpoints)
            self.regime.load_state_dict(state["regime"])


class RunningRewardStd:
    """Scales the trained reward by the running standard deviation of every
    intrinsic reward collected so far (``reward_norm="std"``).

    The statistics are exact over all rewards seen (Chan et al.'s parallel
    update of the mean and the sum of squared deviations, float64); the
    reward is divided, not centred, so its sign and its zero are kept
    (RLeXplore's normalisation; TorchRL's ``VecNorm`` centres, which changes
    what an episodic agent is paid for ending). Each batch is scaled by the
    statistics including it. ``("next", "intrinsic_reward")`` keeps the raw
    values (what is logged).
    """

    def __init__(self, eps: float = 1e-8) -> None:
        self.eps = eps
        self.count, self.mean, self.m2 = 0, 0.0, 0.0

    def update(self, values: torch.Tensor) -> None:
        values = values.detach().double().reshape(-1)
        n = values.numel()
        if n == 0:
            return
        mean = float(values.mean())
        m2 = float(((values - mean) ** 2).sum())
        total = self.count + n
        delta = mean - self.mean
        self.m2 += m2 + delta * delta * self.count * n / total
        self.mean += delta * n / total
        self.count = total

    @property
    def std(self) -> float:
        """The population standard deviation of the rewards seen (0 before two)."""
        return (self.m2 / self.count) ** 0.5 if self.count > 1 else 0.0

    def __call__(self, batch: TensorDictBase) -> None:
        """Updates with the batch's intrinsic rewards, then scales its reward."""
        self.update(batch.get(("next", "intrinsic_reward")))
        batch.get(("next", "reward")).div_(self.std + self.eps)

    def state_dict(self) -> dict[str, Any]:
        return {"count": self.count, "mean": self.mean, "m2": self.m2}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.count, self.mean, self.m2 = state["count"], state["mean"], state["m2"]


def _dims(probe: EnvBase) -> tuple[int, int]:
    return (
        probe.observation_spec["observation"].shape[-1],
        probe.action_spec.shape[-1],
    )


def _window_keys(config: RunConfig) -> dict[str, Any]:
    """The window divergences' observation key with ``reward_obs="scaled"``:
    the paper PPO's scaled observation
    (:class:`~torchrl_maxconddiv.trainers.obs_scaling.ScaleObservation`), the
    DQN's map of the observation box to ``[-1, 1]`` (``"observation_norm"``)."""
    key = reward_observation_key(config)
    return {} if key is None else {"observation_keys": key}


def _regime(transform: MaxCondDivTransform) -> KernelRegime:
    """The kernel regime of what ``transform`` sees: its observation, its
    sigma, its window."""
    (key,) = transform.observation_keys
    return KernelRegime(key, transform.sigma, 2 * transform.tau)


def _maxconddiv(config: RunConfig, probe: EnvBase) -> IntrinsicReward:
    sigma, tau = config.ccsd()
    transform = MaxCondDivTransform(
        tau, sigma, replace_reward=True, split=config.split, **_window_keys(config)
    )
    return IntrinsicReward(transform, regime=_regime(transform))


def _maxjdiv(config: RunConfig, probe: EnvBase) -> IntrinsicReward:
    sigma, tau = config.ccsd()
    transform = MaxCondDivTransform(
        tau,
        sigma,
        replace_reward=True,
        divergence="joint",
        method="exact",
        split=config.split,
        **_window_keys(config),
    )
    return IntrinsicReward(transform, regime=_regime(transform))


def _kl(config: RunConfig, probe: EnvBase) -> IntrinsicReward:
    sigma, tau = config.ccsd()
    transform = MaxCondDivTransform(
        tau,
        sigma,
        replace_reward=True,
        divergence="kl",
        k=config.kl_k,
        **_window_keys(config),
    )
    return IntrinsicReward(transform)


def _cmmd(config: RunConfig, probe: EnvBase) -> IntrinsicReward:
    sigma, tau = config.ccsd()
    transform = MaxCondDivTransform(
        tau,
        sigma,
        replace_reward=True,
        divergence="cmmd",
        lam=config.cmmd_lambda,
        split=config.split,
        **_window_keys(config),
    )
    return IntrinsicReward(transform, regime=_regime(transform))


def _knn_options(config: RunConfig) -> dict[str, Any]:
    return {
        "memory_size": config.knn_memory,
        "hidden": config.reward_hidden,
        "seed": config.seed,
        "replace_reward": True,
    }


def _re3(config: RunConfig, probe: EnvBase) -> IntrinsicReward:
    return IntrinsicReward(RE3Transform(config.knn_k, **_knn_options(config)))


def _rise(config: RunConfig, probe: EnvBase) -> IntrinsicReward:
    transform = RISETransform(
        config.knn_k, alpha=config.rise_alpha, **_knn_options(config)
    )
    return IntrinsicReward(transform)


def _cell_table(config: RunConfig, probe: EnvBase) -> IntrinsicReward:
    """msee, maxrenyi: the mixture driver writes the table (zeros to start)."""
    grid = env_facts(config.env).grid
    spec = probe.action_spec
    if config.method == "msee":
        return IntrinsicReward(
            CellRewardTransform(grid, torch.zeros(grid.n_cells), replace_reward=True)
        )
    if env_facts(config.env).discrete:
        low = high = None
        n_actions = spec.shape[-1]
    else:
        low, high = spec.space.low, spec.space.high
        n_actions = config.renyi_action_bins ** spec.shape[-1]
    transform = CellRewardTransform(
        grid,
        torch.zeros(grid.n_cells, n_actions),
        action_low=low,
        action_high=high,
        action_bins=config.renyi_action_bins,
        replace_reward=True,
    )
    return IntrinsicReward(transform)


def _adam(loss: nn.Module, config: RunConfig) -> torch.optim.Adam:
    return torch.optim.Adam(loss.parameters(), lr=config.reward_lr)


def _icm(config: RunConfig, probe: EnvBase) -> IntrinsicReward:
    obs_dim, act_dim = _dims(probe)
    icm = ICMModule(
        obs_dim,
        act_dim,
        discrete=env_facts(config.env).discrete,
        feature_dim=config.reward_features,
        hidden=config.reward_hidden,
    )
    transform = ICMTransform(icm, eta=config.icm_eta, replace_reward=True)
    loss = ICMLoss(icm, beta=config.icm_beta)
    return IntrinsicReward(transform, loss, _adam(loss, config))


def _rnd(config: RunConfig, probe: EnvBase) -> IntrinsicReward:
    obs_dim, _ = _dims(probe)
    transform, loss = make_rnd(
        obs_dim,
        hidden=config.reward_hidden,
        feature_dim=config.reward_features,
        update_fraction=config.rnd_update_fraction,
        replace_reward=True,
    )
    return IntrinsicReward(transform, loss, _adam(loss, config))


#: ``--method`` name -> builder ``(config, probe env) -> IntrinsicReward``.
#: ``"random"`` runs the random baseline with MaxCondDiv's reward logged.
REWARDS: dict[str, Callable[[RunConfig, EnvBase], IntrinsicReward]] = {
    "maxconddiv": _maxconddiv,
    "maxjdiv": _maxjdiv,
    "kl": _kl,
    "cmmd": _cmmd,
    "re3": _re3,
    "rise": _rise,
    "icm": _icm,
    "rnd": _rnd,
    "msee": _cell_table,
    "maxrenyi": _cell_table,
    "random": _maxconddiv,
}


def register_method(
    name: str, build: Callable[[RunConfig, EnvBase], IntrinsicReward]
) -> None:
    """Makes ``build`` the reward of ``--method name``.

    ``build(config, probe env) -> IntrinsicReward``: its transform must follow
    the package's reward contract with ``replace_reward=True``
    (:class:`~torchrl_maxconddiv.intrinsic.IntrinsicRewardTransform`). The
    name joins :data:`~torchrl_maxconddiv.trainers.config.METHODS`, so
    ``train``, ``compare`` and a command-line parser built afterwards accept
    it; it trains the env's trainer (DQN or PPO) like every other reward.

    Raises:
        ValueError: ``name`` is not an identifier, or is a method already.
    """
    if not isinstance(name, str) or not name.isidentifier():
        raise ValueError(f"name must be an identifier, got {name!r}.")
    if name in REWARDS or name in METHODS:
        raise ValueError(f"method {name!r} exists already.")
    if not callable(build):
        raise TypeError(f"build must be callable, got {type(build).__name__}.")
    REWARDS[name] = build
    METHODS.append(name)


def make_reward(config: RunConfig, probe: EnvBase) -> IntrinsicReward:
    """The :class:`IntrinsicReward` of ``config.method``, sized on ``probe``."""
    return REWARDS[config.method](config, probe)
