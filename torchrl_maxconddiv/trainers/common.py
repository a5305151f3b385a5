"""What every trainer shares: the run's config, env, checkpoints, logs and evaluation.

The trainers (:mod:`~torchrl_maxconddiv.trainers.dqn`,
:mod:`~torchrl_maxconddiv.trainers.ppo`,
:mod:`~torchrl_maxconddiv.trainers.random_baseline`) keep their loop in view and
call the helpers of this module for the rest. ``docs/training.md`` describes the
run folder, every logged metric and the checkpoint design.

The env of a run (:func:`make_train_env`) is one batched env::

    TransformedEnv(
        SerialEnv | ParallelEnv(num_envs, ResumableEnv(make_env(name, rounding=False,
                                                                maxconddiv=False))),
        Compose(RoundTransform(2), MaxCondDivTransform(tau, sigma,
                replace_reward=True), RewardSum, StepCounter, ObservationNorm),
    )

which computes what ``make_env(name)`` computes for each sub-env (rounding, then
MaxCondDiv on the rounded values), with one batched window update for all
sub-envs instead of one per sub-env (2.2x faster on MountainCar with 4 envs).
"""

from __future__ import annotations

import copy
import csv
import dataclasses
import functools
import importlib.util
import json
import math
import os
import random
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import gymnasium as gym
import numpy as np
import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, OneHot
from torchrl.envs import (
    Compose,
    EnvBase,
    ObservationNorm,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType, RandomPolicy, set_exploration_type

from torchrl_maxconddiv.envs import ENV_NAMES, make_env, paper_ccsd
from torchrl_maxconddiv.evaluation import (
    EVAL_GRIDS,
    cell_indices,
    evaluate_episodes,
    rollout_episodes,
)
from torchrl_maxconddiv.transforms import MaxCondDivTransform, RoundTransform

try:  # optional: only for its bar
    from tqdm import tqdm as _tqdm
except ImportError:  # pragma: no cover - tqdm is not a dependency
    _tqdm = None

__all__ = [
    "CHECKPOINT_VERSION",
    "CheckpointVersionError",
    "ConfigError",
    "Progress",
    "ResumableEnv",
    "RunConfig",
    "RunFolder",
    "TrainStats",
    "check_config",
    "checkpoint_due",
    "finish_run",
    "gym_env_state",
    "load_gym_env_state",
    "load_rng_state",
    "restore_training",
    "make_eval_env",
    "make_logger",
    "make_train_env",
    "policy_in_key",
    "restore_collector",
    "rng_state",
    "seed_everything",
    "snapshot_collector",
    "training_state",
]

#: Bumped when the layout of a checkpoint changes.
CHECKPOINT_VERSION = 1
DISCRETE_ENVS = ("maze", "open_grid", "mountaincar")
LOGGERS = ("csv", "tensorboard", "wandb")


class CheckpointVersionError(RuntimeError):
    """A checkpoint of another :data:`CHECKPOINT_VERSION`: refused."""


class ConfigError(ValueError):
    """A bad config value; ``field`` names the option."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.reason = message


# ------------------------------------------------------------------- the config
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
    #: ``"serial"`` (:class:`~torchrl.envs.SerialEnv`, one process: faster on 2
    #: cores) or ``"parallel"`` (:class:`~torchrl.envs.ParallelEnv`, one process
    #: per sub-env). Both resume exactly (see ``docs/training.md``).
    env_backend: Literal["serial", "parallel"] = "serial"
    #: Seeds torch, numpy, ``random`` and the envs: sub-env 0 gets ``seed``,
    #: sub-env ``i + 1`` the seed TorchRL's ``set_seed`` chain derives from
    #: sub-env ``i``'s (``torchrl._utils.seed_generator``, not ``seed + i``);
    #: the evaluation env gets ``seed + 10_000``.
    seed: int = 0
    #: Half window of the CCSD estimate; ``None``: the paper's Table 2 value.
    tau: int | None = None
    #: Kernel width of the CCSD estimate; ``None``: the paper's Table 2 value.
    sigma: float | None = None
    #: The paper's observation noise: states (and continuous actions) rounded to
    #: two decimals, before the MaxCondDiv window sees them.
    rounding: bool = True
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

    @property
    def algorithm(self) -> str:
        """The trainer's name, written in ``config.json``."""
        raise NotImplementedError

    @property
    def method(self) -> str:
        """``"maxconddiv"`` or ``"random"``."""
        return "maxconddiv"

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


def _is_int(value: Any) -> bool:
    return isinstance(value, (int, np.integer)) and not isinstance(value, bool)


def check_int(field: str, value: Any, low: int) -> None:
    """Raises :class:`ConfigError` unless ``value`` is an int ``>= low``."""
    if not _is_int(value) or value < low:
        raise ConfigError(field, f"must be an integer >= {low}, got {value!r}.")


def check_positive(field: str, value: Any, *, allow_zero: bool = False) -> None:
    """Raises :class:`ConfigError` unless ``value`` is a finite number > 0."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool)
    if ok:
        ok = math.isfinite(value) and (value >= 0 if allow_zero else value > 0)
    if not ok:
        bound = ">= 0" if allow_zero else "> 0"
        raise ConfigError(field, f"must be a finite number {bound}, got {value!r}.")


def check_choice(field: str, value: Any, choices: Sequence[str]) -> None:
    """Raises :class:`ConfigError` unless ``value`` is one of ``choices``."""
    if value not in choices:
        raise ConfigError(
            field, f"must be one of {', '.join(map(str, choices))}, got {value!r}."
        )


def check_config(config: RunConfig) -> None:
    """Validates the shared options; raises :class:`ConfigError` naming the field."""
    check_choice("env", config.env, ENV_NAMES)
    check_int("frames", config.frames, 1)
    check_int("num_envs", config.num_envs, 1)
    check_choice("env_backend", config.env_backend, ("serial", "parallel"))
    check_int("seed", config.seed, 0)
    if config.tau is not None:
        check_int("tau", config.tau, 1)
    if config.sigma is not None:
        check_positive("sigma", config.sigma)
    check_int("checkpoint_every", config.checkpoint_every, 1)
    check_int("eval_steps", config.eval_steps, 1)
    check_int("checkpoint_eval_steps", config.checkpoint_eval_steps, 0)
    check_choice(
        "eval_exploration", config.eval_exploration, ("random", "deterministic")
    )
    check_choice("logger", config.logger, LOGGERS)
    check_int("progress_every", config.progress_every, 0)
    check_int("threads", config.threads, 1)
    if config.logger == "tensorboard" and not _installed("tensorboard"):
        raise ConfigError("logger", "tensorboard is not installed.")
    if config.logger == "wandb" and not _installed("wandb"):
        raise ConfigError("logger", "wandb is not installed.")


def _installed(module: str) -> bool:
    return importlib.util.find_spec(module) is not None


def batch_frames(per_batch: int, config: RunConfig) -> int:
    """``per_batch`` capped at the budget, as a multiple of ``num_envs``."""
    budget = math.ceil(config.frames / config.num_envs) * config.num_envs
    return min(per_batch, budget)


# ------------------------------------------------------------------------ envs
class ResumableEnv(TransformedEnv):
    """``make_env(name, **kwargs)`` whose whole state can be read and written.

    A sub-env of the run's batched env. Its two methods reach the gymnasium env
    inside, also from a :class:`~torchrl.envs.ParallelEnv` worker (TorchRL
    dispatches unknown methods of a batched env to its sub-envs):
    ``env.get_exact_state()`` returns one state per sub-env, and
    ``env.set_exact_state(states)`` gives sub-env ``index`` its own.

    Args:
        name: an env name of :func:`~torchrl_maxconddiv.envs.make_env`.
        index: this sub-env's position in the batch.
        **kwargs: passed to ``make_env``.

    Examples:
        >>> env = ResumableEnv("mountaincar", seed=0, maxconddiv=False)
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
        super().__init__(make_env(name, **kwargs))
        self.index = index

    @property
    def gym_env(self) -> gym.Env:
        """The gymnasium env inside (``make_env``'s ``GymEnv``)."""
        return self.base_env.base_env._env

    def get_exact_state(self) -> dict[str, Any]:
        """This sub-env's state: gymnasium's and ``make_env``'s transforms'."""
        return {
            "index": self.index,
            "gym": gym_env_state(self.gym_env),
            "transforms": copy.deepcopy(self.base_env.transform.state_dict()),
        }

    def set_exact_state(self, states: Sequence[Mapping[str, Any]]) -> None:
        """Takes ``states[self.index]`` (one entry per sub-env of the batch)."""
        state = states[self.index]
        if state["index"] != self.index:
            raise RuntimeError(
                f"sub-env {self.index} was given the state of sub-env {state['index']}."
            )
        load_gym_env_state(self.gym_env, state["gym"])
        self.base_env.transform.load_state_dict(state["transforms"])


_PLAIN = (bool, int, float, str, bytes, type(None), np.ndarray, np.generic)


def _is_plain(value: Any) -> bool:
    if isinstance(value, (tuple, list)):
        return all(_is_plain(v) for v in value)
    return isinstance(value, _PLAIN)


def _layers(env: gym.Env) -> list[gym.Env]:
    layers = [env]
    while isinstance(layers[-1], gym.Wrapper):
        layers.append(layers[-1].env)
    return layers


def gym_env_state(env: gym.Env) -> dict[str, Any]:
    """Everything a gymnasium env needs to continue exactly where it is.

    For the env and each of its wrappers: every attribute that is a plain value
    (numbers, strings, arrays, tuples of them: MountainCar's ``state``, the
    maze's position, ``TimeLimit``'s step count) and the random generator
    ``_np_random``; for a MuJoCo env, a copy of its ``MjData`` (positions,
    velocities, warm start, derived quantities: all of it). Restore with
    :func:`load_gym_env_state` on an env built the same way.
    """
    layers = []
    for layer in _layers(env):
        attrs = {k: copy.deepcopy(v) for k, v in vars(layer).items() if _is_plain(v)}
        rng = vars(layer).get("_np_random")
        if isinstance(rng, np.random.Generator):
            attrs["_np_random"] = copy.deepcopy(rng)
        layers.append({"type": type(layer).__qualname__, "attrs": attrs})
    data = getattr(env.unwrapped, "data", None)
    mujoco_data = None
    if type(data).__name__ == "MjData":
        mujoco_data = copy.copy(data)
    return {"layers": layers, "mujoco_data": mujoco_data}


def load_gym_env_state(env: gym.Env, state: Mapping[str, Any]) -> None:
    """Puts back a :func:`gym_env_state` into an env built the same way."""
    layers = _layers(env)
    saved = state["layers"]
    kinds = [type(layer).__qualname__ for layer in layers]
    if kinds != [layer["type"] for layer in saved]:
        raise RuntimeError(
            f"the env's wrappers {kinds} differ from the saved ones "
            f"{[layer['type'] for layer in saved]}."
        )
    for layer, entry in zip(layers, saved, strict=True):
        for key, value in entry["attrs"].items():
            setattr(layer, key, copy.deepcopy(value))
    if state["mujoco_data"] is not None:
        import mujoco

        unwrapped = env.unwrapped
        mujoco.mj_copyData(unwrapped.data, unwrapped.model, state["mujoco_data"])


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
        out_keys=["observation_norm"],
        standard_normal=True,
    )


def _discrete(name: str) -> bool:
    return name in DISCRETE_ENVS


def make_train_env(config: RunConfig) -> TransformedEnv:
    """The run's batched env (see the module docstring), seeded with ``config.seed``.

    ``("next", "reward")`` holds the intrinsic reward (``replace_reward=True``),
    ``("next", "extrinsic_reward")`` the env's; ``RewardSum`` keeps their sums
    over the episode (``episode_intrinsic_reward``, ``episode_extrinsic_reward``)
    and ``StepCounter`` its length (``step_count``). Bounded observations (maze,
    MountainCar) are also given in ``[-1, 1]`` as ``"observation_norm"``, which
    the networks read; ``"observation"`` stays as the env gives it.
    """
    sigma, tau = config.ccsd()
    kwargs = {"seed": None, "rounding": False, "maxconddiv": False}
    factory = functools.partial(ResumableEnv, config.env, **kwargs)
    per_env = [{"index": i} for i in range(config.num_envs)]
    if config.env_backend == "parallel":
        batched = ParallelEnv(config.num_envs, factory, create_env_kwargs=per_env)
    else:
        batched = SerialEnv(config.num_envs, factory, create_env_kwargs=per_env)
    probe = ResumableEnv(config.env, **kwargs)
    transforms = []
    if config.rounding:
        transforms.append(
            RoundTransform(2, action_keys=[] if _discrete(config.env) else None)
        )
    transforms += [
        MaxCondDivTransform(tau, sigma, replace_reward=True),
        RewardSum(
            in_keys=["intrinsic_reward", "extrinsic_reward"],
            out_keys=["episode_intrinsic_reward", "episode_extrinsic_reward"],
        ),
        StepCounter(),
    ]
    norm = _observation_norm(probe)
    probe.close()
    if norm is not None:
        transforms.append(norm)
    env = TransformedEnv(batched, Compose(*transforms))
    env.set_seed(config.seed)
    return env


def make_eval_env(config: RunConfig, seed: int) -> TransformedEnv:
    """One env for evaluation: ``make_env(name, maxconddiv=False)`` (+ the norm).

    The evaluation counts states only: it needs no intrinsic reward.
    """
    base = make_env(config.env, seed=None, rounding=config.rounding, maxconddiv=False)
    norm = _observation_norm(base)
    env = TransformedEnv(
        base, Compose(norm) if norm is not None else Compose(), auto_unwrap=True
    )
    env.set_seed(seed)
    return env


def policy_in_key(env: EnvBase) -> str:
    """The observation the networks read: ``"observation_norm"`` if the env has it."""
    keys = env.observation_spec.keys()
    return "observation_norm" if "observation_norm" in keys else "observation"


def random_policy(env: EnvBase) -> RandomPolicy:
    """Uniform random actions in the env's (bounded or one-hot) action spec."""
    spec = env.action_spec
    if not isinstance(spec, (Bounded, OneHot)):
        raise TypeError(f"random actions need a bounded or one-hot spec, got {spec}.")
    return RandomPolicy(spec)


# ------------------------------------------------------------- RNG and resume
def seed_everything(seed: int) -> None:
    """Seeds torch, numpy's and Python's global generators."""
    torch.manual_seed(seed)
    np.random.seed(seed)
    random.seed(seed)


def rng_state() -> dict[str, Any]:
    """The global generators' states (torch, numpy, ``random``)."""
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def load_rng_state(state: Mapping[str, Any]) -> None:
    """Puts back :func:`rng_state`."""
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


def restore_training(
    checkpoint: Mapping[str, Any],
    modules: Mapping[str, Any],
    collector: Any,
    env: EnvBase,
    logger: Any,
    stats: Any,
    run: RunFolder,
) -> tuple[int, float]:
    """Loads a checkpoint of :func:`training_state`; the RNGs last.

    ``modules`` maps checkpoint keys to the trainer's own state holders
    (networks, loss, optimiser, replay buffer). Returns ``(batches,
    train_seconds)``.
    """
    for name, module in modules.items():
        module.load_state_dict(checkpoint[name])
    restore_collector(collector, env, checkpoint["collector"])
    restore_logger(logger, checkpoint["logger"], run)
    stats.load_state_dict(checkpoint["stats"])
    load_rng_state(checkpoint["rng"])
    return checkpoint["batches"], checkpoint["train_seconds"]


def training_state(
    modules: Mapping[str, Any],
    collector: Any,
    env: EnvBase,
    logger: Any,
    stats: Any,
    *,
    frames: int,
    batches: int,
    train_seconds: float,
) -> dict[str, Any]:
    """Everything a run needs to continue identically, at a batch boundary."""
    return {
        "version": CHECKPOINT_VERSION,
        "frames": frames,
        "batches": batches,
        "train_seconds": train_seconds,
        **{name: module.state_dict() for name, module in modules.items()},
        "collector": snapshot_collector(collector, env),
        "logger": logger.state_dict(),
        "stats": stats.state_dict(),
        "rng": rng_state(),
    }


def snapshot_collector(collector: Any, env: EnvBase) -> dict[str, Any]:
    """The collector's and the env's state at a batch boundary.

    ``collector.state_dict()`` (frames, iterations, the outer transforms: the
    MaxCondDiv windows), the carried tensordict of the next step (observations,
    episode sums and step counts: TorchRL does not save it), and each sub-env's
    :meth:`ResumableEnv.get_exact_state`. At the end of training the collector
    has closed the env: only the collector's counters are kept then.
    """
    closed = env.is_closed
    return {
        "collector": copy.deepcopy(collector.state_dict()),
        "carrier": None if closed else collector._carrier.clone(),
        "sub_envs": None if closed else env.get_exact_state(),
    }


def restore_collector(collector: Any, env: EnvBase, state: Mapping[str, Any]) -> None:
    """Puts back :func:`snapshot_collector` into a collector built the same way."""
    saved = state["collector"]
    # A random policy has no weights: nothing to load (strict would ask for them).
    collector.load_state_dict(saved, strict="policy_state_dict" in saved)
    if state["sub_envs"] is not None:
        env.set_exact_state(state["sub_envs"])
        collector._carrier = state["carrier"].clone()


# -------------------------------------------------------------- the run folder
class RunFolder:
    """A run's folder: ``config.json``, ``checkpoints/``, ``logs/``, ``figures/``.

    A run is *finished* when ``metrics.json`` exists; it is written last, in one
    rename, after everything else: a killed or failed run has no
    ``metrics.json`` and is never mistaken for a finished one.
    """

    CONFIG = "config.json"
    METRICS = "metrics.json"

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)

    @property
    def checkpoints(self) -> Path:
        return self.path / "checkpoints"

    @property
    def logs(self) -> Path:
        return self.path / "logs"

    @property
    def figures(self) -> Path:
        return self.path / "figures"

    def is_finished(self) -> bool:
        return (self.path / self.METRICS).is_file()

    def checkpoint_paths(self) -> list[Path]:
        """The checkpoints, oldest first."""
        if not self.checkpoints.is_dir():
            return []
        return sorted(self.checkpoints.glob("frames_*.pt"))

    def latest_checkpoint(self) -> Path | None:
        paths = self.checkpoint_paths()
        return paths[-1] if paths else None

    def latest_policy(self) -> Path | None:
        """The latest full checkpoint, else the latest ``policy_frames_*.pt``
        (a results folder keeps only the final policy)."""
        latest = self.latest_checkpoint()
        if latest is not None or not self.checkpoints.is_dir():
            return latest
        policies = sorted(self.checkpoints.glob("policy_frames_*.pt"))
        return policies[-1] if policies else None

    def read_config(self) -> dict[str, Any]:
        return json.loads((self.path / self.CONFIG).read_text())

    # ---------------------------------------------------------------- opening
    def check_new(self) -> None:
        """Raises unless a new run can start here (``FileExistsError``, ``OSError``)."""
        if self.path.exists() and not self.path.is_dir():
            raise FileExistsError(f"{self.path} exists and is not a folder.")
        if self.is_finished():
            raise FileExistsError(f"{self.path} already holds a finished run.")
        if (self.path / self.CONFIG).exists() or self.latest_checkpoint():
            raise FileExistsError(
                f"{self.path} holds an unfinished run: resume it, or choose "
                "another folder."
            )
        if self.path.is_dir() and any(self.path.iterdir()):
            raise FileExistsError(f"{self.path} is not empty and holds no run.")
        self.check_writable()

    def create(self, config: RunConfig) -> None:
        """Starts a new run here (:meth:`check_new`, then ``config.json``)."""
        self.check_new()
        for folder in (self.checkpoints, self.logs, self.figures):
            folder.mkdir(parents=True, exist_ok=True)
        write_json(self.path / self.CONFIG, config.to_dict())

    def open_for_resume(self) -> tuple[dict[str, Any], Path]:
        """The saved config and the latest checkpoint of an unfinished run."""
        if not self.path.is_dir():
            raise FileNotFoundError(f"{self.path} does not exist: nothing to resume.")
        if self.is_finished():
            raise FileExistsError(f"{self.path} holds a finished run: nothing to do.")
        latest = self.latest_checkpoint()
        if latest is None or not (self.path / self.CONFIG).is_file():
            raise FileNotFoundError(f"{self.path} holds no checkpoint to resume.")
        self.check_writable()
        return self.read_config(), latest

    def check_writable(self) -> None:
        """Creates the folder and writes a probe file; ``OSError`` if it cannot."""
        try:
            self.path.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=self.path, prefix=".probe-"):
                pass
        except OSError as exc:
            raise OSError(f"{self.path} is not writable: {exc.strerror}.") from exc

    # -------------------------------------------------------------- writing
    def save_checkpoint(self, state: Mapping[str, Any], frames: int) -> Path:
        """Writes ``checkpoints/frames_<frames>.pt`` atomically; keeps the last two.

        Earlier checkpoints keep only their ``"policy"`` entry (for learning
        curves) in ``checkpoints/policy_frames_<frames>.pt``.
        """
        self.checkpoints.mkdir(parents=True, exist_ok=True)
        path = self.checkpoints / f"frames_{frames:012d}.pt"
        _atomic_torch_save(dict(state), path)
        if "policy" in state:
            _atomic_torch_save(
                {"frames": frames, "policy": state["policy"]},
                self.checkpoints / f"policy_frames_{frames:012d}.pt",
            )
        for old in self.checkpoint_paths()[:-2]:
            old.unlink()
        return path

    def finish(self, metrics: Mapping[str, Any]) -> Path:
        """Writes ``metrics.json``, the mark of a finished run, in one rename."""
        path = self.path / self.METRICS
        write_json(path, dict(metrics))
        return path


def _atomic_torch_save(obj: Any, path: Path) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(fd)
    try:
        torch.save(obj, tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def write_json(path: Path, data: Mapping[str, Any]) -> None:
    """Writes JSON atomically (a temporary file beside ``path``, then a rename)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(data, f, indent=2, default=_json_default)
            f.write("\n")
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _json_default(value: Any) -> Any:
    if isinstance(value, (np.generic,)):
        return value.item()
    if isinstance(value, torch.Tensor):
        return value.tolist()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f"not JSON serialisable: {type(value).__name__}")


def load_checkpoint(path: Path) -> dict[str, Any]:
    """Reads a checkpoint written by this package (it holds pickled objects)."""
    state = torch.load(path, weights_only=False)
    if state.get("version") != CHECKPOINT_VERSION:
        raise CheckpointVersionError(
            f"{path} is a version {state.get('version')} checkpoint; this package "
            f"reads version {CHECKPOINT_VERSION}."
        )
    return state


# -------------------------------------------------------------------- logging
def make_logger(config: RunConfig, run: RunFolder) -> Any:
    """TorchRL's ``CSVLogger`` in ``logs/`` (or TensorBoard / W&B when asked)."""
    if config.logger == "csv":
        from torchrl.record.loggers.csv import CSVLogger

        return CSVLogger(exp_name="run", log_dir=str(run.logs))
    if config.logger == "tensorboard":
        from torchrl.record.loggers.tensorboard import TensorboardLogger

        return TensorboardLogger(exp_name="run", log_dir=str(run.logs))
    from torchrl.record.loggers.wandb import WandbLogger

    return WandbLogger(exp_name=run.path.name, save_dir=str(run.logs))


def restore_logger(logger: Any, state: Mapping[str, Any], run: RunFolder) -> None:
    """Loads the logger's counters and cuts the CSV files back to the checkpoint.

    A killed run may have logged rows after its last checkpoint; the resumed
    run logs them again, so they are removed first (CSV logger only: TensorBoard
    and W&B keep both copies of those steps).
    """
    logger.load_state_dict(state)
    scalars = state.get("local", {}).get("scalars")
    if scalars is None:
        return
    folder = Path(logger.experiment.log_dir) / "scalars"
    for path in folder.glob("**/*.csv"):
        name = path.relative_to(folder).with_suffix("").as_posix()
        keep = len(scalars.get(name, []))
        lines = path.read_text().splitlines(keepends=True)[:keep]
        path.write_text("".join(lines))


def read_scalars(run: RunFolder) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """The CSV logger's scalars of a run: ``{name: (steps, values)}``."""
    folder = run.logs / "run" / "scalars"
    out = {}
    for path in sorted(folder.glob("**/*.csv")):
        name = path.relative_to(folder).with_suffix("").as_posix()
        with path.open() as f:
            rows = [(int(r[0]), float(r[1])) for r in csv.reader(f) if r]
        steps = np.array([r[0] for r in rows], dtype=np.int64)
        values = np.array([r[1] for r in rows], dtype=np.float64)
        out[name] = (steps, values)
    return out


class TrainStats:
    """Per-batch training metrics, and the cells the training data visited so far.

    :meth:`log_batch` logs (step = frames so far):

    - ``train/intrinsic_reward``: mean of ``("next", "intrinsic_reward")`` over
      the batch;
    - ``train/extrinsic_reward``: mean of the env's own reward;
    - ``train/visited_cells`` and ``train/visited_pct``: distinct cells of the
      env's evaluation grid among every state collected so far;
    - ``episode/intrinsic_return``, ``episode/extrinsic_return``,
      ``episode/length``: means over the episodes that ended in the batch
      (logged only when one did);
    - ``train/fps``: frames per second of the whole loop (collection and
      optimisation) since the start of this process.
    """

    def __init__(self, env_name: str) -> None:
        self.grid = EVAL_GRIDS[env_name]
        self.visited = np.zeros(self.grid.n_cells, dtype=bool)
        self.episodes = 0
        self._start = time.perf_counter()
        self._start_frames: int | None = None
        self.last: dict[str, float] = {}

    def state_dict(self) -> dict[str, Any]:
        return {
            "visited": self.visited.copy(),
            "episodes": self.episodes,
            "last": dict(self.last),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.visited = np.array(state["visited"], dtype=bool)
        self.episodes = int(state["episodes"])
        self.last = dict(state["last"])

    def _cells(self, states: torch.Tensor) -> np.ndarray:
        states = states.reshape(-1, states.shape[-1]).double().numpy()
        return np.ravel_multi_index(
            tuple(cell_indices(states, self.grid).T), self.grid.bins
        )

    def log_batch(
        self,
        logger: Any,
        batch: TensorDictBase,
        frames: int,
        extra: Mapping[str, float] | None = None,
    ) -> dict[str, float]:
        """Logs the batch's metrics (and ``extra``, e.g. losses) at step ``frames``."""
        if self._start_frames is None:
            self._start_frames = frames - batch.numel()
        nxt = batch["next"]
        self.visited[self._cells(batch["observation"])] = True
        self.visited[self._cells(nxt["observation"])] = True
        metrics = {
            "train/intrinsic_reward": nxt["intrinsic_reward"].mean().item(),
            "train/extrinsic_reward": nxt["extrinsic_reward"].float().mean().item(),
            "train/visited_cells": float(self.visited.sum()),
            "train/visited_pct": 100.0 * self.visited.mean().item(),
        }
        done = nxt["done"].squeeze(-1)
        if done.any():
            self.episodes += int(done.sum())
            metrics["episode/intrinsic_return"] = (
                nxt["episode_intrinsic_reward"][done].mean().item()
            )
            metrics["episode/extrinsic_return"] = (
                nxt["episode_extrinsic_reward"][done].float().mean().item()
            )
            metrics["episode/length"] = nxt["step_count"][done].float().mean().item()
        elapsed = time.perf_counter() - self._start
        metrics["train/fps"] = (frames - self._start_frames) / max(elapsed, 1e-9)
        metrics.update(extra or {})
        for name, value in metrics.items():
            logger.log_scalar(name, value, step=frames)
        self.last = metrics
        return metrics


class Progress:
    """A progress bar (tqdm if installed) or a plain line every ``every`` batches.

    Shows frames, frames/s and the batch's mean intrinsic reward.
    """

    def __init__(self, total: int, initial: int, every: int, stream=None) -> None:
        self.total = total
        self.every = every
        self.stream = sys.stderr if stream is None else stream
        self.batches = 0
        self.bar = None
        if _tqdm is not None and every > 0:
            self.bar = _tqdm(
                total=total, initial=initial, unit="frames", file=self.stream
            )
        self.frames = initial

    def update(self, frames: int, metrics: Mapping[str, float]) -> None:
        self.batches += 1
        fps = metrics.get("train/fps", float("nan"))
        reward = metrics.get("train/intrinsic_reward", float("nan"))
        if self.bar is not None:
            self.bar.update(frames - self.frames)
            self.bar.set_postfix(fps=f"{fps:.0f}", r_int=f"{reward:.3g}")
        elif self.every and (self.batches % self.every == 0 or frames >= self.total):
            pct = 100.0 * frames / self.total
            print(
                f"frames {frames:>9d}/{self.total} ({pct:5.1f}%)  {fps:7.0f} frames/s"
                f"  intrinsic reward {reward:.4g}",
                file=self.stream,
                flush=True,
            )
        self.frames = frames

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


# ------------------------------------------------------------------ evaluation
EVAL_SEED_OFFSET = 10_000

_EXPLORATION = {
    "random": ExplorationType.RANDOM,
    "deterministic": ExplorationType.DETERMINISTIC,
}


def evaluate_policy(
    config: RunConfig,
    policy: Callable | None,
    steps: int,
    *,
    seed: int | None = None,
) -> tuple[dict[str, Any], list[np.ndarray]]:
    """Runs ``policy`` (``None``: random actions) ``steps`` steps, ignoring done.

    On a fresh :func:`make_eval_env` seeded ``config.seed + 10_000`` (or
    ``seed``), under a forked torch RNG (training's generators are left as
    they were), with ``config.eval_exploration``. Returns
    :func:`~torchrl_maxconddiv.evaluation.evaluate_episodes` and the episodes.
    """
    seed = config.seed + EVAL_SEED_OFFSET if seed is None else seed
    env = make_eval_env(config, seed)
    if policy is None:
        policy = random_policy(env)
    try:
        with (
            torch.no_grad(),
            set_exploration_type(_EXPLORATION[config.eval_exploration]),
        ):
            episodes = rollout_episodes(env, steps, policy, seed=seed)
    finally:
        env.close()
    return evaluate_episodes(config.env, episodes), episodes


def checkpoint_eval(
    config: RunConfig, policy: Callable | None, logger: Any, frames: int
) -> None:
    """The small evaluation of a checkpoint, logged as ``checkpoint/*``."""
    if config.checkpoint_eval_steps == 0:
        return
    metrics, _ = evaluate_policy(config, policy, config.checkpoint_eval_steps)
    for key in ("visited_cells", "visited_pct", "entropy"):
        logger.log_scalar(f"checkpoint/{key}", float(metrics[key]), step=frames)


def _json_metrics(metrics: Mapping[str, Any]) -> dict[str, Any]:
    out = {}
    for key, value in metrics.items():
        if isinstance(value, (bool, np.bool_)):
            out[key] = bool(value)
        elif isinstance(value, (int, np.integer)):
            out[key] = int(value)
        else:
            out[key] = float(value)
    return out


#: The final evaluation's states, in the run folder (see :func:`save_episodes`).
EVAL_STATES = "evaluation_states.npz"


def save_episodes(episodes: Sequence[np.ndarray], path: str | os.PathLike) -> Path:
    """Saves episodes as ``states`` (all of them, concatenated, float32) and
    ``lengths`` (int64) in an ``.npz``; :func:`load_episodes` reads it back."""
    path = Path(path)
    states = np.concatenate([np.asarray(e, dtype=np.float32) for e in episodes])
    lengths = np.array([len(e) for e in episodes], dtype=np.int64)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez_compressed(tmp, states=states, lengths=lengths)
    os.replace(tmp, path)
    return path


def load_episodes(path: str | os.PathLike) -> list[np.ndarray]:
    """The episodes written by :func:`save_episodes`."""
    with np.load(path) as data:
        states, lengths = data["states"], data["lengths"]
    return np.split(states, np.cumsum(lengths)[:-1])


def finish_run(
    config: RunConfig,
    run: RunFolder,
    policy: Callable | None,
    *,
    frames: int,
    train_seconds: float,
    stats: TrainStats,
    logger: Any,
) -> dict[str, Any]:
    """The final evaluation, the figures, then ``metrics.json`` (last)."""
    from torchrl_maxconddiv.trainers.plots import (
        plot_kde,
        plot_learning_curves,
        plot_states,
    )

    # Closing a batched env (the collector's shutdown) sets torch's thread count
    # to min(initial, current + workers) in TorchRL 0.15: set the run's again.
    torch.set_num_threads(config.threads)
    start = time.perf_counter()
    metrics, episodes = evaluate_policy(config, policy, config.eval_steps)
    eval_seconds = time.perf_counter() - start
    logger.flush()
    save_episodes(episodes, run.path / EVAL_STATES)
    plot_states(config.env, episodes, run.figures / "states.png")
    plot_kde(config.env, episodes, run.figures / "states_kde.png")
    if config.logger == "csv":
        plot_learning_curves(run, run.figures / "learning_curves.png")
    result = {
        "env": config.env,
        "method": config.method,
        "algorithm": config.algorithm,
        "seed": config.seed,
        "frames": frames,
        "eval_steps": config.eval_steps,
        "eval_exploration": config.eval_exploration,
        **_json_metrics(metrics),
        "train_intrinsic_reward_last_batch": stats.last.get(
            "train/intrinsic_reward", float("nan")
        ),
        "train_visited_cells": int(stats.visited.sum()),
        "train_episodes": stats.episodes,
        "train_seconds": round(train_seconds, 3),
        "eval_seconds": round(eval_seconds, 3),
        "frames_per_second": round(frames / max(train_seconds, 1e-9), 1),
    }
    run.finish(result)
    return result


def checkpoint_due(frames: int, batch_frames: int, config: RunConfig) -> bool:
    """Whether the batch that brought the count to ``frames`` ends on a checkpoint.

    True at the first batch boundary at or after every multiple of
    ``config.checkpoint_every``, and at the end of training.
    """
    every = config.checkpoint_every
    return frames >= config.frames or frames // every > (frames - batch_frames) // every
