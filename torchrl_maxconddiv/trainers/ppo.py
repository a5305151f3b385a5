"""PPO on the intrinsic reward alone (Hopper, HalfCheetah, Ant).

The paper's PPO oracle for MuJoCo, with its Appendix B Table 3 hyper-parameters
(the defaults of :class:`PPOConfig`), on TorchRL's pieces: a
:class:`~torchrl.collectors.Collector` over the run's batched env, a
``TanhNormal`` :class:`~torchrl.modules.ProbabilisticActor` and a
:class:`~torchrl.modules.ValueOperator`, :class:`~torchrl.objectives.value.GAE`
advantages, :class:`~torchrl.objectives.ClipPPOLoss`, and minibatches drawn
without replacement from a :class:`~torchrl.data.TensorDictReplayBuffer`. The
reward is MaxCondDiv's (``replace_reward=True``); the env's own reward is only
logged. The loop of :func:`train_ppo` reads top to bottom; ``docs/training.md``
explains every option and logged metric.

Examples:
    >>> import tempfile
    >>> config = PPOConfig(env="hopper", frames=40, num_envs=1, traj_length=20,
    ...                    minibatch_size=10, num_epochs=1, hidden=8,
    ...                    eval_steps=20, checkpoint_eval_steps=0,
    ...                    progress_every=0)
    >>> with tempfile.TemporaryDirectory() as out:
    ...     metrics = train_ppo(config, out + "/run")
    >>> metrics["algorithm"], metrics["frames"]
    ('ppo', 40)
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs import EnvBase
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_maxconddiv.trainers.config import (
    MIXTURE_METHODS,
    ConfigError,
    RunConfig,
    check_bool,
    check_choice,
    check_config,
    check_int,
    check_mixture_budget,
    check_number,
    check_positive,
    check_trainer_env,
)
from torchrl_maxconddiv.trainers.loop import Algorithm, train_loop
from torchrl_maxconddiv.trainers.mixture import build_mixture
from torchrl_maxconddiv.trainers.train_env import policy_in_key

__all__ = [
    "PPOConfig",
    "build_ppo",
    "check_ppo_config",
    "make_ppo_modules",
    "train_ppo",
]


@dataclass
class PPOConfig(RunConfig):
    """PPO on the MaxCondDiv reward; defaults from the paper's Table 3.

    ``num_epochs`` is not in Table 3 (10 is TorchRL's and CleanRL's MuJoCo
    default). Table 3's ``layer_num 3`` is read as three linear layers (two
    hidden layers of ``hidden_dim``), ``last_activation None`` as a linear
    output layer; both networks use the same shape.
    """

    env: str = "hopper"
    #: Steps per sub-env in one batch (Table 3 ``traj_length``: 1000, one whole
    #: episode); a batch holds ``traj_length * num_envs`` frames.
    traj_length: int = 1000
    #: Minibatch size (Table 3 ``batch_size``).
    minibatch_size: int = 64
    #: Passes over each batch.
    num_epochs: int = 10
    #: Adam learning rate, actor and critic (Table 3: 3e-4 both).
    lr: float = 3e-4
    #: Discount (Table 3 ``gamma``).
    gamma: float = 0.99
    #: GAE lambda (Table 3 ``lambda``).
    lmbda: float = 0.95
    #: PPO ratio clip (Table 3 ``max_clip``).
    clip_epsilon: float = 0.2
    #: Entropy bonus weight (Table 3 ``entropy_coef``).
    entropy_coef: float = 1e-2
    #: Value loss weight (Table 3 ``critic_coef``); the value loss is squared error.
    critic_coef: float = 0.5
    #: Gradient norm clipping (Table 3 ``max_grad_norm``).
    max_grad_norm: float = 0.5
    #: Standardise the advantages per minibatch (``ClipPPOLoss``'s
    #: ``normalize_advantage``; SB3 and CleanRL do by default, TorchRL does not).
    #: Off by default: the committed MuJoCo runs were made without it
    #: (see docs/results.md for what it changes on HalfCheetah).
    normalize_advantage: bool = False
    #: Hidden width (Table 3 ``hidden_dim``).
    hidden: int = 256
    #: Linear layers per network (Table 3 ``layer_num``), tanh between them.
    num_layers: int = 3
    #: How the minibatch steps run. ``"fast"``: a fused Adam and a foreach
    #: gradient clip over a parameter list made once; ``"reference"``: the
    #: per-tensor Adam and ``clip_grad_norm_`` over ``loss.parameters()`` at
    #: every step. Same results up to float rounding; ``benchmarks/training.py``
    #: times both.
    update_path: Literal["fast", "reference"] = "fast"
    #: ``torch.compile`` the loss (``ClipPPOLoss`` forward). Its compilation
    #: takes tens of seconds on a CPU and pays back only over long runs (see
    #: ``docs/training.md``), so it is off by default.
    compile: bool = False

    @property
    def algorithm(self) -> str:
        return "ppo"

    def resolved(self) -> dict[str, Any]:
        return {"frames_per_batch": self.frames_per_batch}

    def check(self) -> None:
        check_ppo_config(self)

    @property
    def frames_per_batch(self) -> int:
        """``traj_length * num_envs``, capped at the budget."""
        per_env = min(self.traj_length, -(-self.frames // self.num_envs))
        return per_env * self.num_envs


def check_ppo_config(config: PPOConfig) -> None:
    """Validates a :class:`PPOConfig`; raises ``ConfigError`` naming the field."""
    check_config(config)
    check_trainer_env(config, "ppo")
    if config.method == "random":
        raise ConfigError("method", "'random' is RandomConfig's, not PPO's.")
    check_int("traj_length", config.traj_length, 1)
    check_int("minibatch_size", config.minibatch_size, 1)
    check_int("num_epochs", config.num_epochs, 1)
    for name in ("lr", "clip_epsilon", "max_grad_norm"):
        check_positive(name, getattr(config, name))
    for name in ("entropy_coef", "critic_coef"):
        check_positive(name, getattr(config, name), allow_zero=True)
    for name in ("gamma", "lmbda"):
        check_number(name, getattr(config, name), high=1.0, closed="(]")
    check_bool("normalize_advantage", config.normalize_advantage)
    check_int("hidden", config.hidden, 1)
    check_int("num_layers", config.num_layers, 1)
    check_choice("update_path", config.update_path, ("fast", "reference"))
    check_bool("compile", config.compile)
    check_mixture_budget(config, config.frames_per_batch)


def train_ppo(
    config: PPOConfig,
    out: str | os.PathLike,
    *,
    resume: bool = False,
    stop_after_batches: int | None = None,
) -> dict[str, Any] | None:
    """Trains PPO on the intrinsic reward; arguments and result as ``train_dqn``."""
    return train_loop(
        config, out, build_ppo, resume=resume, stop_after_batches=stop_after_batches
    )


def _mlp(in_features: int, out_features: int, config: PPOConfig) -> MLP:
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=[config.hidden] * (config.num_layers - 1),
        activation_class=nn.Tanh,
    )


def make_ppo_modules(
    config: PPOConfig, env: EnvBase
) -> tuple[ProbabilisticActor, ValueOperator]:
    """The actor (a ``TanhNormal`` in the action box) and the state-value critic.

    Both are MLPs of ``num_layers`` linear layers from the observation
    (``policy_in_key(env)``); the actor's last layer gives the normal's ``loc``
    and (through a biased softplus, ``NormalParamExtractor``) its ``scale``.
    """
    in_key = policy_in_key(env)
    obs_dim = env.observation_spec[in_key].shape[-1]
    action_spec = env.action_spec_unbatched
    act_dim = action_spec.shape[-1]
    actor_net = nn.Sequential(
        _mlp(obs_dim, 2 * act_dim, config), NormalParamExtractor()
    )
    policy = ProbabilisticActor(
        TensorDictModule(actor_net, in_keys=[in_key], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={
            "low": action_spec.space.low,
            "high": action_spec.space.high,
        },
        return_log_prob=True,
    )
    value = ValueOperator(_mlp(obs_dim, 1, config), in_keys=[in_key])
    return policy, value


def build_ppo(config: PPOConfig, env: EnvBase) -> Algorithm:
    """PPO's part of the loop; for ``msee`` and ``maxrenyi`` a mixture of
    PPOs (:func:`~torchrl_maxconddiv.trainers.mixture.build_mixture`)."""
    if config.method in MIXTURE_METHODS:
        return build_mixture(config, env, _build_one_ppo)
    return _build_one_ppo(config, env)


def _build_one_ppo(config: PPOConfig, env: EnvBase) -> Algorithm:
    """One PPO: actor, critic, GAE, the loss, the update on a batch."""
    # The actor: a TanhNormal in the action box; the critic: a state value.
    policy, value = make_ppo_modules(config, env)

    # Advantages, the clipped objective, the optimiser (one Adam, one lr).
    advantage = GAE(
        gamma=config.gamma, lmbda=config.lmbda, value_network=value, average_gae=False
    )
    loss_module = ClipPPOLoss(
        policy,
        value,
        clip_epsilon=config.clip_epsilon,
        entropy_bonus=config.entropy_coef > 0,
        entropy_coeff=config.entropy_coef,
        critic_coeff=config.critic_coef,
        loss_critic_type="l2",
        normalize_advantage=config.normalize_advantage,
    )
    fast = config.update_path == "fast"
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=config.lr, fused=fast)
    params = list(loss_module.parameters())

    def loss_of(minibatch):
        out = loss_module(minibatch)
        loss = out["loss_objective"] + out["loss_critic"]
        if "loss_entropy" in out.keys():
            loss = loss + out["loss_entropy"]
        return loss, out.select(*_LOGGED, strict=False).detach()

    if config.compile:
        loss_of = torch.compile(loss_of)

    def clip_gradients():
        if fast:
            nn.utils.clip_grad_norm_(params, config.max_grad_norm, foreach=True)
        else:
            nn.utils.clip_grad_norm_(loss_module.parameters(), config.max_grad_norm)

    # Minibatches: each epoch goes once through the batch, in a random order.
    frames_per_batch = config.frames_per_batch
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(frames_per_batch),
        sampler=SamplerWithoutReplacement(),
        batch_size=config.minibatch_size,
    )

    def update(batch, frames: int) -> dict[str, float]:
        # Epochs of minibatch steps; advantages recomputed before each epoch.
        logs = []
        for _ in range(config.num_epochs):
            with torch.no_grad():
                advantage(batch)
            buffer.extend(batch.reshape(-1))
            for minibatch in buffer:
                loss, logged = loss_of(minibatch)
                optimizer.zero_grad()
                loss.backward()
                clip_gradients()
                optimizer.step()
                logs.append(logged)
        return {
            f"train/{key}": torch.stack([log[key] for log in logs]).mean().item()
            for key in logs[0].keys()
        }

    return Algorithm(
        policy,
        frames_per_batch,
        update,
        state={
            "policy": policy,
            "value": value,
            "optimizer": optimizer,
            "buffer": buffer,
        },
    )


#: ClipPPOLoss outputs logged (means over the batch's minibatch steps).
_LOGGED = (
    "loss_objective",
    "loss_critic",
    "loss_entropy",
    "entropy",
    "kl_approx",
    "clip_fraction",
)
