"""The options of a run (:class:`RunConfig`) and the one set of checks on them.

Every trainer's config (``DQNConfig``, ``PPOConfig``, ``RandomConfig``) extends
:class:`RunConfig`; each check raises :class:`ConfigError` naming the field, so
the command line can name the option. ``docs/training.md`` lists every option.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import math
import types
import typing
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal, get_args, get_origin, get_type_hints

import numpy as np
from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from torchrl_maxconddiv.envs import ENV_NAMES, env_facts, paper_ccsd
from torchrl_maxconddiv.window import SPLITS

__all__ = [
    "COLLECTORS",
    "LOGGERS",
    "METHODS",
    "MIXTURE_METHODS",
    "REMOTE_METHODS",
    "ConfigError",
    "RunConfig",
    "batch_frames",
    "check_bool",
    "check_choice",
    "check_collector",
    "check_config",
    "parse_field",
    "check_int",
    "check_mixture_budget",
    "check_number",
    "check_positive",
]

LOGGERS = ("csv", "tensorboard", "wandb")
#: The intrinsic rewards a run can train on (``--method``), and ``"random"``;
#: a list, which :func:`~torchrl_maxconddiv.trainers.rewards.register_method`
#: extends in place.
METHODS = [
    "maxconddiv",
    "maxjdiv",
    "kl",
    "cmmd",
    "re3",
    "rise",
    "icm",
    "rnd",
    "msee",
    "maxrenyi",
    "random",
]
#: The methods trained as a growing mixture of policies
#: (:mod:`~torchrl_maxconddiv.trainers.mixture`).
MIXTURE_METHODS = ("msee", "maxrenyi")


class ConfigError(ValueError):
    """A bad config value; ``field`` names the option."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = message


# --------------------------------------------------------------- the checks
def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def check_int(field: str, value: Any, low: int) -> None:
    """Raises :class:`ConfigError` unless ``value`` is an int ``>= low``."""
    if not _is_int(value) or value < low:
        raise ConfigError(field, f"must be an integer >= {low}, got {value!r}.")


def check_number(
    field: str,
    value: Any,
    *,
    low: float = 0.0,
    high: float = math.inf,
    closed: str = "()",
) -> None:
    """Raises :class:`ConfigError` unless ``value`` is a finite number in range.

    ``closed`` says which ends belong to the interval: ``"()"`` (the default,
    both open), ``"[)"``, ``"(]"`` or ``"[]"``.
    """
    ok = isinstance(value, (int, float, np.floating)) and not isinstance(value, bool)
    if ok:
        above = value >= low if closed[0] == "[" else value > low
        below = value <= high if closed[1] == "]" else value < high
        ok = math.isfinite(value) and above and below
    if not ok:
        if high == math.inf:
            bound = f">= {low:g}" if closed[0] == "[" else f"> {low:g}"
            raise ConfigError(field, f"must be a finite number {bound}, got {value!r}.")
        interval = f"{closed[0]}{low:g}, {high:g}{closed[1]}"
        raise ConfigError(field, f"must be in {interval}, got {value!r}.")


def check_positive(field: str, value: Any, *, allow_zero: bool = False) -> None:
    """Raises :class:`ConfigError` unless ``value`` is a finite number > 0
    (``>= 0`` with ``allow_zero``)."""
    check_number(field, value, closed="[)" if allow_zero else "()")


def check_choice(field: str, value: Any, choices: Sequence[str]) -> None:
    """Raises :class:`ConfigError` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ConfigError(
            field, f"must be one of {', '.join(map(str, choices))}, got {value!r}."
        )


def check_bool(field: str, value: Any) -> None:
    """Raises :class:`ConfigError` unless ``value`` is ``True`` or ``False``."""
    if not isinstance(value, bool):
        raise ConfigError(field, f"must be true or false, got {value!r}.")


# --------------------------------------------------------------- the config
@dataclass
class RunConfig:
    """The options of a run that do not depend on the algorithm.

    Every trainer's config (``DQNConfig``, ``PPOConfig``, ``RandomConfig``)
    extends this one; ``docs/training.md`` lists them all.
    """

    #: Env name of :func:`torchrl_maxconddiv.envs.make_env`.
    env: str = "mountaincar"
    #: Frames (env steps, summed over the ``num_envs`` sub-envs) to collect;
    #: rounded up to whole batches.
    frames: int = 20_000
    #: Sub-envs stepped together (``frames_per_batch`` counts all of them).
    num_envs: int = 4
    #: How the sub-envs are stepped: ``"vector"`` (one gymnasium
    #: ``SyncVectorEnv`` in one ``GymWrapper``: one TorchRL step for the batch,
    #: the fastest on few cores), ``"serial"`` (:class:`~torchrl.envs.SerialEnv`
    #: of ``GymEnv``, one TorchRL step per sub-env) or ``"parallel"``
    #: (:class:`~torchrl.envs.ParallelEnv`, one process per sub-env). The same
    #: seeds give the same episodes on all three; all resume exactly (see
    #: ``docs/training.md``).
    env_backend: Literal["vector", "serial", "parallel"] = "vector"
    #: Seeds torch, numpy, ``random`` and the envs: sub-env 0 gets ``seed``,
    #: sub-env ``i + 1`` the seed TorchRL's ``set_seed`` chain derives from
    #: sub-env ``i``'s (``torchrl._utils.seed_generator``, not ``seed + i``);
    #: the evaluation env gets ``seed + 10_000``.
    seed: int = 0
    #: The intrinsic reward trained on (``--method``), one of :data:`METHODS`
    #: (see ``docs/training.md``); ``RandomConfig``'s is ``"random"``.
    method: str = "maxconddiv"
    #: Half window of the window divergence (maxconddiv, maxjdiv, kl, cmmd);
    #: ``None``: the paper's Table 2 value.
    tau: int | None = None
    #: Kernel width of the window divergence (maxconddiv, maxjdiv, cmmd);
    #: ``None``: the paper's Table 2 value.
    sigma: float | None = None
    #: kl: the neighbour rank ``k`` of the k-NN conditional KL (``< tau``).
    kl_k: int = 1
    #: cmmd: the ridge ``lambda`` of the conditional MMD (``> 0``).
    cmmd_lambda: float = 0.1
    #: maxconddiv, maxjdiv, cmmd: how each window is cut into former and
    #: current: ``"halves"``, ``"overlap"`` or ``"newest"`` (``docs/transform.md``);
    #: the last two run the exact O(tau^2 d) estimator.
    split: str = "halves"
    #: re3, rise: the ``k`` of the k-NN distance.
    knn_k: int = 3
    #: re3, rise: states each env's k-NN memory keeps.
    knn_memory: int = 1000
    #: rise: the Rényi order ``alpha`` (``> 0``, ``!= 1``).
    rise_alpha: float = 0.5
    #: icm, rnd: hidden width of the reward's networks.
    reward_hidden: int = 256
    #: icm, rnd: feature size of the reward's networks.
    reward_features: int = 64
    #: icm, rnd: Adam learning rate of the reward's own optimiser.
    reward_lr: float = 1e-3
    #: icm: the reward scale ``eta``.
    icm_eta: float = 1.0
    #: icm: the forward loss's weight ``beta`` in ``(0, 1)``.
    icm_beta: float = 0.2
    #: rnd: the share of each batch ``RNDLoss`` trains on, in ``(0, 1]``.
    rnd_update_fraction: float = 0.25
    #: msee, maxrenyi: policies in the mixture, the first of them the uniform
    #: random policy (so ``mixture_policies - 1`` are trained, one after the
    #: other, on equal shares of the budget).
    mixture_policies: int = 5
    #: msee, maxrenyi: steps of the mixture's rollout that estimates its density
    #: before each trained policy; counted in ``frames``.
    density_steps: int = 1_000
    #: msee, maxrenyi: the density's smoothing ``eps`` in the reward; ``None``:
    #: Hazan et al.'s ``1 / sqrt(cells)``.
    density_eps: float | None = None
    #: maxrenyi: the Rényi order ``alpha`` (``> 0``, ``!= 1``).
    renyi_alpha: float = 0.5
    #: maxrenyi: cells per dimension of a box action (continuous envs).
    renyi_action_bins: int = 2
    #: Scale of the trained intrinsic reward: ``"none"``, or ``"std"``, divided
    #: by the running standard deviation of all intrinsic rewards collected
    #: (not centred; :class:`~torchrl_maxconddiv.trainers.rewards.RunningRewardStd`).
    reward_norm: Literal["none", "std"] = "none"
    #: Learn as if every episode end were a truncation: the trained batch's
    #: ``("next", "terminated")`` is set to False (``done`` still ends the
    #: episode), so the value bootstraps through terminal states (a
    #: non-episodic intrinsic return, as RND's paper does). The default keeps
    #: the env's terminations (an intrinsic reward that is positive then
    #: teaches to avoid them).
    terminal_as_truncation: bool = False
    #: Hopper, Ant: the training envs end an episode when the robot falls, as
    #: gymnasium's default does (``make_env``'s default, ``False``, never
    #: ends one before 1,000 steps; ``docs/envs.md``). The evaluation env is
    #: the same either way (no termination), so the visited-state counts of
    #: both settings are comparable.
    terminate_when_unhealthy: bool = False
    #: The paper's observation noise: states (and continuous actions) rounded to
    #: two decimals, before the intrinsic reward sees them.
    rounding: bool = True
    #: MuJoCo envs: the policy and the intrinsic reward see the root's position
    #: (x; Ant: x, y), as ``make_env`` builds them; ``False``: the paper's
    #: observations without it (:class:`~torchrl_maxconddiv.SplitPosition`; the
    #: evaluation still counts cells of the full state).
    observe_position: bool = True
    #: A checkpoint at the first batch boundary after every multiple of this
    #: many frames (and one at the end of training).
    checkpoint_every: int = 5_000
    #: Steps of the final evaluation (the trained policy, ignoring ``done``).
    eval_steps: int = 10_000
    #: Steps of the small evaluation run at every checkpoint (0: none); logged
    #: as ``checkpoint/visited_cells`` etc.
    checkpoint_eval_steps: int = 1_000
    #: How the policy acts at evaluation: ``"random"`` samples as in training
    #: (DQN: epsilon-greedy at its current epsilon; PPO: sampled actions),
    #: ``"deterministic"`` acts greedily (DQN) or with the distribution's mode.
    eval_exploration: Literal["random", "deterministic"] = "random"
    #: ``"csv"`` (TorchRL's ``CSVLogger``, always available), ``"tensorboard"``
    #: or ``"wandb"`` (when installed).
    logger: Literal["csv", "tensorboard", "wandb"] = "csv"
    #: Batches between two progress lines when tqdm is not installed (0: quiet).
    progress_every: int = 20
    #: ``torch.set_num_threads`` during the run: the per-step tensors are tiny,
    #: and extra threads slow them down on a busy machine.
    threads: int = 1
    #: Who steps the envs (``docs/distributed.md``): ``"local"`` (one TorchRL
    #: ``Collector`` in this process), ``"multi"`` (``MultiSyncCollector``, one
    #: process per worker), ``"ray"`` (``RayCollector``, one Ray actor per
    #: worker) or ``"distributed"`` (``DistributedCollector``, torch.distributed
    #: with the ``"mp"`` launcher). The ``num_envs`` sub-envs are split evenly
    #: over the workers, each sub-env with the seed it has locally.
    collector: Literal["local", "multi", "ray", "distributed"] = "local"
    #: Collector workers (``collector`` other than ``"local"``); must divide
    #: ``num_envs``.
    workers: int = 1
    #: ``collector="ray"``: the address of a running Ray cluster
    #: (``ray.init(address=...)``, e.g. ``"auto"`` or ``"10.0.0.1:6379"``);
    #: ``None`` starts a local Ray for the run and stops it at the end.
    ray_address: str | None = None

    @property
    def algorithm(self) -> str:
        """The trainer's name, written in ``config.json``."""
        raise NotImplementedError

    def ccsd(self) -> tuple[float, int]:
        """The ``(sigma, tau)`` used: the given ones, else the paper's."""
        sigma, tau = paper_ccsd(self.env)
        return (
            sigma if self.sigma is None else float(self.sigma),
            tau if self.tau is None else int(self.tau),
        )

    def to_dict(self) -> dict[str, Any]:
        """The config as plain JSON values, with what it resolves to."""
        sigma, tau = self.ccsd()
        return {
            "algorithm": self.algorithm,
            "method": self.method,
            "config": dataclasses.asdict(self),
            "resolved": {"tau": tau, "sigma": sigma, **self.resolved()},
        }

    def resolved(self) -> dict[str, Any]:
        """Derived values the trainer uses (e.g. the effective batch size)."""
        return {}

    def check(self) -> None:
        """Validates every option; raises :class:`ConfigError` naming the field."""
        check_config(self)


def check_config(config: RunConfig) -> None:
    """Validates the shared options; raises :class:`ConfigError` naming the field."""
    check_choice("env", config.env, ENV_NAMES)
    check_int("frames", config.frames, 1)
    check_int("num_envs", config.num_envs, 1)
    check_choice("env_backend", config.env_backend, ("vector", "serial", "parallel"))
    check_int("seed", config.seed, 0)
    check_choice("method", config.method, METHODS)
    if config.tau is not None:
        check_int("tau", config.tau, 1)
    if config.sigma is not None:
        check_positive("sigma", config.sigma)
    check_int("kl_k", config.kl_k, 1)
    if config.method == "kl" and config.kl_k >= config.ccsd()[1]:
        raise ConfigError(
            "kl_k",
            f"must be < tau={config.ccsd()[1]} (a half window's neighbours), "
            f"got {config.kl_k}.",
        )
    check_positive("cmmd_lambda", config.cmmd_lambda)
    check_choice("split", config.split, SPLITS)
    if config.method == "kl" and config.split != "halves":
        raise ConfigError("split", f"must be 'halves' for kl, got {config.split!r}.")
    check_int("knn_k", config.knn_k, 1)
    check_int("knn_memory", config.knn_memory, 1)
    check_positive("rise_alpha", config.rise_alpha)
    if config.rise_alpha == 1:
        raise ConfigError("rise_alpha", "must be != 1 (Rényi order), got 1.")
    check_int("mixture_policies", config.mixture_policies, 2)
    check_int("density_steps", config.density_steps, 1)
    if config.density_eps is not None:
        check_positive("density_eps", config.density_eps)
    check_positive("renyi_alpha", config.renyi_alpha)
    if config.renyi_alpha == 1:
        raise ConfigError("renyi_alpha", "must be != 1 (Rényi order), got 1.")
    check_int("renyi_action_bins", config.renyi_action_bins, 1)
    check_int("reward_hidden", config.reward_hidden, 1)
    check_int("reward_features", config.reward_features, 1)
    check_positive("reward_lr", config.reward_lr)
    check_positive("icm_eta", config.icm_eta)
    check_number("icm_beta", config.icm_beta, high=1.0)
    check_number(
        "rnd_update_fraction", config.rnd_update_fraction, high=1.0, closed="(]"
    )
    check_choice("reward_norm", config.reward_norm, ("none", "std"))
    check_bool("terminal_as_truncation", config.terminal_as_truncation)
    check_bool("terminate_when_unhealthy", config.terminate_when_unhealthy)
    if config.terminate_when_unhealthy and not env_facts(config.env).has_health:
        raise ConfigError(
            "terminate_when_unhealthy",
            f"true needs an env with a health condition (hopper, ant), got "
            f"env={config.env!r}.",
        )
    check_bool("rounding", config.rounding)
    check_bool("observe_position", config.observe_position)
    if not config.observe_position and not env_facts(config.env).position_dims:
        raise ConfigError(
            "observe_position",
            f"false needs an env with a root position in its observation "
            f"(hopper, halfcheetah, ant), got env={config.env!r}.",
        )
    if not config.observe_position and config.method in ("msee", "maxrenyi"):
        raise ConfigError(
            "observe_position",
            f"false: {config.method}'s density counts the evaluation grid's "
            "cells, which need the root position it would no longer see.",
        )
    check_int("checkpoint_every", config.checkpoint_every, 1)
    check_int("eval_steps", config.eval_steps, 1)
    check_int("checkpoint_eval_steps", config.checkpoint_eval_steps, 0)
    check_choice(
        "eval_exploration", config.eval_exploration, ("random", "deterministic")
    )
    check_choice("logger", config.logger, LOGGERS)
    check_int("progress_every", config.progress_every, 0)
    check_int("threads", config.threads, 1)
    check_collector(config)
    if config.logger == "tensorboard" and not _installed("tensorboard"):
        raise ConfigError("logger", "tensorboard is not installed.")
    if config.logger == "wandb" and not _installed("wandb"):
        raise ConfigError("logger", "wandb is not installed.")


def check_mixture_budget(config: RunConfig, frames_per_batch: int) -> None:
    """A mixture method's budget must leave each trained policy one batch."""
    if config.method not in MIXTURE_METHODS:
        return
    trained = config.mixture_policies - 1
    needed = trained * (config.density_steps + frames_per_batch)
    if config.frames < needed:
        raise ConfigError(
            "frames",
            f"{config.method} with mixture_policies={config.mixture_policies} "
            f"needs at least {trained} x (density_steps={config.density_steps} + "
            f"one batch of {frames_per_batch}) = {needed} frames, got "
            f"{config.frames}.",
        )


def check_trainer_env(config: RunConfig, trainer: str) -> None:
    """Raises :class:`ConfigError` (``env``) unless ``trainer`` serves the env."""
    facts = env_facts(config.env)
    if facts.trainer == trainer:
        return
    if trainer == "dqn":
        message = f"DQN needs discrete actions: {config.env!r} is continuous."
    else:
        message = (
            f"this PPO is for the continuous envs: {config.env!r} is discrete "
            "(use DQN)."
        )
    raise ConfigError("env", message)


#: The collectors of ``--collector``.
COLLECTORS = ("local", "multi", "ray", "distributed")
#: The methods whose reward transform runs the same in a worker process as in
#: this one: its state is the per-env window or memory, all of it rebuilt from
#: the config. The others are local-only (:func:`check_collector` says why).
REMOTE_METHODS = ("maxconddiv", "maxjdiv", "cmmd", "re3", "rise", "random")
_LOCAL_ONLY = {
    "icm": "its networks are trained in this process",
    "rnd": "its networks and statistics are trained in this process",
    "kl": "it counts its non-finite rewards inside the env",
    "msee": "the mixture writes its reward table into this process's env",
    "maxrenyi": "the mixture writes its reward table into this process's env",
}


def check_collector(config: RunConfig) -> None:
    """The collector options (``collector``, ``workers``, ``ray_address``);
    raises :class:`ConfigError` naming the field."""
    check_choice("collector", config.collector, COLLECTORS)
    check_int("workers", config.workers, 1)
    address = config.ray_address
    if address is not None and (not isinstance(address, str) or not address):
        raise ConfigError(
            "ray_address", f"must be a non-empty string, got {address!r}."
        )
    if config.collector == "local":
        if config.workers != 1:
            raise ConfigError(
                "workers",
                f"needs a collector other than 'local', got workers={config.workers}.",
            )
    elif config.num_envs % config.workers:
        raise ConfigError(
            "workers",
            f"must divide num_envs={config.num_envs} (each worker steps as many "
            f"sub-envs), got {config.workers}.",
        )
    if address is not None and config.collector != "ray":
        raise ConfigError(
            "ray_address", f"needs collector 'ray', got {config.collector!r}."
        )
    if config.collector == "local":
        return
    if config.method not in REMOTE_METHODS:
        reason = _LOCAL_ONLY.get(
            config.method, "a registered method is built in this process only"
        )
        raise ConfigError(
            "collector",
            f"{config.collector!r} cannot run method {config.method!r} ({reason}); "
            f"use 'local' or one of {', '.join(REMOTE_METHODS)}.",
        )
    if getattr(config, "reward_obs", "raw") == "scaled" and config.algorithm == "ppo":
        # (the paper PPO's running statistics live in this process's policy)
        raise ConfigError(
            "collector",
            f"{config.collector!r} cannot run reward_obs='scaled' (the env's "
            "observation statistics are shared with this process's policy); "
            "use 'local'.",
        )
    if config.collector == "ray" and not _installed("ray"):
        raise ConfigError(
            "collector",
            "'ray' needs Ray: pip install 'torchrl-maxconddiv[distributed]'.",
        )


def _installed(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def batch_frames(per_batch: int, config: RunConfig) -> int:
    """``per_batch`` capped at the budget, as a multiple of ``num_envs``."""
    budget = math.ceil(config.frames / config.num_envs) * config.num_envs
    return min(per_batch, budget)


def _describe(hint: Any) -> str:
    """What a value of a field of type ``hint`` must be, for error lines."""
    options = (
        [a for a in get_args(hint) if a is not type(None)]
        if _is_union(hint)
        else [hint]
    )
    kind = options[0]
    if get_origin(kind) is Literal:
        return f"must be one of {', '.join(get_args(kind))}"
    if get_origin(kind) is tuple:
        return "must be integers separated by commas"
    if kind is bool:
        return "must be true or false"
    return f"must be of type {getattr(kind, '__name__', kind)}"


def parse_field(cls: type, field: str, text: str) -> Any:
    """``text`` as a value of the config field ``field`` of the config class
    ``cls`` (OmegaConf's typed merge); ``ValueError`` saying what it must be.

    ``none`` / ``null`` give ``None`` where the field allows it; a tuple field
    takes comma-separated values (``hidden=32,32``).
    """
    hint = get_type_hints(cls)[field]
    if text.lower() in ("none", "null"):
        text = "null"
    elif get_origin(hint) is tuple and not text.startswith("["):
        text = f"[{text}]"
    if get_origin(hint) is not tuple and text.startswith("["):
        raise ValueError(_describe(hint))
    schema = OmegaConf.structured(cls)
    try:
        merged = OmegaConf.merge(schema, OmegaConf.from_dotlist([f"{field}={text}"]))
        value = merged[field]
    except OmegaConfBaseException:
        raise ValueError(_describe(hint)) from None
    return tuple(value) if get_origin(hint) is tuple else value


def _is_union(hint: Any) -> bool:
    return get_origin(hint) in (typing.Union, types.UnionType)
