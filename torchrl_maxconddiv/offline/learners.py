"""Offline learners on an exploration dataset: CQL, IQL and TD3+BC, TorchRL's.

:func:`build_learner` puts together the networks and TorchRL's loss of an
algorithm for an env's observation and action specs; :meth:`Learner.step`
makes one gradient step on a sampled batch. The networks read
``"observation"`` through a fixed :class:`Normalize` (the dataset's mean and
standard deviation), so the same policy acts on the real env.

- ``cql``: :class:`~torchrl.objectives.DiscreteCQLLoss` for one-hot actions
  (DQN's TD(0) loss + ``cql_weight`` x ``logsumexp_a Q(s, a) - Q(s, a_data)``),
  :class:`~torchrl.objectives.CQLLoss` for boxes (MuJoCo);
- ``iql``: :class:`~torchrl.objectives.DiscreteIQLLoss`,
  :class:`~torchrl.objectives.IQLLoss`;
- ``td3bc``: :class:`~torchrl.objectives.TD3BCLoss`, boxes only.

Target networks follow their online ones by
:class:`~torchrl.objectives.SoftUpdate` after every gradient step (TD3+BC:
after every delayed actor step).

CQL evaluates its two Q-networks in a loop (``deactivate_vmap=True``), not
with TorchRL's default ``vmap``: on a CPU, for CQL's 30 sampled actions per
state, the loop's plain matrix products beat ``vmap``'s batched ones (1.19x a
gradient step, ``python -m benchmarks.offline_learners``; no gain for IQL,
TD3+BC or SAC, whose batches are 30x smaller, so they keep ``vmap``), and the
values are the same to float rounding (``tests/test_offline.py``).

Examples:
    >>> from torchrl.data import OneHot
    >>> config = OfflineConfig(algo="cql", hidden=(8,), batch_size=4)
    >>> learner = build_learner(config, 2, OneHot(3), torch.zeros(2), torch.ones(2))
    >>> learner.q_values(torch.zeros(5, 2)).shape
    torch.Size([5, 3])
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.data import Bounded, OneHot, TensorSpec
from torchrl.modules import (
    MLP,
    OneHotCategorical,
    ProbabilisticActor,
    QValueActor,
    TanhModule,
    TanhNormal,
    ValueOperator,
)
from torchrl.objectives import (
    CQLLoss,
    DiscreteCQLLoss,
    DiscreteIQLLoss,
    IQLLoss,
    LossModule,
    SoftUpdate,
    TD3BCLoss,
)

from torchrl_maxconddiv.trainers.config import (
    ConfigError,
    check_choice,
    check_int,
    check_number,
    check_positive,
)

__all__ = [
    "ALGOS",
    "Learner",
    "Normalize",
    "OfflineConfig",
    "LOSS_FUNCTIONS",
    "build_learner",
    "legacy_loss_function",
    "make_mlp",
    "make_qvalue",
    "observation_stats",
]

#: The offline algorithms (``--algo``).
ALGOS = ("cql", "iql", "td3bc")

#: The TD losses of the Q and value networks (``loss_function``).
LOSS_FUNCTIONS = ("l2", "smooth_l1")


def legacy_loss_function(algo: str, discrete: bool) -> str:
    """The TD loss a run saved before ``loss_function`` existed used.

    Discrete CQL (and the online DQN) set ``"l2"``; every other loss took
    TorchRL's class default, ``"smooth_l1"``.
    """
    return "l2" if discrete and algo in ("cql", "dqn") else "smooth_l1"


@dataclass
class OfflineConfig:
    """The options of an offline run (``maxconddiv offline``).

    The defaults are the usual ones of each method's paper (CQL: Kumar et al.
    2020; IQL: Kostrikov et al. 2022; TD3+BC: Fujimoto and Gu 2021) at a
    smaller network; the paper gives none for its CQL.
    """

    #: ``"cql"``, ``"iql"`` or ``"td3bc"`` (continuous actions only).
    algo: Literal["cql", "iql", "td3bc"] = "cql"
    #: Gradient steps.
    steps: int = 10_000
    #: Transitions per gradient step, sampled uniformly from the dataset.
    batch_size: int = 256
    #: Hidden layer widths of every network.
    hidden: tuple[int, ...] = (256, 256)
    #: Adam learning rate of every network.
    lr: float = 3e-4
    #: Discount of the task return.
    gamma: float = 0.99
    #: Target networks: ``target <- (1 - tau) target + tau online``.
    target_tau: float = 0.005
    #: TD loss of the Q and value networks: ``"l2"`` (TorchRL's sota scripts,
    #: the algorithms' papers) or ``"smooth_l1"`` (TorchRL's class default,
    #: whose gradient stops growing at a TD error of 1).
    loss_function: Literal["l2", "smooth_l1"] = "l2"
    #: CQL: weight of the conservative penalty (discrete: ``alpha`` of the
    #: ``logsumexp`` term; continuous: ``CQLLoss(min_q_weight=...)``).
    cql_weight: float = 1.0
    #: IQL: the expectile of the value's loss, in ``[0.5, 1)``.
    iql_expectile: float = 0.7
    #: IQL: the inverse temperature ``beta`` of the advantage weights.
    iql_temperature: float = 3.0
    #: TD3+BC: the ``alpha`` trading the Q term against behaviour cloning.
    td3bc_alpha: float = 2.5
    #: TD3+BC: gradient steps per actor (and target) step.
    td3bc_policy_delay: int = 2
    #: Gradient steps between two evaluations on the real env (``None``:
    #: ``steps // 10``, the issue's protocol); the last step is evaluated too.
    eval_every: int | None = None
    #: Episodes of each evaluation (the policy acting deterministically).
    eval_episodes: int = 5
    #: Seeds the networks, the sampling and (``+ 10_000``) the evaluation env.
    seed: int = 0
    #: ``torch.set_num_threads`` during the run.
    threads: int = 1
    #: Gradient steps between two checkpoints (0: none; a killed run resumes
    #: from its last one).
    checkpoint_every: int = 1_000

    def check(self) -> None:
        """Raises :class:`ConfigError` naming the first bad field."""
        check_choice("algo", self.algo, ALGOS)
        check_int("steps", self.steps, 1)
        check_int("batch_size", self.batch_size, 1)
        if not self.hidden or any(
            not isinstance(h, int) or isinstance(h, bool) or h < 1 for h in self.hidden
        ):
            raise ConfigError("hidden", f"must be positive ints, got {self.hidden!r}.")
        check_positive("lr", self.lr)
        check_number("gamma", self.gamma, high=1.0)
        check_number("target_tau", self.target_tau, high=1.0, closed="(]")
        check_choice("loss_function", self.loss_function, LOSS_FUNCTIONS)
        check_positive("cql_weight", self.cql_weight, allow_zero=True)
        check_number(
            "iql_expectile", self.iql_expectile, low=0.5, high=1.0, closed="[)"
        )
        check_positive("iql_temperature", self.iql_temperature)
        check_positive("td3bc_alpha", self.td3bc_alpha)
        check_int("td3bc_policy_delay", self.td3bc_policy_delay, 1)
        if self.eval_every is not None:
            check_int("eval_every", self.eval_every, 1)
        check_int("eval_episodes", self.eval_episodes, 1)
        check_int("seed", self.seed, 0)
        check_int("threads", self.threads, 1)
        check_int("checkpoint_every", self.checkpoint_every, 0)

    @property
    def evaluation_interval(self) -> int:
        """``eval_every``, or ``steps // 10`` (at least 1)."""
        if self.eval_every is not None:
            return self.eval_every
        return max(1, self.steps // 10)


class Normalize(nn.Module):
    """``(x - loc) / scale`` with fixed buffers (the dataset's statistics).

    Examples:
        >>> Normalize(torch.tensor([1.0]), torch.tensor([2.0]))(torch.tensor([[5.0]]))
        tensor([[2.]])
    """

    def __init__(self, loc: torch.Tensor, scale: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("loc", loc.detach().clone().float())
        self.register_buffer("scale", scale.detach().clone().float())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return (x - self.loc) / self.scale


class _StateAction(nn.Module):
    """``mlp(cat(normalize(obs), action))``: a Q-network of continuous actions."""

    def __init__(self, norm: Normalize, mlp: nn.Module) -> None:
        super().__init__()
        self.norm, self.mlp = norm, mlp

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([self.norm(observation), action], -1))


@dataclass
class Learner:
    """An offline algorithm's modules and its gradient step.

    Attributes:
        policy: acts on ``"observation"`` (evaluate it under
            ``ExplorationType.DETERMINISTIC``).
        loss: TorchRL's loss module (it holds the networks and targets).
        optimizer: one Adam over every trained parameter.
        target_updater: TorchRL's ``SoftUpdate`` of the loss's targets.
        loss_terms: the loss entries summed at every step.
        delayed_terms: summed only every ``delay``-th step (TD3+BC's actor),
            when the targets move too.
    """

    policy: nn.Module
    loss: LossModule
    optimizer: torch.optim.Optimizer
    target_updater: SoftUpdate
    loss_terms: dict[str, float]
    delayed_terms: tuple[str, ...] = ()
    delay: int = 1
    steps_done: int = 0
    _params: list = field(default_factory=list)

    def __post_init__(self) -> None:
        self._params = [p for g in self.optimizer.param_groups for p in g["params"]]

    def step(self, batch: TensorDictBase) -> dict[str, float]:
        """One gradient step on ``batch``; returns its loss terms."""
        self.steps_done += 1
        delayed = self.steps_done % self.delay == 0
        out = self.loss(batch)
        total = sum(w * out.get(k) for k, w in self.loss_terms.items())
        if delayed:
            total = total + sum(out.get(k) for k in self.delayed_terms)
        self.optimizer.zero_grad()
        total.backward()
        self.optimizer.step()
        if delayed:
            self.target_updater.step()
        names = (*self.loss_terms, *(self.delayed_terms if delayed else ()))
        return {f"train/{k}": out.get(k).detach().item() for k in names}

    def q_values(
        self, observation: torch.Tensor, action: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The trained Q-values, read through the loss's own parameters.

        Discrete actions: every action's ``[..., n]`` (``action`` unused);
        continuous: ``Q(observation, action)`` ``[..., 1]``. With several
        Q-networks (IQL, continuous CQL, TD3+BC), their minimum, as the losses
        use it.
        """
        if hasattr(self.loss, "qvalue_network_params"):
            module, params = self.loss.qvalue_network, self.loss.qvalue_network_params
            key = "state_action_value"
        else:  # DiscreteCQLLoss: one value network
            module, params = self.loss.value_network, self.loss.value_network_params
            key = "action_value"
        data = {"observation": observation}
        if action is not None:
            data["action"] = action
        td = TensorDict(data, batch_size=observation.shape[:-1])
        stacked = params.batch_dims > 0
        values = []
        with torch.no_grad():
            for p in params.unbind(0) if stacked else [params]:
                with p.to_module(module):
                    values.append(module(td.clone()).get(key))
        return torch.stack(values).min(0).values

    def state_dict(self) -> dict[str, Any]:
        return {
            "loss": self.loss.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "steps_done": self.steps_done,
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.steps_done = state["steps_done"]


def make_mlp(config: Any, n_in: int, n_out: int) -> MLP:
    """An MLP of ``config.hidden`` ReLU layers."""
    return MLP(
        in_features=n_in,
        out_features=n_out,
        num_cells=list(config.hidden),
        activation_class=nn.ReLU,
    )


def build_learner(
    config: OfflineConfig,
    obs_dim: int,
    action_spec: TensorSpec,
    loc: torch.Tensor,
    scale: torch.Tensor,
    *,
    vmap: bool = False,
) -> Learner:
    """The networks, TorchRL loss, optimiser and target updater of ``config.algo``.

    ``action_spec`` is the env's unbatched action spec: a
    :class:`~torchrl.data.OneHot` (discrete envs) or a
    :class:`~torchrl.data.Bounded` box; ``loc`` / ``scale`` normalise the
    observations (:class:`Normalize`). ``vmap=True``: continuous CQL's Q
    ensemble through TorchRL's ``vmap`` (its default; the benchmark's
    reference) instead of a loop.
    """
    config.check()
    if isinstance(action_spec, OneHot):
        return _discrete(config, obs_dim, action_spec, Normalize(loc, scale))
    if not isinstance(action_spec, Bounded):
        raise TypeError(f"need a one-hot or bounded action spec, got {action_spec}.")
    if config.algo == "td3bc":
        return _td3bc(config, obs_dim, action_spec, Normalize(loc, scale))
    return _continuous(config, obs_dim, action_spec, Normalize(loc, scale), vmap)


def _adam(config: OfflineConfig, loss: LossModule) -> torch.optim.Adam:
    return torch.optim.Adam(loss.parameters(), lr=config.lr)


def _discrete(
    config: OfflineConfig, obs_dim: int, spec: OneHot, norm: Normalize
) -> Learner:
    n = spec.shape[-1]
    if config.algo == "td3bc":
        raise ConfigError("algo", "td3bc needs continuous actions (use cql or iql).")
    q_net = nn.Sequential(norm, make_mlp(config, obs_dim, n))
    if config.algo == "cql":
        actor = QValueActor(q_net, in_keys=["observation"], spec=spec)
        loss = DiscreteCQLLoss(
            actor, loss_function=config.loss_function, action_space=spec
        )
        loss.make_value_estimator(gamma=config.gamma)
        return Learner(
            actor,
            loss,
            _adam(config, loss),
            SoftUpdate(loss, tau=config.target_tau),
            {"loss_qvalue": 1.0, "loss_cql": config.cql_weight},
        )
    logits = TensorDictModule(
        nn.Sequential(norm, make_mlp(config, obs_dim, n)),
        in_keys=["observation"],
        out_keys=["logits"],
    )
    actor = ProbabilisticActor(
        logits,
        in_keys=["logits"],
        out_keys=["action"],
        spec=spec,
        distribution_class=OneHotCategorical,
    )
    qvalue = TensorDictModule(
        q_net, in_keys=["observation"], out_keys=["state_action_value"]
    )
    value = TensorDictModule(
        nn.Sequential(norm, make_mlp(config, obs_dim, 1)),
        in_keys=["observation"],
        out_keys=["state_value"],
    )
    loss = DiscreteIQLLoss(
        actor,
        qvalue,
        value,
        action_space=spec,
        expectile=config.iql_expectile,
        temperature=config.iql_temperature,
        loss_function=config.loss_function,
    )
    loss.make_value_estimator(gamma=config.gamma)
    return Learner(
        actor,
        loss,
        _adam(config, loss),
        SoftUpdate(loss, tau=config.target_tau),
        {"loss_actor": 1.0, "loss_qvalue": 1.0, "loss_value": 1.0},
    )


def make_qvalue(
    config: Any, obs_dim: int, act_dim: int, norm: Normalize
) -> ValueOperator:
    """``Q(observation, action)`` of a box action, as ``"state_action_value"``."""
    q_net = _StateAction(norm, make_mlp(config, obs_dim + act_dim, 1))
    return ValueOperator(q_net, in_keys=["observation", "action"])


def _continuous(
    config: OfflineConfig, obs_dim: int, spec: Bounded, norm: Normalize, vmap: bool
) -> Learner:
    act_dim = spec.shape[-1]
    params = TensorDictModule(
        nn.Sequential(
            norm, make_mlp(config, obs_dim, 2 * act_dim), NormalParamExtractor()
        ),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    actor = ProbabilisticActor(
        params,
        in_keys=["loc", "scale"],
        spec=spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": spec.space.low, "high": spec.space.high},
        return_log_prob=True,
    )
    qvalue = make_qvalue(config, obs_dim, act_dim, norm)
    if config.algo == "cql":
        loss = CQLLoss(
            actor,
            qvalue,
            action_spec=spec,
            min_q_weight=config.cql_weight,
            loss_function=config.loss_function,
            deactivate_vmap=not vmap,
        )
        terms = {"loss_actor": 1.0, "loss_qvalue": 1.0, "loss_cql": 1.0}
        terms["loss_alpha"] = 1.0
    else:
        value = ValueOperator(
            nn.Sequential(norm, make_mlp(config, obs_dim, 1)), in_keys=["observation"]
        )
        loss = IQLLoss(
            actor,
            qvalue,
            value,
            expectile=config.iql_expectile,
            temperature=config.iql_temperature,
            loss_function=config.loss_function,
        )
        terms = {"loss_actor": 1.0, "loss_qvalue": 1.0, "loss_value": 1.0}
    loss.make_value_estimator(gamma=config.gamma)
    return Learner(
        actor,
        loss,
        _adam(config, loss),
        SoftUpdate(loss, tau=config.target_tau),
        terms,
    )


def _td3bc(
    config: OfflineConfig, obs_dim: int, spec: Bounded, norm: Normalize
) -> Learner:
    act_dim = spec.shape[-1]
    actor = TensorDictSequential(
        TensorDictModule(
            nn.Sequential(norm, make_mlp(config, obs_dim, act_dim)),
            in_keys=["observation"],
            out_keys=["param"],
        ),
        TanhModule(in_keys=["param"], out_keys=["action"], spec=spec),
    )
    qvalue = make_qvalue(config, obs_dim, act_dim, norm)
    loss = TD3BCLoss(
        actor,
        qvalue,
        action_spec=spec,
        alpha=config.td3bc_alpha,
        loss_function=config.loss_function,
    )
    loss.make_value_estimator(gamma=config.gamma)
    return Learner(
        actor,
        loss,
        _adam(config, loss),
        SoftUpdate(loss, tau=config.target_tau),
        {"loss_qvalue": 1.0},
        delayed_terms=("loss_actor",),
        delay=config.td3bc_policy_delay,
    )


def observation_stats(
    observations: torch.Tensor, *, eps: float = 1e-3
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean and standard deviation (at least ``eps``) of ``[N, D]`` observations."""
    obs = observations.double()
    std = obs.std(0, unbiased=False) if obs.shape[0] > 1 else torch.ones(obs.shape[1:])
    return obs.mean(0).float(), std.clamp_min(eps).float()
