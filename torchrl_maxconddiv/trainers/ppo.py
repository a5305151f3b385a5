"""PPO on the intrinsic reward alone (Hopper, HalfCheetah, Ant).

The paper's PPO oracle for MuJoCo, with its Appendix B Table 3 hyper-parameters
(the defaults of :class:`PPOConfig`), on TorchRL's pieces: a
:class:`~torchrl.collectors.Collector` over the run's batched env, a
:class:`~torchrl.modules.ProbabilisticActor` and a state-value critic,
:class:`~torchrl.objectives.value.GAE` advantages,
:class:`~torchrl.objectives.ClipPPOLoss`, and minibatches drawn without
replacement from a :class:`~torchrl.data.TensorDictReplayBuffer`. Two variants:
``"paper"`` (default), the public PPO whose option names Table 3 uses
(``seolhokim/Mujoco-Pytorch``): a Gaussian policy with a state-independent
std, normalised and clipped observations, the reward scaled by 1/10, advantages
standardised per batch, a clipped value loss, separate optimisers, one env;
``"tanh_normal"``, this package's first PPO. The reward is the run's intrinsic
one (``replace_reward=True``); the env's own reward is only logged. The loop
of :func:`train_ppo` reads top to bottom; ``docs/training.md`` explains every
option, each behaviour of the paper variant, and where it departs from that
code.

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
from tensordict import TensorDictBase
from tensordict.nn import (
    AddStateIndependentNormalScale,
    InteractionType,
    NormalParamExtractor,
    TensorDictModule,
    TensorDictModuleBase,
    TensorDictSequential,
    interaction_type,
)
from torch import nn
from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
from torchrl.data.replay_buffers import SamplerWithoutReplacement
from torchrl.envs import EnvBase
from torchrl.modules import (
    MLP,
    IndependentNormal,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)
from torchrl.modules.distributions.utils import sample_and_log_prob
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
from torchrl_maxconddiv.trainers.obs_scaling import (
    SCALED_KEY,
    SCALED_REWARD_METHODS,
    ObservationScaler,
    ScaleObservation,
    check_reward_obs,
)
from torchrl_maxconddiv.trainers.train_env import policy_in_key

__all__ = [
    "SCALED_REWARD_METHODS",
    "PPOConfig",
    "TensorActor",
    "build_ppo",
    "check_ppo_config",
    "fast_ppo_loss",
    "make_ppo_loss",
    "make_ppo_modules",
    "train_ppo",
]


@dataclass
class PPOConfig(RunConfig):
    """PPO on the MaxCondDiv reward; defaults from the paper's Table 3.

    Two PPOs (``variant``). ``"paper"`` (the default) is the public PPO whose
    option names Table 3 uses (``seolhokim/Mujoco-Pytorch``), built from
    TorchRL's pieces: a Gaussian policy (no tanh) with a trainable
    state-independent standard deviation, observations normalised by a running
    mean and std (statistics updated after each update) and clipped to
    ``+-obs_clip``, the trained reward times ``reward_scale``, GAE once per
    batch with the advantages standardised over the batch, the value loss
    clipped around the old values, separate actor and critic Adam optimisers
    with their own gradient-norm clipping, one env of ``traj_length`` steps per
    update, ``num_epochs`` passes of ``minibatch_size`` minibatches (the last,
    short one dropped), orthogonal weights and zero biases.
    ``docs/training.md`` lists each behaviour and where it departs from that
    code. ``"tanh_normal"`` is this package's first PPO (the committed MuJoCo
    results before the paper variant): a ``TanhNormal`` policy in the action
    box, raw observations and rewards, GAE before every epoch, one Adam; run
    it with ``num_envs=4`` to have it as it was.

    ``num_epochs`` is not in Table 3 (10 is the reference code's
    ``train_epoch``). Table 3's ``layer_num 3`` is three linear layers (two
    hidden layers of ``hidden_dim``), ``last_activation None`` a linear output
    layer; both networks use the same shape.
    """

    env: str = "hopper"
    #: Sub-envs stepped together. The paper's PPO collects from one env.
    num_envs: int = 1
    #: ``"paper"`` (the reference PPO of Table 3) or ``"tanh_normal"`` (see above).
    variant: Literal["paper", "tanh_normal"] = "paper"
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
    #: PPO ratio clip (Table 3 ``max_clip``); the paper variant also clips the
    #: value around the old value by it, as the reference code does.
    clip_epsilon: float = 0.2
    #: Entropy bonus weight (Table 3 ``entropy_coef``). The paper variant
    #: weighs the mean entropy over action dimensions, as the reference code
    #: does; ``tanh_normal`` the entropy of the whole action.
    entropy_coef: float = 1e-2
    #: Value loss weight (Table 3 ``critic_coef``). The paper variant's value
    #: loss is ``0.5 * critic_coef`` times the squared error (the reference
    #: code's), ``tanh_normal``'s ``critic_coef`` times it.
    critic_coef: float = 0.5
    #: Gradient norm clipping (Table 3 ``max_grad_norm``); the paper variant
    #: clips the actor's and the critic's gradients apart.
    max_grad_norm: float = 0.5
    #: tanh_normal: standardise the advantages per minibatch (``ClipPPOLoss``'s
    #: ``normalize_advantage``). The paper variant always standardises them
    #: over the whole batch.
    normalize_advantage: bool = False
    #: paper: the trained reward is multiplied by this (the reference code's
    #: ``reward / 10``).
    reward_scale: float = 0.1
    #: paper: normalised observations are clipped to ``[-obs_clip, obs_clip]``.
    obs_clip: float = 5.0
    #: paper: the observations the window divergence (maxconddiv, maxjdiv,
    #: kl, cmmd) sees: ``"raw"`` (as the env gives them, rounded) or
    #: ``"scaled"`` (the networks' scaled ones, with the same statistics; the
    #: paper does not say which). The other rewards see the raw ones.
    reward_obs: Literal["raw", "scaled"] = "raw"
    #: The actor and the critic read the last ``frame_stack`` observations,
    #: concatenated oldest first (TorchRL's :class:`~torchrl.envs.CatFrames`
    #: as ``"observation_stack"``, in the training and the evaluation env; an
    #: episode's first step repeats its reset observation): a history the
    #: window reward depends on. 1 (the paper's): the current observation.
    frame_stack: int = 1
    #: Hidden width (Table 3 ``hidden_dim``).
    hidden: int = 256
    #: Linear layers per network (Table 3 ``layer_num``), tanh between them.
    num_layers: int = 3
    #: How the minibatch steps run. ``"fast"``: ``ClipPPOLoss``'s loss
    #: computed on the minibatch's tensors by the same networks
    #: (:func:`fast_ppo_loss`; with ``normalize_advantage`` the loss module
    #: itself), a fused Adam and a foreach gradient clip over parameter lists
    #: made once; ``"reference"``: ``ClipPPOLoss`` on the minibatch, the
    #: per-tensor Adam and ``clip_grad_norm_`` over the parameters at every
    #: step. Same results up to float rounding
    #: (``tests/test_fast_updates.py``); ``benchmarks/training.py`` times both.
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
    check_choice("variant", config.variant, ("paper", "tanh_normal"))
    if config.variant == "paper" and config.normalize_advantage:
        raise ConfigError(
            "normalize_advantage",
            "applies to variant='tanh_normal' only (per minibatch); the paper "
            "variant standardises the advantages over each batch.",
        )
    check_positive("reward_scale", config.reward_scale)
    check_positive("obs_clip", config.obs_clip)
    check_reward_obs(config)
    if config.reward_obs == "scaled" and config.variant != "paper":
        raise ConfigError(
            "reward_obs", "'scaled' needs variant='paper' (its statistics)."
        )
    check_int("frame_stack", config.frame_stack, 1)
    if config.frame_stack > 1 and config.reward_obs == "scaled":
        raise ConfigError(
            "frame_stack",
            "> 1 needs reward_obs='raw': the scaled reward shares the networks' "
            "statistics of one observation.",
        )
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
    mlp = MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=[config.hidden] * (config.num_layers - 1),
        activation_class=nn.Tanh,
    )
    if config.variant == "paper":  # the reference code's initialisation
        for layer in mlp.modules():
            if isinstance(layer, nn.Linear):
                nn.init.orthogonal_(layer.weight)
                nn.init.zeros_(layer.bias)
    return mlp


def make_ppo_modules(
    config: PPOConfig, env: EnvBase
) -> tuple[ProbabilisticActor, TensorDictModuleBase]:
    """The actor and the state-value critic of ``config.variant``.

    Both are MLPs of ``num_layers`` linear layers from the observation
    (``policy_in_key(env)``). ``"paper"``: the observation passes through one
    shared :class:`ObservationScaler` (written as ``"observation_scaled"``);
    the actor's last layer gives an ``IndependentNormal``'s ``loc``, its
    ``scale`` is ``exp`` of a trainable vector (TorchRL's
    ``AddStateIndependentNormalScale``, initialised at 1); actions are not
    squashed (MuJoCo clamps the controls it applies). ``"tanh_normal"``: the
    actor's last layer gives a ``TanhNormal``'s ``loc`` and (through a biased
    softplus, ``NormalParamExtractor``) its ``scale``, in the action box.
    """
    in_key = policy_in_key(env)
    obs_dim = env.observation_spec[in_key].shape[-1]
    action_spec = env.action_spec_unbatched
    act_dim = action_spec.shape[-1]
    if config.variant == "paper":
        scaler = TensorDictModule(
            ObservationScaler(obs_dim, config.obs_clip, _env_stats(env)),
            in_keys=[in_key],
            out_keys=[SCALED_KEY],
        )
        actor_net = TensorDictSequential(
            scaler,
            TensorDictModule(
                _mlp(obs_dim, act_dim, config), in_keys=[SCALED_KEY], out_keys=["loc"]
            ),
            TensorDictModule(
                AddStateIndependentNormalScale(act_dim, scale_mapping="exp"),
                in_keys=["loc"],
                out_keys=["loc", "scale"],
            ),
        )
        policy = ProbabilisticActor(
            actor_net,
            in_keys=["loc", "scale"],
            spec=action_spec,
            distribution_class=IndependentNormal,
            return_log_prob=True,
        )
        value = TensorDictSequential(
            scaler, ValueOperator(_mlp(obs_dim, 1, config), in_keys=[SCALED_KEY])
        )
        return policy, value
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


def make_ppo_loss(
    config: PPOConfig,
    policy: ProbabilisticActor,
    value: TensorDictModuleBase,
    act_dim: int,
) -> ClipPPOLoss:
    """``ClipPPOLoss`` with ``config``'s options (``act_dim``: the action's
    size). The paper variant matches the reference code's losses: the value
    clipped by ``clip_epsilon`` around the old value, ``0.5 * critic_coef``
    times the squared error, and the entropy bonus on the mean entropy over
    action dimensions (``ClipPPOLoss`` takes their sum)."""
    paper = config.variant == "paper"
    return ClipPPOLoss(
        policy,
        value,
        clip_epsilon=config.clip_epsilon,
        entropy_bonus=config.entropy_coef > 0,
        entropy_coeff=config.entropy_coef / (act_dim if paper else 1),
        critic_coeff=config.critic_coef * (0.5 if paper else 1.0),
        loss_critic_type="l2",
        normalize_advantage=config.normalize_advantage,
        clip_value=config.clip_epsilon if paper else None,
    )


def _env_stats(env: EnvBase):
    """The statistics of the env's :class:`ScaleObservation` (``reward_obs=
    "scaled"``), which the networks then share; ``None`` if it has none."""
    transforms = getattr(env, "transform", None)
    if transforms is None:
        return None
    found = [t.stats for t in transforms.modules() if isinstance(t, ScaleObservation)]
    return found[0] if found else None


def build_ppo(config: PPOConfig, env: EnvBase) -> Algorithm:
    """PPO's part of the loop; for ``msee`` and ``maxrenyi`` a mixture of
    PPOs (:func:`~torchrl_maxconddiv.trainers.mixture.build_mixture`)."""
    if config.method in MIXTURE_METHODS:
        return build_mixture(config, env, _build_one_ppo)
    return _build_one_ppo(config, env)


def _build_one_ppo(config: PPOConfig, env: EnvBase) -> Algorithm:
    """One PPO: actor, critic, GAE, the loss, the update on a batch."""
    policy, value = make_ppo_modules(config, env)
    paper = config.variant == "paper"
    advantage = GAE(
        gamma=config.gamma, lmbda=config.lmbda, value_network=value, average_gae=False
    )
    act_dim = env.action_spec_unbatched.shape[-1]
    loss_module = make_ppo_loss(config, policy, value, act_dim)
    fast = config.update_path == "fast"
    if paper:  # the actor's and the critic's parameters apart
        groups = [list(policy.parameters()), list(value.parameters())]
    else:
        groups = [list(loss_module.parameters())]
    optimizers = [torch.optim.Adam(g, lr=config.lr, fused=fast) for g in groups]

    def loss_of(minibatch):
        out = loss_module(minibatch)
        loss = out["loss_objective"] + out["loss_critic"]
        if "loss_entropy" in out.keys():
            loss = loss + out["loss_entropy"]
        return loss, out.select(*_LOGGED, strict=False).detach()

    minibatch_keys = None  # all of the batch's
    if fast and not config.normalize_advantage:
        loss_of = fast_ppo_loss(config, policy, value, loss_module, policy_in_key(env))
        # the buffer copies and indexes only what this loss reads
        keys = loss_module.tensor_keys
        minibatch_keys = [policy_in_key(env), keys.action, keys.sample_log_prob]
        minibatch_keys += [keys.advantage, keys.value_target, keys.value]

    if config.compile:
        loss_of = torch.compile(loss_of)

    def clip_gradients():
        # The actor's loss reaches only actor parameters and the critic's only
        # critic parameters: one backward of their sum gives each group the
        # gradient of its own loss, clipped here apart.
        for group in groups:
            if fast:
                nn.utils.clip_grad_norm_(group, config.max_grad_norm, foreach=True)
            else:
                nn.utils.clip_grad_norm_(group, config.max_grad_norm)

    # Minibatches: each epoch goes once through the batch, in a random order.
    frames_per_batch = config.frames_per_batch
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(frames_per_batch),
        sampler=SamplerWithoutReplacement(drop_last=paper),
        batch_size=config.minibatch_size,
    )
    scalers = [m for m in policy.modules() if isinstance(m, ObservationScaler)]

    def minibatch_steps(logs):
        for minibatch in buffer:
            loss, logged = loss_of(minibatch)
            for optimizer in optimizers:
                optimizer.zero_grad()
            loss.backward()
            clip_gradients()
            for optimizer in optimizers:
                optimizer.step()
            logs.append(logged)

    def for_buffer(batch):
        if minibatch_keys is not None:
            batch = batch.select(*minibatch_keys)
        return batch.reshape(-1)

    def update(batch, frames: int) -> dict[str, float]:
        logs = []
        if paper:
            # reward scale; GAE once; advantages standardised over the batch
            reward = batch.get(("next", "reward"))
            batch.set(("next", "reward"), reward * config.reward_scale)
            with torch.no_grad():
                advantage(batch)
            adv = batch.get("advantage")
            batch.set("advantage", (adv - adv.mean()) / (adv.std() + 1e-3))
            buffer.extend(for_buffer(batch))
            for _ in range(config.num_epochs):
                minibatch_steps(logs)
            scalers[0].update(batch.get(policy_in_key(env)))
        else:
            # epochs of minibatch steps; advantages recomputed before each
            for _ in range(config.num_epochs):
                with torch.no_grad():
                    advantage(batch)
                buffer.extend(for_buffer(batch))
                minibatch_steps(logs)
        return {
            f"train/{key}": torch.stack([log[key] for log in logs]).mean().item()
            for key in logs[0].keys()
        }

    state = {"policy": policy, "value": value, "buffer": buffer}
    if paper:
        state["actor_optimizer"], state["critic_optimizer"] = optimizers
    else:
        state["optimizer"] = optimizers[0]
    return Algorithm(
        policy,
        frames_per_batch,
        update,
        state=state,
        collect_policy=TensorActor(config, policy) if fast else None,
    )


def _tensor_networks(config: PPOConfig, policy, value):
    """``(dist_of, value_of)``: the actor's distribution and the critic's value
    of a ``[B, obs]`` tensor, through the modules (and parameters) of
    :func:`make_ppo_modules`' ``policy`` and ``value``, without tensordicts."""
    params_of = _tensor_actor(config, policy)
    make_dist = _dist_maker(policy)

    def dist_of(obs):
        return make_dist(params_of(obs))

    if config.variant == "paper":
        scaler = policy.module[0].module[0].module
        critic = value.module[1].module  # the ValueOperator's MLP

        def value_of(obs):
            return critic(scaler(obs))

        return dist_of, value_of
    return dist_of, value.module


def _dist_maker(policy: ProbabilisticActor):
    """``make(params) -> distribution``: the actor's distribution (the class
    and keyword arguments of its probabilistic module) of the ``"loc"`` and
    ``"scale"`` tensors in ``params``."""
    head = policy.module[-1]
    dist_class, dist_kwargs = head.distribution_class, dict(head.distribution_kwargs)

    def make(params):
        return dist_class(loc=params["loc"], scale=params["scale"], **dist_kwargs)

    return make


def _tensor_actor(config: PPOConfig, policy):
    """``params_of(obs) -> {key: tensor}``: what the actor's network part of
    :func:`make_ppo_modules` writes (``"observation_scaled"`` for the paper
    variant, ``"loc"``, ``"scale"``), computed on a ``[B, obs]`` tensor."""
    if config.variant == "paper":
        scaler, mlp, scale = (m.module for m in policy.module[0].module)

        def params_of(obs):
            scaled = scaler(obs)
            loc, std = scale(mlp(scaled))
            return {SCALED_KEY: scaled, "loc": loc, "scale": std}

        return params_of
    actor = policy.module[0].module

    def params_of(obs):
        loc, std = actor(obs)
        return {"loc": loc, "scale": std}

    return params_of


class TensorActor(TensorDictModuleBase):
    """The collectors' policy of ``update_path="fast"``: ``policy``'s random
    draw, computed on tensors.

    Under ``InteractionType.RANDOM`` (what a collector sets) it writes what
    :func:`make_ppo_modules`' ``ProbabilisticActor`` writes, with the same
    draw from the same random stream: the networks' outputs, then
    ``sample_and_log_prob`` of the same distribution (reparameterised where
    it can be, as the actor does). The tensordict plumbing of the actor's
    three modules and of the distribution's wrapper is the part of a
    collection step this saves. Under any other interaction type (evaluation
    is deterministic) it calls ``policy`` itself. It holds ``policy``, so
    parameters and weight updates are shared.
    """

    def __init__(self, config: PPOConfig, policy: ProbabilisticActor) -> None:
        super().__init__()
        self.policy = policy
        self.in_keys = list(policy.in_keys)
        self.out_keys = list(policy.out_keys)
        if len(self.in_keys) != 1:
            raise ValueError(f"expected one observation key, got {self.in_keys}.")
        head = policy.module[-1]
        self._params_of = _tensor_actor(config, policy)
        self._make_dist = _dist_maker(policy)
        self._action_key = head.out_keys[0]
        self._log_prob_key = policy.log_prob_keys[0]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if interaction_type() is not InteractionType.RANDOM:
            return self.policy(tensordict)
        outputs = self._params_of(tensordict.get(self.in_keys[0]))
        dist = self._make_dist(outputs)
        action, log_prob = sample_and_log_prob(
            dist, torch.Size(), reparameterize=dist.has_rsample
        )
        outputs[self._action_key] = action
        outputs[self._log_prob_key] = log_prob
        for key, tensor in outputs.items():
            tensordict.set(key, tensor)
        return tensordict


def fast_ppo_loss(
    config: PPOConfig,
    policy: ProbabilisticActor,
    value: TensorDictModuleBase,
    loss_module: ClipPPOLoss,
    in_key: str,
):
    """``loss_of(minibatch) -> (loss, logged)``: ``loss_module``'s loss (the
    sum of its terms) and its logged outputs, on the minibatch's tensors.

    What :class:`~torchrl.objectives.ClipPPOLoss` computes for these options
    (no advantage standardisation in the loss), in the same order and with the
    same random draws: the log-ratio ``w = log pi(a|s) - log pi_old(a|s)``; the
    objective ``-mean(min(e^w A, e^clamp(w, log(1-eps), log(1+eps)) A))`` and the
    share of clamped ``w``; the entropy bonus ``-coef * H`` (``H`` in closed form
    for the Gaussian, one reparameterised sample's ``-log pi`` for the
    tanh-Normal, as the loss does); the critic's ``coef * (target - V)^2``, with
    ``clip_value`` the larger of it and the clipped value's error; each a mean
    over the minibatch. The networks are called on tensors directly
    (:func:`_tensor_networks`): the tensordict plumbing of the loss and of the
    modules is the part of a step that this saves.
    """
    dist_of, value_of = _tensor_networks(config, policy, value)
    keys = loss_module.tensor_keys
    log_prob_key = keys.sample_log_prob
    eps = loss_module.clip_epsilon
    low, high = (-eps).log1p(), eps.log1p()
    entropy_coef = loss_module.entropy_coeff if loss_module.entropy_bonus else None
    critic_coef = loss_module.critic_coeff
    clip_value = loss_module.clip_value
    samples = loss_module.samples_mc_entropy

    def loss_of(minibatch):
        obs = minibatch.get(in_key)
        action = minibatch.get(keys.action)
        old_log_prob = minibatch.get(log_prob_key)
        advantage = minibatch.get(keys.advantage)
        dist = dist_of(obs)
        log_prob = dist.log_prob(action)
        log_weight = (log_prob - old_log_prob).unsqueeze(-1)
        kl_approx = (old_log_prob - log_prob).unsqueeze(-1)
        gain1 = log_weight.exp() * advantage
        clamped = log_weight.clamp(low, high)
        clip_fraction = (clamped != log_weight).to(log_weight.dtype).mean()
        gain2 = clamped.exp() * advantage
        gain = torch.stack([gain1, gain2], -1).min(dim=-1).values
        loss_objective = (-gain).mean()
        logged = {
            "loss_objective": loss_objective.detach(),
            "clip_fraction": clip_fraction.detach(),
            "kl_approx": kl_approx.detach().mean(),
        }
        loss = loss_objective
        if entropy_coef is not None:
            if config.variant == "paper":  # closed form (IndependentNormal)
                entropy = dist.entropy()
            else:  # as ClipPPOLoss: no closed form, one reparameterised draw
                _, draws = sample_and_log_prob(dist, (samples,), reparameterize=True)
                entropy = -draws.mean(0)
            entropy = entropy.unsqueeze(-1)
            loss_entropy = (-entropy_coef * entropy).mean()
            logged["entropy"] = entropy.detach().mean()
            logged["loss_entropy"] = loss_entropy.detach()
        target = minibatch.get(keys.value_target)
        state_value = value_of(obs)
        loss_value = nn.functional.mse_loss(target, state_value, reduction="none")
        if clip_value is not None:
            old_value = minibatch.get(keys.value)
            clipped = (state_value - old_value).clamp(-clip_value, clip_value)
            loss_clipped = nn.functional.mse_loss(
                target, old_value + clipped, reduction="none"
            )
            loss_value = torch.maximum(loss_value, loss_clipped)
        loss_critic = (critic_coef * loss_value).mean()
        logged["loss_critic"] = loss_critic.detach()
        loss = loss + loss_critic
        if entropy_coef is not None:
            loss = loss + loss_entropy
        return loss, logged

    return loss_of


#: ClipPPOLoss outputs logged (means over the batch's minibatch steps).
_LOGGED = (
    "loss_objective",
    "loss_critic",
    "loss_entropy",
    "entropy",
    "kl_approx",
    "clip_fraction",
)
