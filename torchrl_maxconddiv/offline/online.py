"""``maxconddiv online``: the online agent on the task reward, Table 4's reference.

Table 4 normalises each offline score by an online SAC agent trained on the
task reward. :func:`run_online` trains TorchRL's
:class:`~torchrl.objectives.SACLoss` (continuous actions) or
:class:`~torchrl.objectives.DQNLoss` (the discrete envs; ``sac`` there is
refused) on ``make_env(env, maxconddiv=False)`` with the task reward
(:func:`~torchrl_maxconddiv.offline.dataset.task_reward`) for ``frames`` env
steps, one gradient step per env step after ``init_random_frames`` random
ones, and scores it as the offline runs are scored
(:func:`~torchrl_maxconddiv.offline.run.evaluate_return`), the random
policy too. ``metrics.json``: ``score`` (the final policy), ``best_score``,
``random_score``, and the budget (``frames``, ``gradient_steps``).

Resumable: every ``checkpoint_every`` env steps (at a batch boundary) the run
writes ``checkpoint.pt`` atomically (the networks, the optimiser, the
epsilon schedule, the replay buffer, the collector's counters and carried
tensordict, the gymnasium env's exact state and the global RNGs); called
again on the same folder with the same options, it continues from there, bit
for bit as the uninterrupted run.
"""

from __future__ import annotations

import copy
import dataclasses
import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import torch
from tensordict.nn import NormalParamExtractor, TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.collectors import Collector
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import EGreedyModule, ProbabilisticActor, QValueActor, TanhNormal
from torchrl.objectives import DQNLoss, SACLoss, SoftUpdate

from torchrl_maxconddiv._compat import (
    collector_carrier,
    gym_env_of,
    gym_env_state,
    load_gym_env_state,
    load_traj_pool,
    set_collector_carrier,
)
from torchrl_maxconddiv.envs import env_facts, make_env
from torchrl_maxconddiv.offline.dataset import task_reward
from torchrl_maxconddiv.offline.learners import (
    LOSS_FUNCTIONS,
    Normalize,
    legacy_loss_function,
    make_mlp,
    make_qvalue,
)
from torchrl_maxconddiv.offline.run import evaluate_return
from torchrl_maxconddiv.trainers.config import (
    ConfigError,
    check_bool,
    check_choice,
    check_int,
    check_number,
    check_positive,
)
from torchrl_maxconddiv.trainers.evaluate import EVAL_SEED_OFFSET
from torchrl_maxconddiv.trainers.resume import load_rng_state, rng_state
from torchrl_maxconddiv.trainers.run_folder import atomic_torch_save, write_json

__all__ = ["OnlineConfig", "default_online_algo", "run_online"]


def default_online_algo(env: str) -> str:
    """``"dqn"`` for the discrete envs, ``"sac"`` for MuJoCo."""
    return "dqn" if env_facts(env).discrete else "sac"


@dataclass
class OnlineConfig:
    """The options of an online reference run (``maxconddiv online``)."""

    #: Env name of :func:`~torchrl_maxconddiv.envs.make_env`.
    env: str = "mountaincar"
    #: ``"sac"`` (continuous actions) or ``"dqn"`` (discrete); ``None``: the env's.
    algo: Literal["sac", "dqn"] | None = None
    #: Env steps (the budget).
    frames: int = 100_000
    #: Uniform random actions first (no gradient step before).
    init_random_frames: int = 5_000
    #: Env steps per collected batch; as many gradient steps follow it.
    frames_per_batch: int = 100
    batch_size: int = 256
    hidden: tuple[int, ...] = (256, 256)
    lr: float = 3e-4
    gamma: float = 0.99
    target_tau: float = 0.005
    #: TD loss of the Q-networks: ``"l2"`` (TorchRL's sota scripts, SAC's and
    #: DQN's papers) or ``"smooth_l1"`` (TorchRL's ``SACLoss`` default, whose
    #: gradient stops growing at a TD error of 1).
    loss_function: Literal["l2", "smooth_l1"] = "l2"
    #: SAC's entropy coefficient: ``None`` tunes it toward the target entropy
    #: ``-dim(action)`` (TorchRL's default, from 1); a number keeps it fixed
    #: there (the first SAC paper's 0.2 for rewards of scale 1).
    alpha: float | None = None
    #: Replay buffer capacity.
    buffer_size: int = 1_000_000
    #: DQN: epsilon-greedy from 1 to ``eps_end`` over ``eps_decay_frames``.
    eps_end: float = 0.05
    eps_decay_frames: int = 20_000
    #: Episodes of each evaluation (the policy acting deterministically).
    eval_episodes: int = 5
    #: Env steps between two evaluations (``None``: ``frames // 10``).
    eval_every: int | None = None
    #: The paper's two-decimal observation noise, as in the datasets.
    rounding: bool = True
    #: MuJoCo: a fall ends the episode (gymnasium's default, the standard
    #: task), in training and evaluation; ``False`` (the package's MuJoCo
    #: default): episodes run to their time limit.
    terminate_when_unhealthy: bool = False
    seed: int = 0
    threads: int = 1
    #: Env steps between two checkpoints (``checkpoint.pt``, at the first
    #: batch boundary after each multiple; the run resumes from the last).
    checkpoint_every: int = 10_000

    @property
    def resolved_algo(self) -> str:
        return default_online_algo(self.env) if self.algo is None else self.algo

    def check(self) -> None:
        """Raises :class:`ConfigError` naming the first bad field."""
        try:
            discrete = env_facts(self.env).discrete
        except ValueError as exc:
            raise ConfigError("env", str(exc)) from None
        if self.algo is not None:
            check_choice("algo", self.algo, ("sac", "dqn"))
        check_choice("loss_function", self.loss_function, LOSS_FUNCTIONS)
        if self.resolved_algo == "sac" and discrete:
            raise ConfigError("algo", f"sac here is for boxes: {self.env} is discrete.")
        if self.resolved_algo == "dqn" and not discrete:
            raise ConfigError("algo", f"dqn needs discrete actions: {self.env}.")
        if self.alpha is not None:
            if self.resolved_algo != "sac":
                raise ConfigError(
                    "alpha", "is SAC's entropy coefficient; dqn has none."
                )
            check_positive("alpha", self.alpha)
        check_int("frames", self.frames, 1)
        check_int("init_random_frames", self.init_random_frames, 0)
        check_int("frames_per_batch", self.frames_per_batch, 1)
        check_int("batch_size", self.batch_size, 1)
        if not self.hidden or any(not isinstance(h, int) or h < 1 for h in self.hidden):
            raise ConfigError("hidden", f"must be positive ints, got {self.hidden!r}.")
        check_positive("lr", self.lr)
        check_number("gamma", self.gamma, high=1.0)
        check_number("target_tau", self.target_tau, high=1.0, closed="(]")
        check_int("buffer_size", self.buffer_size, 1)
        check_number("eps_end", self.eps_end, high=1.0, closed="[]")
        check_int("eps_decay_frames", self.eps_decay_frames, 1)
        check_int("eval_episodes", self.eval_episodes, 1)
        check_bool("terminate_when_unhealthy", self.terminate_when_unhealthy)
        if self.terminate_when_unhealthy and not env_facts(self.env).has_health:
            raise ConfigError(
                "terminate_when_unhealthy",
                f"{self.env} has no health to end an episode on.",
            )
        if self.eval_every is not None:
            check_int("eval_every", self.eval_every, 1)
        check_int("seed", self.seed, 0)
        check_int("threads", self.threads, 1)
        check_int("checkpoint_every", self.checkpoint_every, 1)


#: The checkpoint of an unfinished run, in its folder.
CHECKPOINT = "checkpoint.pt"


def _norm(env) -> Normalize:
    """Bounded observations to ``[-1, 1]``; unbounded ones as they are."""
    spec = env.observation_spec["observation"]
    dim = spec.shape[-1]
    if isinstance(spec, Bounded):
        low, high = spec.space.low.float(), spec.space.high.float()
        if torch.isfinite(low).all() and torch.isfinite(high).all():
            return Normalize((low + high) / 2, (high - low) / 2)
    return Normalize(torch.zeros(dim), torch.ones(dim))


def _sac(config: OnlineConfig, env):
    spec = env.action_spec_unbatched
    obs_dim, act_dim = env.observation_spec["observation"].shape[-1], spec.shape[-1]
    norm = _norm(env)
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
    loss = SACLoss(
        actor,
        make_qvalue(config, obs_dim, act_dim, norm),
        action_spec=spec,
        loss_function=config.loss_function,
        **(
            {}
            if config.alpha is None
            else {"fixed_alpha": True, "alpha_init": config.alpha}
        ),
    )
    loss.make_value_estimator(gamma=config.gamma)
    terms = ("loss_actor", "loss_qvalue", "loss_alpha")
    return actor, actor, loss, terms, None


def _dqn(config: OnlineConfig, env):
    spec = env.action_spec_unbatched
    obs_dim = env.observation_spec["observation"].shape[-1]
    q_net = nn.Sequential(_norm(env), make_mlp(config, obs_dim, spec.shape[-1]))
    actor = QValueActor(q_net, in_keys=["observation"], spec=spec)
    egreedy = EGreedyModule(
        spec, eps_end=config.eps_end, annealing_num_steps=config.eps_decay_frames
    )
    loss = DQNLoss(
        actor,
        loss_function=config.loss_function,
        delay_value=True,
        action_space=spec,
    )
    loss.make_value_estimator(gamma=config.gamma)
    return actor, TensorDictSequential(actor, egreedy), loss, ("loss",), egreedy


def run_online(
    config: OnlineConfig,
    out: str | os.PathLike,
    *,
    progress: Callable[[str], None] | None = None,
    stop_after_batches: int | None = None,
) -> dict[str, Any] | None:
    """Trains the online reference agent into ``out``; returns ``metrics.json``.

    A finished run in ``out`` is read back; an unfinished one resumes from
    its ``checkpoint.pt`` (see the module docstring), or starts again if it
    has none. ``stop_after_batches`` stops after that many batches of this
    call, as if killed (for tests), and returns ``None``.

    Raises:
        ConfigError: a bad option (naming it).
        FileExistsError: ``out`` holds a run with other options.
        RuntimeError: its checkpoint does not load (the message names it).
    """
    config.check()
    out = Path(out)
    saved = out / "config.json"
    if saved.is_file() and not _same_options(json.loads(saved.read_text()), config):
        raise FileExistsError(
            f"{out} holds an online run with other options: remove it, or run "
            "with the same options to resume it."
        )
    if (out / "metrics.json").is_file():
        return json.loads((out / "metrics.json").read_text())
    out.mkdir(parents=True, exist_ok=True)
    write_json(saved, dataclasses.asdict(config))
    threads = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        return _train(config, out, progress, stop_after_batches)
    finally:
        torch.set_num_threads(threads)


def _json_config(config: OnlineConfig) -> dict[str, Any]:
    """The options as ``config.json`` reads back (tuples as lists)."""
    return json.loads(json.dumps(dataclasses.asdict(config)))


def _same_options(saved: dict[str, Any], config: OnlineConfig) -> bool:
    """Whether a saved ``config.json`` is ``config``'s; a field it lacks (a
    run written before the field existed) counts as its default, but for
    ``loss_function``, as what such a run used."""
    defaults = _json_config(OnlineConfig())
    if "loss_function" not in saved:
        discrete = env_facts(config.env).discrete
        defaults["loss_function"] = legacy_loss_function(config.resolved_algo, discrete)
    return {**defaults, **saved} == _json_config(config)


def _load_checkpoint(path: Path) -> dict[str, Any] | None:
    if not path.is_file():
        return None
    try:
        return torch.load(path, weights_only=False)
    except Exception as exc:  # a damaged file: say which, never guess
        raise RuntimeError(
            f"the checkpoint {path} does not load ({type(exc).__name__}: {exc}); "
            "remove it to start the run again."
        ) from None


def _train(
    config: OnlineConfig, out: Path, progress, stop_after_batches: int | None
) -> dict[str, Any] | None:
    torch.manual_seed(config.seed)
    env = make_env(
        config.env,
        seed=config.seed,
        rounding=config.rounding,
        maxconddiv=False,
        terminate_when_unhealthy=config.terminate_when_unhealthy,
    )
    build = _sac if config.resolved_algo == "sac" else _dqn
    eval_policy, policy, loss, terms, egreedy = build(config, env)
    optimizer = torch.optim.Adam(loss.parameters(), lr=config.lr)
    target = SoftUpdate(loss, tau=config.target_tau)
    buffer = TensorDictReplayBuffer(
        storage=LazyTensorStorage(min(config.buffer_size, config.frames)),
        batch_size=config.batch_size,
    )
    per_batch = min(config.frames_per_batch, config.frames)
    collector = Collector(
        env,
        policy,
        frames_per_batch=per_batch,
        total_frames=config.frames,
        init_random_frames=config.init_random_frames,
        auto_register_policy_transforms=False,
    )
    every = config.eval_every or max(1, config.frames // 10)
    eval_seed = config.seed + EVAL_SEED_OFFSET

    def evaluate() -> float:
        returns = evaluate_return(
            config.env,
            eval_policy,
            config.eval_episodes,
            seed=eval_seed,
            rounding=config.rounding,
            terminate_when_unhealthy=config.terminate_when_unhealthy,
        )
        return sum(returns) / len(returns)

    frames, updates, evaluations, seconds_before = 0, 0, [], 0.0
    state = _load_checkpoint(out / CHECKPOINT)
    if state is not None:
        frames, updates = state["frames"], state["updates"]
        evaluations, seconds_before = state["evaluations"], state["train_seconds"]
        loss.load_state_dict(state["loss"])
        optimizer.load_state_dict(state["optimizer"])
        if egreedy is not None:
            egreedy.load_state_dict(state["egreedy"])
        buffer.load_state_dict(state["buffer"])
        collector.load_state_dict(state["collector"])
        load_gym_env_state(gym_env_of(env.base_env), state["gym"])
        set_collector_carrier(collector, state["carrier"].clone())
        load_traj_pool(collector, state["collector"])
        load_rng_state(state["rng"])
        if progress is not None:
            progress(f"online {config.resolved_algo}: resumed at {frames} frames")
    batches = 0
    start = time.perf_counter()
    for batch in collector:
        frames += batch.numel()
        flat = batch.reshape(-1)
        nxt = flat.get("next")
        nxt.set(
            "reward",
            task_reward(config.env, nxt.get("observation"), nxt.get("reward")),
        )
        buffer.extend(flat)
        if frames > config.init_random_frames:
            for _ in range(batch.numel()):
                out_td = loss(buffer.sample())
                total = sum(out_td.get(k) for k in terms)
                optimizer.zero_grad()
                total.backward()
                optimizer.step()
                target.step()
                updates += 1
            collector.update_policy_weights_()
        if egreedy is not None:
            egreedy.step(batch.numel())
        if (
            frames // every > (frames - batch.numel()) // every
            or frames >= config.frames
        ):
            score = evaluate()
            evaluations.append({"frames": frames, "score": score})
            if progress is not None:
                progress(f"online {config.resolved_algo} {frames} frames: {score:.4g}")
        batches += 1
        step = config.checkpoint_every
        if frames // step > (frames - batch.numel()) // step and frames < config.frames:
            checkpoint = {
                "frames": frames,
                "updates": updates,
                "evaluations": evaluations,
                "train_seconds": seconds_before + time.perf_counter() - start,
                "loss": loss.state_dict(),
                "optimizer": optimizer.state_dict(),
                "egreedy": None if egreedy is None else egreedy.state_dict(),
                "buffer": buffer.state_dict(),
                "collector": copy.deepcopy(collector.state_dict()),
                "carrier": collector_carrier(collector).clone(),
                "gym": gym_env_state(gym_env_of(env.base_env)),
                "rng": rng_state(),
            }
            atomic_torch_save(checkpoint, out / CHECKPOINT)
        if stop_after_batches is not None and batches >= stop_after_batches:
            collector.shutdown()
            return None
    collector.shutdown()
    seconds = seconds_before + time.perf_counter() - start
    random_returns = evaluate_return(
        config.env,
        None,
        config.eval_episodes,
        seed=eval_seed,
        rounding=config.rounding,
        terminate_when_unhealthy=config.terminate_when_unhealthy,
    )
    scores = [e["score"] for e in evaluations]
    metrics = {
        "env": config.env,
        "algo": config.resolved_algo,
        "seed": config.seed,
        "frames": frames,
        "gradient_steps": updates,
        "budget": f"{frames} env steps, {updates} gradient steps of batch "
        f"{config.batch_size}, {config.init_random_frames} random frames first",
        "score": scores[-1],
        "best_score": max(scores),
        "random_score": sum(random_returns) / len(random_returns),
        "eval_episodes": config.eval_episodes,
        "evaluations": evaluations,
        "train_seconds": round(seconds, 3),
    }
    atomic_torch_save({"policy": eval_policy.state_dict()}, out / "policy.pt")
    write_json(out / "metrics.json", metrics)
    (out / CHECKPOINT).unlink(missing_ok=True)
    return metrics
