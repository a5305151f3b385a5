"""Q-learning on the intrinsic reward alone (MountainCar, maze, open grid).

The paper trains a Q-learning agent with discount 0.9 on MaxCondDiv's reward
for the discrete envs (Section 4.2, Appendix B.3); it gives no other
hyper-parameter. This is TorchRL's DQN: a :class:`~torchrl.modules.QValueActor`
(one-hot actions), :class:`~torchrl.modules.EGreedyModule` exploration, a
:class:`~torchrl.data.TensorDictReplayBuffer` on a
:class:`~torchrl.data.LazyTensorStorage`, :class:`~torchrl.objectives.DQNLoss`
with a target network kept by :class:`~torchrl.objectives.SoftUpdate`, and a
:class:`~torchrl.collectors.Collector` over the run's batched env. The loop of
:func:`train_dqn` reads top to bottom; ``docs/training.md`` explains every
option and logged metric.

Examples:
    >>> import tempfile
    >>> config = DQNConfig(env="maze", frames=200, num_envs=2, frames_per_batch=50,
    ...                    init_random_frames=50, eval_steps=50,
    ...                    checkpoint_eval_steps=0, progress_every=0)
    >>> with tempfile.TemporaryDirectory() as out:
    ...     metrics = train_dqn(config, out + "/run")
    >>> metrics["frames"], metrics["method"]
    (200, 'maxconddiv')
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict.nn import TensorDictSequential
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.envs import EnvBase
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, SoftUpdate

from torchrl_maxconddiv.envs import env_facts
from torchrl_maxconddiv.envs.maze import MAZE_SIZE
from torchrl_maxconddiv.trainers.config import (
    MIXTURE_METHODS,
    ConfigError,
    RunConfig,
    batch_frames,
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
from torchrl_maxconddiv.trainers.obs_scaling import check_reward_obs
from torchrl_maxconddiv.trainers.train_env import policy_in_key

__all__ = [
    "DQNConfig",
    "build_dqn",
    "check_dqn_config",
    "make_dqn_optimizer",
    "make_dqn_policy",
    "train_dqn",
]

_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh}


@dataclass
class DQNConfig(RunConfig):
    """DQN on the MaxCondDiv reward. Only ``gamma`` comes from the paper."""

    #: Discount (the paper's Q-learning oracle: 0.9).
    gamma: float = 0.9
    #: Frames per collected batch, all sub-envs together (a multiple of
    #: ``num_envs``).
    frames_per_batch: int = 100
    #: Gradient steps after each batch (100 frames / 25 = one step per 4 frames).
    updates_per_batch: int = 25
    #: Minibatch size sampled from the replay buffer.
    batch_size: int = 128
    #: Replay buffer capacity in frames (the default keeps the paper's whole
    #: 50,000-step budget).
    buffer_size: int = 50_000
    #: Uniform random actions for the first frames (no gradient step before).
    init_random_frames: int = 1_000
    #: Learning rate of ``optimizer``.
    lr: float = 1e-3
    #: ``"adam"`` (Adam at ``lr``) or ``"sgd"`` (plain SGD: ``w -= lr * grad``,
    #: no momentum). With ``q_input="cell_onehot"``, ``loss_function="l2"``,
    #: ``batch_size=1`` and ``max_grad_norm=0``, ``"sgd"`` is tabular Q-learning
    #: with step size ``alpha = 2 * lr`` (``mse_loss``'s gradient is
    #: ``2 (Q - y)``): ``Q[s, a] += 2 lr (r + gamma (1 - terminated) max_a'
    #: Q_target[s', a'] - Q[s, a])`` per sampled transition.
    optimizer: Literal["adam", "sgd"] = "adam"
    #: Hidden layer widths of the Q-network.
    hidden: tuple[int, ...] = (64, 64)
    #: Activation of the hidden layers: ``"relu"`` or ``"tanh"``.
    activation: Literal["relu", "tanh"] = "relu"
    #: What the Q-network reads: ``"coords"``, the observation scaled to
    #: ``[-1, 1]`` through the MLP of ``hidden``; or ``"cell_onehot"`` (maze,
    #: open grid, maze with loops), the one-hot of the agent's cell (400
    #: inputs) through one linear layer, i.e. a table of Q-values (``hidden`` is
    #: then unused), trained by ``optimizer`` (tabular Q-learning with
    #: ``"sgd"``, see there).
    q_input: Literal["coords", "cell_onehot"] = "coords"
    #: The Q-network reads the last ``frame_stack`` observations the networks
    #: see (``"observation_norm"``), concatenated oldest first (TorchRL's
    #: :class:`~torchrl.envs.CatFrames` as ``"observation_stack"``, in the
    #: training and the evaluation env; an episode's first step repeats its
    #: reset observation). 1: the current observation only. Needs
    #: ``q_input="coords"``.
    frame_stack: int = 1
    #: The observations the window divergence (maxconddiv, maxjdiv, kl,
    #: cmmd) sees: ``"raw"`` (as the env gives them, rounded) or ``"scaled"``
    #: (the networks' ``"observation_norm"``: the env's observation box mapped
    #: to ``[-1, 1]``, a fixed affine map, i.e. a kernel width of ``sigma``
    #: times each coordinate's half-range in raw units; the paper does not
    #: say which). The other rewards see the raw ones.
    reward_obs: Literal["raw", "scaled"] = "raw"
    #: Epsilon-greedy: epsilon at the start, at the end, and the frames it takes
    #: to go (linearly) from one to the other.
    eps_init: float = 1.0
    eps_end: float = 0.05
    eps_decay_frames: int = 10_000
    #: Target network update ``target <- (1 - tau) target + tau online`` after
    #: every gradient step (``SoftUpdate``).
    target_tau: float = 0.01
    #: TD loss: ``"smooth_l1"`` (Huber) or ``"l2"``.
    loss_function: Literal["smooth_l1", "l2"] = "smooth_l1"
    #: Gradient norm clipping (0: none).
    max_grad_norm: float = 10.0
    #: How each batch's gradient steps run. ``"fast"``: one replay-buffer draw
    #: for all of them (the same indices as one draw per step), the TD(0) loss
    #: of :class:`~torchrl.objectives.DQNLoss` on plain tensors, a fused
    #: optimiser and one foreach update of the target parameters.
    #: ``"reference"``: one draw and one ``DQNLoss`` call per step, the
    #: per-tensor optimiser and
    #: :class:`~torchrl.objectives.SoftUpdate`. Same results up to float
    #: rounding; ``benchmarks/training.py`` times both.
    update_path: Literal["fast", "reference"] = "fast"

    @property
    def algorithm(self) -> str:
        return "dqn"

    def resolved(self) -> dict[str, Any]:
        return {"frames_per_batch": batch_frames(self.frames_per_batch, self)}

    def check(self) -> None:
        check_dqn_config(self)


def check_dqn_config(config: DQNConfig) -> None:
    """Validates a :class:`DQNConfig`; raises ``ConfigError`` naming the field."""
    check_config(config)
    check_trainer_env(config, "dqn")
    if config.method == "random":
        raise ConfigError("method", "'random' is RandomConfig's, not DQN's.")
    check_number("gamma", config.gamma, high=1.0)
    check_int("frames_per_batch", config.frames_per_batch, 1)
    if config.frames_per_batch % config.num_envs:
        raise ConfigError(
            "frames_per_batch",
            f"must be a multiple of num_envs={config.num_envs}, got "
            f"{config.frames_per_batch}.",
        )
    check_int("updates_per_batch", config.updates_per_batch, 0)
    check_int("batch_size", config.batch_size, 1)
    check_int("buffer_size", config.buffer_size, 1)
    check_int("init_random_frames", config.init_random_frames, 0)
    check_positive("lr", config.lr)
    check_choice("optimizer", config.optimizer, ("adam", "sgd"))
    if not config.hidden or any(not isinstance(h, int) or h < 1 for h in config.hidden):
        raise ConfigError("hidden", f"must be positive ints, got {config.hidden!r}.")
    check_choice("activation", config.activation, tuple(_ACTIVATIONS))
    check_choice("q_input", config.q_input, ("coords", "cell_onehot"))
    if config.q_input == "cell_onehot" and not env_facts(config.env).grid_cells:
        raise ConfigError(
            "q_input", f"'cell_onehot' needs a grid env, not {config.env!r}."
        )
    check_int("frame_stack", config.frame_stack, 1)
    if config.frame_stack > 1 and config.q_input != "coords":
        raise ConfigError(
            "frame_stack",
            f"stacks the scaled observations of q_input='coords', not "
            f"q_input={config.q_input!r}.",
        )
    check_reward_obs(config)
    for name in ("eps_init", "eps_end"):
        check_number(name, getattr(config, name), high=1.0, closed="[]")
    check_int("eps_decay_frames", config.eps_decay_frames, 1)
    check_number("target_tau", config.target_tau, high=1.0, closed="(]")
    check_choice("loss_function", config.loss_function, ("smooth_l1", "l2"))
    check_positive("max_grad_norm", config.max_grad_norm, allow_zero=True)
    check_choice("update_path", config.update_path, ("fast", "reference"))
    check_mixture_budget(config, batch_frames(config.frames_per_batch, config))


def train_dqn(
    config: DQNConfig,
    out: str | os.PathLike,
    *,
    resume: bool = False,
    stop_after_batches: int | None = None,
) -> dict[str, Any] | None:
    """Trains DQN on the intrinsic reward, evaluates it, writes the run folder.

    Args:
        config: the run's options.
        out: the run folder (created; it must be new or empty unless ``resume``).

    Keyword Args:
        resume: continue the unfinished run in ``out`` from its last checkpoint
            that loads (``config`` must be the one in ``out/config.json``; a
            damaged newer checkpoint is skipped with a warning).
        stop_after_batches: stop after this many batches of *this call*, as if
            the process were killed there (no checkpoint is written; the run
            stays unfinished), and return ``None``: for tests of resume.

    Returns:
        the final metrics (also in ``out/metrics.json``), or ``None`` when stopped
        by ``stop_after_batches``.
    """
    return train_loop(
        config, out, build_dqn, resume=resume, stop_after_batches=stop_after_batches
    )


def make_dqn_policy(
    config: DQNConfig, env: EnvBase
) -> tuple[QValueActor, EGreedyModule, TensorDictSequential]:
    """The Q-network actor, its epsilon-greedy module, and both as the policy.

    The Q-network is an MLP from the observation (``policy_in_key(env)``) to one
    value per action; the actor writes the greedy one-hot ``"action"``.
    """
    in_key = policy_in_key(env)
    action_spec = env.action_spec_unbatched
    if config.q_input == "cell_onehot":
        in_key = "observation"  # the integer (row, col), not the scaled one
        n_actions = action_spec.shape[-1]
        q_net = nn.Sequential(
            CellOneHot(MAZE_SIZE), nn.Linear(MAZE_SIZE**2, n_actions, bias=False)
        )
        nn.init.zeros_(q_net[1].weight)
    else:
        q_net = MLP(
            in_features=env.observation_spec[in_key].shape[-1],
            out_features=action_spec.shape[-1],
            num_cells=list(config.hidden),
            activation_class=_ACTIVATIONS[config.activation],
        )
    actor = QValueActor(q_net, in_keys=[in_key], spec=action_spec)
    egreedy = EGreedyModule(
        action_spec,
        eps_init=config.eps_init,
        eps_end=config.eps_end,
        annealing_num_steps=config.eps_decay_frames,
    )
    return actor, egreedy, TensorDictSequential(actor, egreedy)


class CellOneHot(nn.Module):
    """``[..., 2]`` grid positions (row, col), integers as floats, to the
    ``[..., size * size]`` one-hot of the cell ``row * size + col``."""

    def __init__(self, size: int) -> None:
        super().__init__()
        self.size = size

    def forward(self, position: torch.Tensor) -> torch.Tensor:
        cell = position.round().long().clamp(0, self.size - 1)
        index = cell[..., 0] * self.size + cell[..., 1]
        return nn.functional.one_hot(index, self.size * self.size).to(position.dtype)


def build_dqn(config: DQNConfig, env: EnvBase) -> Algorithm:
    """DQN's part of the loop; for ``msee`` and ``maxrenyi`` a mixture of
    DQNs (:func:`~torchrl_maxconddiv.trainers.mixture.build_mixture`)."""
    if config.method in MIXTURE_METHODS:
        return build_mixture(config, env, _build_one_dqn)
    return _build_one_dqn(config, env)


def _build_one_dqn(config: DQNConfig, env: EnvBase) -> Algorithm:
    """One DQN: modules, replay buffer, and the update on a batch."""
    frames_per_batch = batch_frames(config.frames_per_batch, config)
    action_spec = env.action_spec_unbatched

    # The Q-network and the epsilon-greedy policy.
    actor, egreedy, policy = make_dqn_policy(config, env)

    # The loss (TD(0) with a target network), the target updater, the optimiser.
    loss_module = DQNLoss(
        actor,
        loss_function=config.loss_function,
        delay_value=True,
        action_space=action_spec,
    )
    loss_module.make_value_estimator(gamma=config.gamma)
    target_updater = SoftUpdate(loss_module, tau=config.target_tau)
    fast = config.update_path == "fast"
    optimizer = make_dqn_optimizer(config, loss_module.parameters(), fused=fast)

    # The replay buffer (uniform sampling).
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(config.buffer_size))
    steps = (fast_dqn_steps if fast else reference_dqn_steps)(
        config, actor, loss_module, target_updater, optimizer
    )

    def update(batch, frames: int) -> dict[str, float]:
        buffer.extend(batch.reshape(-1))
        # Gradient steps, once the random warm-up frames are in the buffer.
        extra = {}
        if frames > config.init_random_frames and config.updates_per_batch:
            extra["train/loss"] = steps(buffer).mean().item()
        egreedy.step(batch.numel())
        extra["train/epsilon"] = egreedy.eps.item()
        return extra

    return Algorithm(
        policy,
        frames_per_batch,
        update,
        state={
            "policy": policy,
            "loss": loss_module,
            "optimizer": optimizer,
            "buffer": buffer,
        },
        collector_kwargs={"init_random_frames": config.init_random_frames},
    )


def make_dqn_optimizer(config: DQNConfig, params, *, fused: bool = False):
    """``config.optimizer`` at ``config.lr`` (``fused``: the fused kernel)."""
    if config.optimizer == "sgd":
        return torch.optim.SGD(params, lr=config.lr, fused=fused)
    return torch.optim.Adam(params, lr=config.lr, fused=fused)


def reference_dqn_steps(config, actor, loss_module, target_updater, optimizer):
    """``steps(buffer) -> losses``: the gradient steps of one batch, TorchRL's way.

    One ``buffer.sample`` and one :class:`~torchrl.objectives.DQNLoss` call per
    step, then the optimiser and :class:`~torchrl.objectives.SoftUpdate`.
    """

    def steps(buffer) -> torch.Tensor:
        losses = []
        for _ in range(config.updates_per_batch):
            sample = buffer.sample(config.batch_size)
            loss = loss_module(sample)["loss"]
            optimizer.zero_grad()
            loss.backward()
            if config.max_grad_norm:
                nn.utils.clip_grad_norm_(loss_module.parameters(), config.max_grad_norm)
            optimizer.step()
            target_updater.step()
            losses.append(loss.detach())
        return torch.stack(losses)

    return steps


def fast_dqn_steps(config, actor, loss_module, target_updater, optimizer):
    """``steps(buffer) -> losses``: the same gradient steps as
    :func:`reference_dqn_steps`, with fewer operations per step.

    The buffer is sampled once for all steps: a uniform sampler draws
    ``updates * batch_size`` indices from the generator exactly as
    ``updates`` draws of ``batch_size`` do, and the storage does not change
    in between. Each step computes ``DQNLoss``'s TD(0) loss (not double DQN)
    on tensors: ``Q(s)[a]`` against ``r + gamma * (1 - terminated) *
    max_a' Q_target(s')``, the Q-network called directly with the loss
    module's online parameters (the actor's own) and, through
    :func:`torch.func.functional_call`, with its target parameters, which one
    foreach ``lerp_`` moves toward the online ones as ``SoftUpdate`` does.
    """
    if loss_module.double_dqn:
        raise ValueError("update_path='fast' computes DQN's loss, not double DQN's.")
    q_net = actor[0].module
    in_key = actor.in_keys[0]
    prefix = ("module", "0", "module")  # the Q-network inside the actor
    online = loss_module.value_network_params.data
    target = loss_module.target_value_network_params
    target_q = {
        ".".join(key[len(prefix) :]): value
        for key, value in target.items(True, True)
        if key[: len(prefix)] == prefix
    }
    if len(target_q) != len(list(q_net.parameters())):
        raise RuntimeError("the target parameters do not match the Q-network's.")
    weight = 1 - target_updater.eps
    gamma = loss_module.value_estimator.gamma
    params = list(loss_module.parameters())
    distance = {
        "smooth_l1": nn.functional.smooth_l1_loss,
        "l2": nn.functional.mse_loss,
    }[config.loss_function]
    n, size = config.updates_per_batch, config.batch_size

    def steps(buffer) -> torch.Tensor:
        sample = buffer.sample(n * size)
        obs, action = sample.get(in_key), sample.get("action")
        next_obs = sample.get(("next", in_key))
        reward = sample.get(("next", "reward")).squeeze(-1)
        not_terminated = (~sample.get(("next", "terminated"))).squeeze(-1).int()
        losses = torch.empty(n)
        for i in range(n):
            rows = slice(i * size, (i + 1) * size)
            with torch.no_grad():
                next_q = torch.func.functional_call(q_net, target_q, next_obs[rows])
                next_value = next_q.max(-1).values
                td_target = reward[rows] + gamma * not_terminated[rows] * next_value
            chosen = (q_net(obs[rows]) * action[rows]).sum(-1)
            loss = distance(chosen, td_target)
            optimizer.zero_grad()
            loss.backward()
            if config.max_grad_norm:
                nn.utils.clip_grad_norm_(params, config.max_grad_norm, foreach=True)
            optimizer.step()
            target.data.lerp_(online, weight)
            losses[i] = loss.detach()
        return losses

    return steps
