"""The trainers: end-to-end runs, exact resume, checkpoints, the run folder."""

from __future__ import annotations

import functools
import io
import json
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from reference import window_rewards
from tensordict import TensorDict
from torchrl.envs import RewardSum

import torchrl_maxconddiv.evaluation as evaluation
import torchrl_maxconddiv.trainers.evaluate as evaluate_module
import torchrl_maxconddiv.trainers.logs as logs
import torchrl_maxconddiv.trainers.train_env as train_env
import torchrl_maxconddiv.trainers.vector_env as vector_env
from torchrl_maxconddiv.envs import make_env
from torchrl_maxconddiv.evaluation import evaluate_episodes
from torchrl_maxconddiv.trainers import (
    ConfigError,
    DQNConfig,
    PPOConfig,
    RandomConfig,
    RunFolder,
    check,
    config_from_dict,
    default_config,
    evaluate_run,
    extend,
    load_policy,
    train,
)
from torchrl_maxconddiv.trainers.evaluate import evaluate_policy
from torchrl_maxconddiv.trainers.logs import Progress, TrainStats, read_scalars
from torchrl_maxconddiv.trainers.loop import checkpoint_due, prepare_batch
from torchrl_maxconddiv.trainers.rewards import RunningRewardStd
from torchrl_maxconddiv.trainers.run_folder import (
    CHECKPOINT_VERSION,
    EVAL_STATES,
    CheckpointError,
    CheckpointVersionError,
    load_checkpoint,
    load_episodes,
)
from torchrl_maxconddiv.trainers.train_env import ResumableEnv, make_train_env

# Tiny budgets: a few hundred frames, small networks, short evaluations.
TINY = dict(eval_steps=60, checkpoint_eval_steps=30, progress_every=0)


def tiny_dqn(**kw) -> DQNConfig:
    options = dict(
        env="mountaincar",
        frames=600,
        num_envs=2,
        frames_per_batch=100,
        init_random_frames=100,
        updates_per_batch=4,
        batch_size=32,
        hidden=(16,),
        checkpoint_every=250,
        **TINY,
    )
    options.update(kw)
    return DQNConfig(**options)


def tiny_ppo(**kw) -> PPOConfig:
    options = dict(
        env="hopper",
        frames=240,
        num_envs=2,
        traj_length=40,
        minibatch_size=40,
        num_epochs=2,
        hidden=16,
        checkpoint_every=100,
        **TINY,
    )
    options.update(kw)
    return PPOConfig(**options)


def tiny_random(**kw) -> RandomConfig:
    options = dict(env="maze", frames=300, num_envs=2, frames_per_batch=50)
    options.update(TINY, checkpoint_every=120)
    options.update(kw)
    return RandomConfig(**options)


def tiny_maze_dqn() -> DQNConfig:
    # a checkpoint before the first gradient step (100) and one after (200)
    return tiny_dqn(
        env="maze", frames=200, checkpoint_every=100, checkpoint_eval_steps=0
    )


# The tiny runs that several tests read, trained once per module. Tests only
# read these folders; a test that changes a run works on a copy.
def _trained(tmp_path_factory, name: str, config) -> tuple[Path, dict]:
    path = tmp_path_factory.mktemp(name) / "run"
    return path, train(config, path)


@pytest.fixture(scope="module")
def dqn_run(tmp_path_factory) -> tuple[Path, dict]:
    """``tiny_dqn()``, trained: its folder and final metrics."""
    return _trained(tmp_path_factory, "dqn", tiny_dqn())


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory) -> tuple[Path, dict]:
    """``tiny_ppo()``, trained."""
    return _trained(tmp_path_factory, "ppo", tiny_ppo())


@pytest.fixture(scope="module")
def random_run(tmp_path_factory) -> tuple[Path, dict]:
    """``tiny_random()``, run."""
    return _trained(tmp_path_factory, "random", tiny_random())


@pytest.fixture(scope="module")
def maze_dqn_run(tmp_path_factory) -> tuple[Path, dict]:
    """``tiny_maze_dqn()``, trained."""
    return _trained(tmp_path_factory, "maze", tiny_maze_dqn())


@pytest.fixture
def rollouts(monkeypatch) -> list:
    """Every rollout the evaluations run, as TorchRL returns it (actions included)."""
    seen, original = [], evaluation.episodes_from_rollout

    def spy(rollout, key="observation"):
        seen.append(rollout)
        return original(rollout, key)

    monkeypatch.setattr(evaluation, "episodes_from_rollout", spy)
    return seen


def copy_run(path: Path, to: Path) -> Path:
    shutil.copytree(path, to)
    return to


EXPECTED_FILES = ("config.json", "metrics.json")


def assert_finished_run(path: Path, config) -> dict:
    for name in EXPECTED_FILES:
        assert (path / name).is_file(), name
    assert (path / "figures" / "states.png").stat().st_size > 0
    assert (path / "figures" / "states_kde.png").stat().st_size > 0
    episodes = load_episodes(path / EVAL_STATES)
    assert sum(len(e) - 1 for e in episodes) == config.eval_steps
    assert (path / "figures" / "learning_curves.png").stat().st_size > 0
    assert list((path / "logs" / "run" / "scalars").glob("**/*.csv"))
    # the last checkpoint is the one at the end of training
    assert RunFolder(path).latest_checkpoint().name == f"frames_{config.frames:012d}.pt"
    saved = json.loads((path / "config.json").read_text())
    assert config_from_dict(saved) == config
    metrics = json.loads((path / "metrics.json").read_text())
    assert metrics["frames"] == config.frames
    # metrics.json holds the metrics of the saved evaluation states
    expected = evaluate_episodes(config.env, episodes)
    for key in ("visited_cells", "visited_pct", "entropy", "n_cells"):
        assert metrics[key] == pytest.approx(expected[key], rel=1e-12), key
    return metrics


class TestEndToEnd:
    def test_dqn(self, dqn_run):
        path, metrics = dqn_run
        assert_finished_run(path, tiny_dqn())
        assert metrics["algorithm"] == "dqn" and "flag_rate" in metrics
        scalars = read_scalars(RunFolder(path))
        steps, values = scalars["train/intrinsic_reward"]
        assert steps.tolist() == list(range(100, 601, 100))
        assert np.isfinite(values).all() and (values > 0).all()
        assert "train/loss" in scalars and "checkpoint/visited_cells" in scalars
        assert "episode/intrinsic_return" not in scalars  # 300 of 500 steps

    def test_ppo(self, ppo_run):
        path, metrics = ppo_run
        assert_finished_run(path, tiny_ppo())
        assert {"forward", "backward"} <= metrics.keys()
        scalars = read_scalars(RunFolder(path))
        for key in ("loss_objective", "loss_critic", "loss_entropy", "kl_approx"):
            assert f"train/{key}" in scalars
        extrinsic = scalars["train/extrinsic_reward"][1]
        intrinsic = scalars["train/intrinsic_reward"][1]
        assert not np.allclose(extrinsic, intrinsic)  # the env's reward, logged

    def test_ppo_normalize_advantage_reaches_the_loss(self, monkeypatch):
        """``build_ppo`` (what the loop runs) gives the option to ``ClipPPOLoss``."""
        from torchrl_maxconddiv.trainers import ppo

        seen = []
        original = ppo.ClipPPOLoss

        def recording(*args, **kwargs):
            seen.append(kwargs["normalize_advantage"])
            return original(*args, **kwargs)

        monkeypatch.setattr(ppo, "ClipPPOLoss", recording)
        for config in (
            tiny_ppo(variant="tanh_normal", normalize_advantage=True),
            tiny_ppo(),
        ):
            env = make_train_env(config)
            ppo.build_ppo(config, env)
            env.close()
        assert seen == [True, False]
        with pytest.raises(ConfigError, match="normalize_advantage"):
            check(tiny_ppo(variant="tanh_normal", normalize_advantage="yes"))
        with pytest.raises(ConfigError, match="normalize_advantage"):
            check(tiny_ppo(normalize_advantage=True))  # the paper variant's own

    def test_random(self, random_run):
        path, metrics = random_run
        assert_finished_run(path, tiny_random())
        assert metrics["method"] == "random" and "coverage" in metrics


class TestEvaluateAgain:
    def test_evaluate_run_again(self, maze_dqn_run):
        """The run's seed and policy again: the final evaluation's states, exactly."""
        path, first = maze_dqn_run
        config = tiny_maze_dqn()
        again, episodes = evaluate_run(path)
        saved = load_episodes(path / EVAL_STATES)
        assert len(episodes) == len(saved) == 1  # 60 steps; maze episodes last 1000
        assert np.array_equal(np.asarray(episodes[0], dtype=np.float32), saved[0])
        assert len(saved[0]) == config.eval_steps + 1
        assert {k: float(v) for k, v in again.items()} == {
            k: float(first[k]) for k in again
        }

    def test_load_policy_loads_the_checkpoint(self, maze_dqn_run):
        """The latest checkpoint's weights by default, a given snapshot's otherwise."""
        path, _ = maze_dqn_run
        folder = RunFolder(path)
        _, policy = load_policy(path)
        latest = load_checkpoint(folder.latest_checkpoint())["policy"]
        assert_equal_nested(dict(policy.state_dict()), dict(latest), "policy")
        early_path = folder.checkpoints / "policy_frames_000000000100.pt"
        _, early = load_policy(path, early_path)
        snapshot = torch.load(early_path, weights_only=False)["policy"]
        assert_equal_nested(dict(early.state_dict()), dict(snapshot), "early")
        weight = "module.0.module.0.module.0.weight"  # the Q-network's first layer
        assert not torch.equal(latest[weight], snapshot[weight])  # it trained

    def test_deterministic_dqn_evaluation_is_greedy(self, maze_dqn_run, rollouts):
        """``deterministic``: the argmax of the loaded Q-network, so from the maze's
        fixed start one trajectory whatever the seed; ``random``: epsilon-greedy
        (epsilon ~0.98 after 200 frames), so the seed changes the trajectory."""
        path, _ = maze_dqn_run
        _, policy = load_policy(path)
        q_net = policy[0].module[0].module  # QValueActor -> TensorDictModule -> MLP
        states = {}
        for exploration in ("deterministic", "random"):
            for seed in (1, 2):
                _, episodes = evaluate_run(
                    path, steps=40, seed=seed, exploration=exploration
                )
                states[exploration, seed] = np.concatenate(episodes)
        assert len(rollouts) == 4
        for rollout, exploration in zip(
            rollouts, ["deterministic"] * 2 + ["random"] * 2, strict=True
        ):
            with torch.no_grad():
                q = q_net(rollout["observation_norm"])
            greedy = rollout["action"].argmax(-1) == q.argmax(-1)
            if exploration == "deterministic":
                assert greedy.all()
            else:
                assert greedy.float().mean() < 0.6  # 1 - 0.98 * 3 / 4 expected
        assert states["deterministic", 1].shape == (41, 2)
        assert np.array_equal(states["deterministic", 1], states["deterministic", 2])
        assert not np.array_equal(states["random", 1], states["random", 2])

    def test_deterministic_ppo_evaluation_is_the_mode(self, ppo_run, rollouts):
        """``deterministic``: the Gaussian's mean, the loaded actor's ``loc``
        (from the observation scaled by the saved statistics); ``random``
        samples."""
        path, _ = ppo_run
        _, policy = load_policy(path)
        actor_net = policy.module[0]  # observation -> (observation_scaled, loc, scale)
        for exploration in ("deterministic", "random"):
            evaluate_run(path, steps=20, exploration=exploration)
        assert len(rollouts) == 2
        modes = []
        for rollout in rollouts:
            with torch.no_grad():
                modes.append(actor_net(rollout.select("observation").clone())["loc"])
        torch.testing.assert_close(rollouts[0]["action"], modes[0])
        assert (rollouts[1]["action"] - modes[1]).abs().max() > 0.05

    def test_deterministic_tanh_normal_evaluation_is_the_mode(self, tmp_path, rollouts):
        """``variant="tanh_normal"``: tanh(loc) of the loaded actor's output
        mapped onto the action box."""
        path = tmp_path / "tanh"
        train(tiny_ppo(variant="tanh_normal"), path)
        _, policy = load_policy(path)
        actor_net = policy.module[0].module[0]  # observation -> (loc, raw scale)
        box = make_env("hopper", maxconddiv=False).action_spec.space
        rollouts.clear()
        for exploration in ("deterministic", "random"):
            evaluate_run(path, steps=20, exploration=exploration)
        assert len(rollouts) == 2
        modes = []
        for rollout in rollouts:
            with torch.no_grad():
                loc = actor_net(rollout["observation"])[..., :3]
            modes.append(box.low + (box.high - box.low) * (torch.tanh(loc) + 1) / 2)
        torch.testing.assert_close(rollouts[0]["action"], modes[0])
        assert (rollouts[1]["action"] - modes[1]).abs().max() > 0.05


# ------------------------------------------------------------ episode metrics
# Short episodes, so that training sees several end: the gymnasium time limit,
# and for Hopper also the fall (variable lengths).
SHORT_EPISODES = {
    "mountaincar": {"max_episode_steps": 30},
    "hopper": {"max_episode_steps": 25, "terminate_when_unhealthy": True},
}


def short_dqn() -> DQNConfig:
    return DQNConfig(
        env="mountaincar",
        frames=240,
        num_envs=2,
        frames_per_batch=40,
        init_random_frames=80,
        updates_per_batch=2,
        batch_size=16,
        hidden=(8,),
        tau=6,
        sigma=0.3,
        checkpoint_every=10**6,
        eval_steps=20,
        checkpoint_eval_steps=0,
        progress_every=0,
    )


def short_ppo() -> PPOConfig:
    return PPOConfig(
        env="hopper",
        frames=160,
        num_envs=2,
        traj_length=20,
        minibatch_size=20,
        num_epochs=1,
        hidden=8,
        tau=5,
        sigma=1.5,
        checkpoint_every=10**6,
        eval_steps=20,
        checkpoint_eval_steps=0,
        progress_every=0,
    )


def torchrl_next_seed(seed: int) -> int:
    """The seed a batched env's ``set_seed`` hands the next sub-env (TorchRL's
    ``seed_generator``, written out)."""
    bytes_ = np.random.default_rng(seed).bytes(8)
    return int.from_bytes(bytes_, "big") % (2**32 - 1)


def sub_env_seeds(seed: int, n: int) -> list[int]:
    seeds = [seed]
    while len(seeds) < n:
        seeds.append(torchrl_next_seed(seeds[-1]))
    return seeds


def replay(config, seed: int, actions: torch.Tensor, **env_kwargs) -> dict:
    """A lone ``make_env`` (no rounding, no MaxCondDiv) seeded ``seed``, stepped with
    ``actions`` (rounded to two decimals when continuous, as the run's env rounds
    them), reset after each episode end: its observations, rewards and dones."""
    env = make_env(
        config.env, seed=seed, rounding=False, maxconddiv=False, **env_kwargs
    )
    out = {"observation": [], "next_observation": [], "reward": [], "done": []}
    td = env.reset()
    for action in actions:
        if action.is_floating_point():
            action = torch.round(action, decimals=2)
        out["observation"].append(td["observation"])
        td["action"] = action
        td = env.step(td)
        out["next_observation"].append(td["next", "observation"])
        out["reward"].append(td["next", "reward"].item())
        out["done"].append(td["next", "done"].item())
        td = env.reset() if out["done"][-1] else td["next"].clone()
    env.close()
    return {
        "observation": torch.stack(out["observation"]),
        "next_observation": torch.stack(out["next_observation"]),
        "reward": np.array(out["reward"]),
        "done": np.array(out["done"]),
    }


@pytest.fixture(scope="module", params=["dqn", "ppo"])
def short_episode_run(request, tmp_path_factory) -> dict:
    """A run on short episodes, with every batch its trainer logged, and per
    sub-env: its transitions, the reference reward and the env's own reward."""
    config = short_dqn() if request.param == "dqn" else short_ppo()
    path = tmp_path_factory.mktemp(f"short-{request.param}") / "run"
    batches, log_batch = [], TrainStats.log_batch

    def spy(self, logger, batch, frames, extra=None):
        batches.append(batch.clone())
        return log_batch(self, logger, batch, frames, extra)

    short = SHORT_EPISODES[config.env]
    with pytest.MonkeyPatch.context() as patch:
        short_args = functools.partial(train_env.gym_env_args, **short)
        # the sub-envs' args, for each env backend
        patch.setattr(train_env, "gym_env_args", short_args)
        patch.setattr(vector_env, "gym_env_args", short_args)
        patch.setattr(TrainStats, "log_batch", spy)
        train(config, path)
    sigma, tau = config.ccsd()
    envs = []
    for i, seed in enumerate(sub_env_seeds(config.seed, config.num_envs)):

        def cat(key, i=i):
            return torch.cat([b[key][i] for b in batches])

        action = cat("action")
        window_action = (
            torch.round(action, decimals=2) if config.env == "hopper" else action
        )
        done = cat(("next", "done")).squeeze(-1).numpy()
        lone = replay(config, seed, action, **short)
        envs.append(
            {
                "observation": cat("observation"),
                "next_observation": cat(("next", "observation")),
                "done": done,
                "intrinsic": cat(("next", "intrinsic_reward")).squeeze(-1).numpy(),
                "extrinsic": cat(("next", "extrinsic_reward")).squeeze(-1).numpy(),
                "lone": lone,
                "reference": window_rewards(
                    cat("observation").numpy(),
                    window_action.numpy(),
                    cat(("next", "observation")).numpy(),
                    done,
                    tau,
                    sigma,
                ),
            }
        )
    return {
        "config": config,
        "path": path,
        "batches": batches,
        "envs": envs,
        "scalars": read_scalars(RunFolder(path)),
    }


class TestEpisodes:
    """Training on short episodes: the per-step rewards and the ``episode/*``
    metrics against the reference reward and the env's own reward."""

    def test_sub_envs_replay_on_lone_envs(self, short_episode_run):
        """Each sub-env's transitions are a lone env's (seeded as documented in
        ``RunConfig.seed``) after the two-decimal rounding; its episodes end."""
        for env in short_episode_run["envs"]:
            lone = env["lone"]
            assert torch.equal(
                env["observation"], torch.round(lone["observation"], decimals=2)
            )
            assert torch.equal(
                env["next_observation"],
                torch.round(lone["next_observation"], decimals=2),
            )
            assert env["done"].tolist() == lone["done"].tolist()
            assert env["done"].sum() >= 3  # several episodes end in training

    def test_rewards_match_the_reference(self, short_episode_run):
        """Per step: the intrinsic reward is the reference's (window emptied at
        each episode end), the extrinsic one the env's own; per batch, the logged
        ``train/*_reward`` means are theirs."""
        run = short_episode_run
        for env in run["envs"]:
            np.testing.assert_allclose(
                env["intrinsic"], env["reference"], rtol=1e-5, atol=1e-7
            )
            np.testing.assert_array_equal(env["extrinsic"], env["lone"]["reward"])
            assert np.abs(env["reference"]).mean() > 0.005  # not a zero reward
        config, scalars = run["config"], run["scalars"]
        per_batch = config.frames_per_batch // config.num_envs
        frames = [config.frames_per_batch * (b + 1) for b in range(len(run["batches"]))]
        for name, key in (
            ("intrinsic_reward", "reference"),
            ("extrinsic_reward", None),
        ):
            steps, values = scalars[f"train/{name}"]
            rows = [e[key] if key else e["lone"]["reward"] for e in run["envs"]]
            expected = [
                np.mean([r[b * per_batch : (b + 1) * per_batch] for r in rows])
                for b in range(len(frames))
            ]
            assert steps.tolist() == frames
            np.testing.assert_allclose(values, expected, rtol=1e-5, atol=1e-7)

    def test_episode_metrics_match_the_reference(self, short_episode_run):
        """``episode/intrinsic_return``, ``episode/extrinsic_return`` and
        ``episode/length``: at each batch where episodes ended, the means over
        those episodes of the reference reward's sum, the env's reward's sum and
        the length, from each sub-env's own transitions."""
        run = short_episode_run
        config, scalars = run["config"], run["scalars"]
        per_batch = config.frames_per_batch // config.num_envs
        ended: dict[int, list] = {}  # batch -> (intrinsic, extrinsic, length)
        for env in run["envs"]:
            start = 0
            for t in np.flatnonzero(env["done"]):
                episode = slice(start, t + 1)
                ended.setdefault(t // per_batch, []).append(
                    (
                        env["reference"][episode].sum(),
                        env["lone"]["reward"][episode].sum(),
                        t + 1 - start,
                    )
                )
                start = t + 1
        batches = sorted(ended)
        expected = np.array([np.mean(ended[b], axis=0) for b in batches])
        steps = [config.frames_per_batch * (b + 1) for b in batches]
        sums = np.concatenate([np.array(ended[b])[:, 0] for b in batches])
        assert np.abs(sums).min() > 0.05  # every episode earned some reward
        for k, name in enumerate(("intrinsic_return", "extrinsic_return", "length")):
            logged_steps, values = scalars[f"episode/{name}"]
            assert logged_steps.tolist() == steps, name
            np.testing.assert_allclose(values, expected[:, k], rtol=1e-5, err_msg=name)
        lengths = np.concatenate([np.array(ended[b])[:, 2] for b in batches])
        if config.env == "hopper":  # falls and time limits: lengths differ
            assert len(set(lengths.tolist())) > 2 and lengths.max() == 25
        else:
            assert set(lengths.tolist()) == {30}

    @settings(max_examples=6, deadline=None)
    @given(
        seed=st.integers(0, 1000),
        tau=st.integers(1, 6),
        sigma=st.floats(0.5, 3.0),
        limit=st.integers(4, 12),
    )
    def test_reward_sum_on_the_intrinsic_reward(self, seed, tau, sigma, limit):
        """The README's advice: with two reward entries ``env.reward_key`` raises,
        and ``RewardSum(in_keys=["reward"])`` sums the intrinsic reward (which
        ``replace_reward=True`` puts in ``"reward"``), restarting at each episode."""
        env = make_env(
            "hopper", seed=seed, tau=tau, sigma=sigma, max_episode_steps=limit
        )
        env.append_transform(RewardSum(in_keys=["reward"]))
        with pytest.raises(KeyError, match="more than one key"):
            env.reward_key  # noqa: B018
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            rollout = env.rollout(2 * limit + 3, break_when_any_done=False)
        env.close()
        done = rollout["next", "done"].squeeze(-1).numpy()
        reward = window_rewards(
            rollout["observation"].numpy(),
            torch.round(rollout["action"], decimals=2).numpy(),  # as the env's
            rollout["next", "observation"].numpy(),
            done,
            tau,
            sigma,
        )
        expected, total = [], 0.0
        for r, d in zip(reward, done, strict=True):
            total += r
            expected.append(total)
            total = 0.0 if d else total
        got = rollout["next", "episode_reward"].squeeze(-1).numpy()
        np.testing.assert_allclose(got, expected, rtol=1e-5, atol=1e-6)
        assert done.sum() == 2 and np.abs(np.array(expected)[done]).min() > 0.01


def run_killed_and_resumed(config, path: Path, kill_after: int) -> None:
    """Runs ``config`` as if killed after ``kill_after`` batches, then resumes it.

    A killed run is not finished, a new run refuses its folder, and a finished
    run refuses to resume."""
    assert train(config, path, stop_after_batches=kill_after) is None
    folder = RunFolder(path)
    assert not folder.is_finished() and not (path / "metrics.json").exists()
    with pytest.raises(FileExistsError, match="holds an unfinished run"):
        train(config, path)  # a new run there would overwrite it
    train(config, path, resume=True)
    assert folder.is_finished()
    with pytest.raises(FileExistsError, match="holds a finished run"):
        train(config, path, resume=True)


def assert_equal_nested(a, b, where: str) -> None:
    """Tensors equal exactly, dicts and lists entry by entry."""
    if isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_equal_nested(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), where
        for k, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_equal_nested(x, y, f"{where}[{k}]")
    else:
        assert a == b, where


def assert_same_runs(a: Path, b: Path, param_keys: tuple[str, ...]) -> None:
    ca = load_checkpoint(RunFolder(a).latest_checkpoint())
    cb = load_checkpoint(RunFolder(b).latest_checkpoint())
    for key in param_keys:
        assert_equal_nested(ca[key], cb[key], key)
    sa, sb = read_scalars(RunFolder(a)), read_scalars(RunFolder(b))
    assert sa.keys() == sb.keys()
    for name in sa:
        if name == "train/fps":  # wall-clock
            continue
        assert sa[name][0].tolist() == sb[name][0].tolist(), name
        assert sa[name][1].tolist() == sb[name][1].tolist(), name
    ma = json.loads((a / "metrics.json").read_text())
    mb = json.loads((b / "metrics.json").read_text())
    timing = {"train_seconds", "eval_seconds", "frames_per_second"}
    assert {k: v for k, v in ma.items() if k not in timing} == {
        k: v for k, v in mb.items() if k not in timing
    }


class TestResume:
    """A killed run, resumed, ends exactly as the uninterrupted run of its seed."""

    def test_dqn_resume_is_identical(self, dqn_run, tmp_path):
        # killed after 4 batches (400 frames): the last checkpoint is at 300,
        # so the 400th frame's logged rows are cut and logged again.
        run_killed_and_resumed(tiny_dqn(), tmp_path / "resumed", kill_after=4)
        assert_same_runs(
            dqn_run[0], tmp_path / "resumed", ("policy", "loss", "optimizer")
        )

    def test_ppo_resume_is_identical(self, ppo_run, tmp_path):
        run_killed_and_resumed(tiny_ppo(), tmp_path / "resumed", kill_after=2)
        assert_same_runs(ppo_run[0], tmp_path / "resumed", ("policy", "value"))

    def test_random_resume_is_identical(self, random_run, tmp_path):
        run_killed_and_resumed(tiny_random(), tmp_path / "resumed", kill_after=4)
        assert_same_runs(random_run[0], tmp_path / "resumed", ())

    def test_resume_twice(self, dqn_run, tmp_path):
        # checkpoints at 300 and 500: killed at 300, resumed there and killed at
        # 500 (after 2 batches), resumed there to the end.
        config, path = tiny_dqn(), tmp_path / "resumed"
        assert train(config, path, stop_after_batches=3) is None
        assert train(config, path, resume=True, stop_after_batches=2) is None
        assert load_checkpoint(RunFolder(path).latest_checkpoint())["frames"] == 500
        train(config, path, resume=True)
        assert_same_runs(dqn_run[0], path, ("policy", "loss", "optimizer"))

    @pytest.mark.slow
    def test_parallel_env_resume_is_identical(self, tmp_path):
        config = tiny_ppo(
            env="ant", env_backend="parallel", frames=320, checkpoint_every=150
        )
        train(config, tmp_path / "whole")
        run_killed_and_resumed(config, tmp_path / "resumed", kill_after=3)
        assert_same_runs(tmp_path / "whole", tmp_path / "resumed", ("policy", "value"))


def with_version(checkpoint: Path, version: int | None) -> None:
    """Rewrites ``checkpoint`` as a checkpoint of another layout version."""
    state = torch.load(checkpoint, weights_only=False)
    if version is None:
        del state["version"]
    else:
        state["version"] = version
    torch.save(state, checkpoint)


class TestCheckpoints:
    def test_checkpoint_holds_the_window_state(self, dqn_run):
        config = tiny_dqn()  # checkpoints at 300, 500 and 600: 500 is kept
        path = RunFolder(dqn_run[0]).checkpoints / "frames_000000000500.pt"
        state = load_checkpoint(path)
        env_state = state["collector"]["collector"]["env_state_dict"]
        windows = {k: v for k, v in env_state.items() if k.endswith("._window")}
        lengths = {k: v for k, v in env_state.items() if k.endswith("._window_len")}
        assert len(windows) == 1 and len(lengths) == 1
        (window,) = windows.values()
        (length,) = lengths.values()
        sigma, tau = config.ccsd()
        # [num_envs, d, 2 tau] with d = s (2) + a (3, one-hot) + s' (2)
        assert window.shape == (2, 7, 2 * tau)
        assert length.tolist() == [250, 250]  # 250 steps each, no episode end yet
        # the rest of the state: networks, buffer, RNGs, the carried tensordict
        for key in ("policy", "loss", "optimizer", "buffer", "rng", "logger", "stats"):
            assert key in state
        assert state["frames"] == 500 and state["batches"] == 5
        assert len(state["collector"]["sub_envs"]) == 2
        assert state["collector"]["carrier"]["observation"].shape == (2, 2)

    def test_resume_needs_a_checkpoint(self, tmp_path):
        with pytest.raises(FileNotFoundError, match="nothing to resume"):
            train(tiny_dqn(), tmp_path / "nothing", resume=True)
        (tmp_path / "empty").mkdir()
        with pytest.raises(FileNotFoundError, match="no checkpoint"):
            train(tiny_dqn(), tmp_path / "empty", resume=True)

    @pytest.mark.parametrize("version", [CHECKPOINT_VERSION + 1, 0, None])
    def test_checkpoint_of_another_version_is_refused(self, dqn_run, tmp_path, version):
        """Resuming, or loading the policy of, a checkpoint of another layout."""
        path = copy_run(dqn_run[0], tmp_path / "run")
        (path / "metrics.json").unlink()  # an unfinished run
        latest = RunFolder(path).latest_checkpoint()
        with_version(latest, version)
        message = (
            f"{latest} is a version {version} checkpoint; this package reads "
            f"version {CHECKPOINT_VERSION}"
        )
        with pytest.raises(CheckpointVersionError, match=message):
            train(tiny_dqn(), path, resume=True)
        with pytest.raises(CheckpointVersionError, match=message):
            load_policy(path)
        assert not (path / "metrics.json").exists()
        assert issubclass(CheckpointVersionError, RuntimeError)  # as before

    def test_only_the_last_two_full_checkpoints_are_kept(self, tmp_path):
        config = tiny_dqn(checkpoint_every=100, checkpoint_eval_steps=0)
        train(config, tmp_path / "run")
        folder = RunFolder(tmp_path / "run")
        assert [p.name for p in folder.checkpoint_paths()] == [
            "frames_000000000500.pt",
            "frames_000000000600.pt",
        ]
        policies = sorted(folder.checkpoints.glob("policy_frames_*.pt"))
        assert len(policies) == 6

    def test_checkpoint_due(self):
        config = tiny_dqn(frames=1000, checkpoint_every=250)
        due = [f for f in range(100, 1001, 100) if checkpoint_due(f, 100, config)]
        assert due == [300, 500, 800, 1000]


class TestEnv:
    def test_batched_env_rewards_match_make_env(self):
        """One sub-env of the run's env computes what ``make_env`` computes."""
        config = tiny_dqn(num_envs=1, seed=3)
        env = make_train_env(config)
        reference = make_env("mountaincar", seed=3)
        actions = torch.nn.functional.one_hot(
            torch.tensor([2, 2, 0, 1, 0, 0, 2, 1] * 5), 3
        )
        td, ref = env.reset(), reference.reset()
        for action in actions:
            td["action"] = action.unsqueeze(0)
            ref["action"] = action
            td = env.step(td)
            ref = reference.step(ref)
            torch.testing.assert_close(
                td["next", "observation"][0], ref["next", "observation"]
            )
            torch.testing.assert_close(
                td["next", "reward"][0], ref["next", "reward"], rtol=0, atol=0
            )
            td, ref = td["next"].clone(), ref["next"].clone()
        env.close()

    def test_sub_env_and_evaluation_seeds(self):
        """Sub-env 0 is seeded ``seed``, sub-env ``i + 1`` with TorchRL's next seed
        of sub-env ``i``'s (NOT ``seed + i``); the evaluation env ``seed + 10_000``.
        Unrounded MountainCar: the start position is the seed's draw."""
        config = tiny_dqn(num_envs=3, seed=5, rounding=False)
        seeds = sub_env_seeds(5, 3)
        assert seeds[0] == 5 and seeds[1] not in (5, 6)
        env = make_train_env(config)
        lone = [
            make_env("mountaincar", seed=s, rounding=False, maxconddiv=False)
            for s in seeds
        ]
        td, refs = env.reset(), [e.reset() for e in lone]
        starts = td["observation"].clone()
        got, expected = [starts], [torch.stack([r["observation"] for r in refs])]
        for action in (2, 2, 0, 1, 2):
            one_hot = torch.nn.functional.one_hot(torch.tensor(action), 3)
            td["action"] = one_hot.expand(3, 3).clone()
            td = env.step(td)["next"].clone()
            refs = [
                e.step(r.set("action", one_hot))["next"].clone()
                for e, r in zip(lone, refs, strict=True)
            ]
            got.append(td["observation"])
            expected.append(torch.stack([r["observation"] for r in refs]))
        env.close()
        assert torch.equal(torch.stack(got), torch.stack(expected))
        assert len(set(starts[:, 0].tolist())) == 3  # three different draws
        _, episodes = evaluate_policy(config, None, 4)
        evaluation_start = make_env(
            "mountaincar", seed=5 + 10_000, rounding=False, maxconddiv=False
        ).reset()["observation"]
        assert np.array_equal(episodes[0][0], evaluation_start.numpy())
        assert evaluation_start[0].item() not in starts[:, 0].tolist()

    @pytest.mark.parametrize("name", ["maze", "mountaincar", "hopper", "ant"])
    def test_exact_state_round_trip(self, name):
        env = ResumableEnv(name)
        env.set_seed(1)
        generator = torch.Generator().manual_seed(0)
        spec = env.action_spec

        def steps(td, n):
            out = []
            for _ in range(n):
                if spec.dtype == torch.int64:
                    index = torch.randint(spec.shape[-1], (), generator=generator)
                    td["action"] = torch.nn.functional.one_hot(index, spec.shape[-1])
                else:
                    td["action"] = torch.rand(spec.shape, generator=generator) * 2 - 1
                td = env.step(td)
                out.append(
                    torch.cat(
                        [
                            td["next", "observation"].flatten(),
                            td["next", "reward"].flatten(),
                        ]
                    )
                )
                td = td["next"].clone()
            return td, torch.stack(out)

        td, _ = steps(env.reset(), 7)
        state = env.get_exact_state()
        generator_state = generator.get_state()
        _, first = steps(td.clone(), 12)
        env.reset()  # disturb everything: the gym RNG, the physics, the time limit
        steps(env.reset(), 3)
        env.set_exact_state([state])
        generator.set_state(generator_state)
        _, second = steps(td.clone(), 12)
        assert torch.equal(first, second)
        env.close()


def test_final_evaluation_runs_with_the_runs_threads(tmp_path, monkeypatch):
    seen, evaluate = [], evaluate_module.evaluate_policy

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(evaluate_module, "evaluate_policy", spy)
    before = torch.get_num_threads()
    torch.set_num_threads(2)  # as TorchRL leaves it after closing the SerialEnv
    try:
        train(tiny_random(checkpoint_eval_steps=0, threads=1), tmp_path / "run")
    finally:
        torch.set_num_threads(before)
    assert seen == [1]


class TestTabularQ:
    def test_cell_onehot(self):
        from torchrl_maxconddiv.trainers.dqn import CellOneHot

        out = CellOneHot(20)(torch.tensor([[0.0, 0.0], [2.0, 3.0], [19.0, 19.0]]))
        assert out.shape == (3, 400) and out.sum(-1).tolist() == [1, 1, 1]
        assert out.argmax(-1).tolist() == [0, 43, 399]

    def test_tabular_dqn_trains_one_q_value_per_cell(self, tmp_path):
        config = tiny_dqn(env="maze", q_input="cell_onehot", checkpoint_eval_steps=0)
        metrics = train(config, tmp_path / "run")
        assert_finished_run(tmp_path / "run", config)
        _, policy = load_policy(tmp_path / "run")
        weight = policy[0].module[0].module[1].weight  # QValueActor -> Sequential
        assert weight.shape == (4, 400)
        # The table starts at zero and a TD step moves only the Q-value of the
        # sampled (cell, action): the trained cells are cells of the training
        # data (row * 20 + col, TrainStats' flat index too), and there are some.
        trained = set(torch.nonzero(weight.abs().sum(0)).flatten().tolist())
        state = load_checkpoint(RunFolder(tmp_path / "run").latest_checkpoint())
        seen = set(np.flatnonzero(state["stats"]["visited"]).tolist())
        assert len(trained) > 3 and trained <= seen
        visited = set(map(tuple, load_episodes(tmp_path / "run" / EVAL_STATES)[0]))
        assert metrics["visited_free_cells"] == len(visited)


class TestDQNScaledRewardObservations:
    """``DQNConfig.reward_obs="scaled"``: the window divergence reads the
    networks' map of the observation box to ``[-1, 1]``."""

    @pytest.mark.parametrize("env_name", ["mountaincar", "maze"])
    def test_the_reward_is_the_estimator_on_the_box_map(self, env_name):
        import gymnasium as gym

        from torchrl_maxconddiv.envs import env_facts

        tau, sigma, steps = 4, 0.2, 40
        rollouts = {}
        for reward_obs in ("raw", "scaled"):
            config = tiny_dqn(
                env=env_name, num_envs=1, tau=tau, sigma=sigma, reward_obs=reward_obs
            )
            env = make_train_env(config)
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(3)
                rollouts[reward_obs] = env.rollout(steps, break_when_any_done=False)[0]
            env.close()
        raw, scaled = rollouts["raw"], rollouts["scaled"]
        # the policy's input and the env's data are those of the raw run
        for key in ("observation", "observation_norm", "action"):
            assert torch.equal(raw[key], scaled[key]), key
        space = gym.make(env_facts(env_name).env_id).observation_space
        mid = (space.high.astype(np.float64) + space.low) / 2
        half = (space.high.astype(np.float64) - space.low) / 2

        def box(obs):
            return (obs.double().numpy() - mid) / half

        done = scaled["next", "done"].squeeze(-1).numpy()
        action = scaled["action"].double().numpy()
        inputs = {
            "scaled": (box(scaled["observation"]), box(scaled["next", "observation"])),
            "raw": (
                scaled["observation"].double().numpy(),
                scaled["next", "observation"].double().numpy(),
            ),
        }
        expected = {
            name: window_rewards(s, action, s2, done, tau, sigma)
            for name, (s, s2) in inputs.items()
        }
        for name, rollout in rollouts.items():
            got = rollout["next", "intrinsic_reward"].double().reshape(-1).numpy()
            np.testing.assert_allclose(got, expected[name], rtol=1e-5, atol=1e-8)
        gap = np.abs(expected["scaled"] - expected["raw"]).max()
        assert gap > 0.1 * np.abs(expected["raw"]).max() > 0

    def test_the_regime_reads_the_box_map(self):
        from torchrl_maxconddiv.trainers.rewards import make_reward
        from torchrl_maxconddiv.trainers.train_env import make_probe_env

        config = tiny_dqn(tau=6, sigma=0.7, reward_obs="scaled")
        probe = make_probe_env(config)
        reward = make_reward(config, probe)
        probe.close()
        assert reward.transform.observation_keys == ["observation_norm"]
        assert reward.regime.observation_key == "observation_norm"

    def test_a_run_trains_and_resumes_exactly(self, tmp_path):
        config = tiny_dqn(reward_obs="scaled")
        train(config, tmp_path / "whole")
        run_killed_and_resumed(config, tmp_path / "resumed", kill_after=3)
        assert_same_runs(
            tmp_path / "whole", tmp_path / "resumed", ("policy", "loss", "optimizer")
        )


class TestConfig:
    @pytest.mark.parametrize(
        ("config", "field"),
        [
            (tiny_dqn(frames=0), "frames"),
            (tiny_dqn(env="hopper"), "env"),
            (tiny_dqn(env="pong"), "env"),
            (tiny_dqn(frames_per_batch=99), "frames_per_batch"),
            (tiny_dqn(gamma=1.0), "gamma"),
            (tiny_dqn(eps_end=1.5), "eps_end"),
            (tiny_dqn(hidden=()), "hidden"),
            (tiny_dqn(q_input="table"), "q_input"),
            (tiny_dqn(env="mountaincar", q_input="cell_onehot"), "q_input"),
            (tiny_dqn(reward_obs="normalised"), "reward_obs"),
            (tiny_dqn(method="rnd", reward_obs="scaled"), "reward_obs"),
            (tiny_dqn(logger="nope"), "logger"),
            (tiny_dqn(tau=0), "tau"),
            (tiny_ppo(env="maze"), "env"),
            (tiny_ppo(lr=-1.0), "lr"),
            (tiny_ppo(num_layers=0), "num_layers"),
            (tiny_random(num_envs=0), "num_envs"),
        ],
    )
    def test_bad_values_name_the_field(self, config, field, tmp_path):
        with pytest.raises(ConfigError) as info:
            check(config)
        assert info.value.field == field
        with pytest.raises(ConfigError):
            train(config, tmp_path / "run")
        assert not (tmp_path / "run").exists()  # nothing written

    def test_default_config_picks_the_papers_trainer(self):
        assert default_config("maze").algorithm == "dqn"
        assert default_config("halfcheetah").algorithm == "ppo"
        assert default_config("hopper", "random").algorithm == "random"
        with pytest.raises(ConfigError, match="method"):
            default_config("maze", "maxent")
        with pytest.raises(ConfigError) as info:
            default_config("maze", nope=1)
        assert info.value.field == "nope"

    def test_table_3_defaults(self):
        config = PPOConfig()
        assert (config.entropy_coef, config.critic_coef, config.lr) == (1e-2, 0.5, 3e-4)
        assert (config.hidden, config.num_layers, config.gamma) == (256, 3, 0.99)
        assert (config.lmbda, config.clip_epsilon, config.traj_length) == (
            0.95,
            0.2,
            1000,
        )
        assert (config.minibatch_size, config.max_grad_norm) == (64, 0.5)
        assert DQNConfig().gamma == 0.9

    def test_config_json_round_trip(self):
        for config in (tiny_dqn(), tiny_ppo(), tiny_random(), DQNConfig(tau=7)):
            data = json.loads(json.dumps(config.to_dict()))
            assert config_from_dict(data) == config
        resolved = DQNConfig().to_dict()["resolved"]
        assert resolved == {"tau": 200, "sigma": 0.1, "frames_per_batch": 100}


def test_progress_prints_plain_lines_without_tqdm(monkeypatch):
    monkeypatch.setattr(logs, "_tqdm", None)
    stream = io.StringIO()
    progress = Progress(total=300, initial=0, every=2, stream=stream)
    for frames in (100, 200, 300):
        progress.update(frames, {"train/fps": 512.0, "train/intrinsic_reward": 0.25})
    progress.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2  # every 2 batches, and the last one
    assert "512 frames/s" in lines[0] and "intrinsic reward 0.25" in lines[0]
    assert lines[-1].startswith("frames       300/300")


def test_resume_after_training_only_evaluates(dqn_run, tmp_path):
    """Killed during the final evaluation: resuming redoes only the evaluation."""
    path = copy_run(dqn_run[0], tmp_path / "run")
    first = dqn_run[1]
    (path / "metrics.json").unlink()  # as if killed before it was written
    rows = (path / "logs/run/scalars/train/intrinsic_reward.csv").read_text()
    again = train(tiny_dqn(), path, resume=True)
    timing = {"train_seconds", "eval_seconds", "frames_per_second"}
    assert {k: v for k, v in again.items() if k not in timing} == {
        k: v for k, v in first.items() if k not in timing
    }
    assert (path / "logs/run/scalars/train/intrinsic_reward.csv").read_text() == rows


# ------------------------------------------------------- damaged checkpoints
def truncate(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def garble(path: Path) -> None:
    path.write_bytes(b"not a checkpoint \x00\xff" * 64)


class TestDamagedCheckpoints:
    def test_truncated_newest_is_skipped(self, dqn_run, tmp_path):
        """The newest checkpoint (600) cut in half: a warning names it, the run
        resumes from 500 and ends exactly as the uninterrupted run."""
        path = copy_run(dqn_run[0], tmp_path / "run")
        (path / "metrics.json").unlink()
        newest = RunFolder(path).latest_checkpoint()
        assert newest.name == "frames_000000000600.pt"
        truncate(newest)
        with pytest.warns(RuntimeWarning, match=f"unreadable checkpoint {newest}"):
            train(tiny_dqn(), path, resume=True)
        assert_same_runs(dqn_run[0], path, ("policy", "loss", "optimizer"))

    def test_no_checkpoint_loads(self, dqn_run, tmp_path):
        path = copy_run(dqn_run[0], tmp_path / "run")
        (path / "metrics.json").unlink()
        older, newest = RunFolder(path).checkpoint_paths()
        truncate(newest)
        garble(older)
        with pytest.warns(RuntimeWarning) as warned:
            with pytest.raises(CheckpointError, match="no checkpoint of .* loads"):
                train(tiny_dqn(), path, resume=True)
        messages = [str(w.message) for w in warned]
        assert [m for m in messages if "unreadable" in m] == [
            m for m in messages if str(newest) in m or str(older) in m
        ]
        assert any(str(newest) in m for m in messages)
        assert any(str(older) in m for m in messages)
        assert all("\n" not in m for m in messages)  # one line each
        assert not (path / "metrics.json").exists()


# ------------------------------------------------- the other intrinsic rewards
LEARNED = ("icm", "rnd")


def tiny_method(method: str, env: str = "mountaincar"):
    """200 frames for the learned rewards (a checkpoint at 100 to resume from),
    100 for the others, 50 on PPO."""
    frames = 200 if method in LEARNED else 100
    common = dict(
        frames=50 if env == "hopper" else frames,
        num_envs=2,
        checkpoint_every=100,
        reward_hidden=16,
        reward_features=8,
        knn_memory=50,
        eval_steps=20,
        checkpoint_eval_steps=0,
        progress_every=0,
    )
    if env == "hopper":
        return tiny_ppo(method=method, traj_length=25, minibatch_size=25, **common)
    return tiny_dqn(
        method=method,
        frames_per_batch=50,
        init_random_frames=50,
        updates_per_batch=2,
        batch_size=16,
        hidden=(8,),
        **common,
    )


EXPECTED_TRANSFORM = {
    "maxjdiv": "MaxCondDivTransform",
    "kl": "MaxCondDivTransform",
    "cmmd": "MaxCondDivTransform",
    "re3": "RE3Transform",
    "rise": "RISETransform",
    "icm": "ICMTransform",
    "rnd": "IntrinsicRewardAdapter",
}


@pytest.fixture(
    scope="module",
    params=[("maxjdiv", "mountaincar"), ("re3", "maze"), ("rise", "mountaincar")]
    + [("kl", "maze"), ("cmmd", "mountaincar")]
    + [("icm", "mountaincar"), ("rnd", "mountaincar"), ("icm", "hopper")],
    ids=lambda p: "-".join(p),
)
def method_run(request, tmp_path_factory) -> dict:
    """A tiny run of another ``--method``: its folder, every logged batch, the
    reward it built and (learned rewards) the reward loss's first parameters."""
    import torchrl_maxconddiv.trainers.loop as loop

    method, env = request.param
    config = tiny_method(method, env)
    path = tmp_path_factory.mktemp(f"{method}-{env}") / "run"
    batches, built, log_batch = [], [], TrainStats.log_batch

    def spy(self, logger, batch, frames, extra=None):
        batches.append(batch.clone())
        return log_batch(self, logger, batch, frames, extra)

    def make_reward(config, probe, original=loop.make_reward):
        reward = original(config, probe)
        initial = None if reward.loss is None else reward.loss.state_dict()
        built.append((reward, {k: v.clone() for k, v in (initial or {}).items()}))
        return reward

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(TrainStats, "log_batch", spy)
        patch.setattr(loop, "make_reward", make_reward)
        metrics = train(config, path)
    return {
        "method": method,
        "config": config,
        "path": path,
        "metrics": metrics,
        "batches": batches,
        "reward": built[0][0],
        "initial": built[0][1],
    }


class TestMethods:
    def test_the_methods_reward_reaches_the_loss(self, method_run):
        """The env carries the method's transform, the loss reads its reward
        (``("next", "reward")``), and the logged mean is the batch's mean."""
        config, path = method_run["config"], method_run["path"]
        assert_finished_run(path, config)
        assert method_run["metrics"]["method"] == method_run["method"]
        reward = method_run["reward"]
        assert type(reward.transform).__name__ == EXPECTED_TRANSFORM[config.method]
        divergence = {"maxjdiv": "joint", "kl": "kl", "cmmd": "cmmd"}
        if config.method in divergence:
            assert reward.transform.divergence == divergence[config.method]
            counted = method_run["metrics"]["reward_nonfinite_count"]
            assert counted == reward.transform.nonfinite_count
        else:  # counted by the loop for every reward
            assert method_run["metrics"]["reward_nonfinite_count"] == 0
        steps, logged = read_scalars(RunFolder(path))["train/intrinsic_reward"]
        assert len(logged) == len(method_run["batches"]) == steps.size
        # the paper PPO trains on the reward / 10 (PPOConfig.reward_scale)
        paper = getattr(config, "variant", None) == "paper"
        for batch, value in zip(method_run["batches"], logged, strict=True):
            intrinsic = batch["next", "intrinsic_reward"]
            if paper:
                torch.testing.assert_close(batch["next", "reward"], 0.1 * intrinsic)
            else:
                assert torch.equal(batch["next", "reward"], intrinsic)
            assert value == pytest.approx(intrinsic.mean().item(), rel=1e-6)
        rewards = torch.cat(
            [b["next", "intrinsic_reward"] for b in method_run["batches"]]
        )
        assert torch.isfinite(rewards).all() and rewards.std() > 0

    def test_learned_reward_trains_and_is_checkpointed(self, method_run):
        reward = method_run["reward"]
        if method_run["method"] not in LEARNED:
            assert reward.loss is None
            return
        state = load_checkpoint(RunFolder(method_run["path"]).latest_checkpoint())
        final = state["reward"]["loss"]
        changed = [k for k in method_run["initial"] if k in final]
        changed = [
            k for k in changed if not torch.equal(final[k], method_run["initial"][k])
        ]
        assert changed  # the reward's networks trained
        assert state["reward"]["optimizer"]["state"]  # Adam's moments are saved
        scalars = read_scalars(RunFolder(method_run["path"]))
        assert np.isfinite(scalars["train/reward_loss"][1]).all()

    def test_learned_reward_resumes_exactly(self, method_run, tmp_path):
        if method_run["method"] not in LEARNED or method_run["config"].env == "hopper":
            pytest.skip("exact resume of the learned rewards: on DQN")
        config = method_run["config"]
        run_killed_and_resumed(config, tmp_path / "resumed", kill_after=3)
        assert_same_runs(
            method_run["path"],
            tmp_path / "resumed",
            ("policy", "loss", "optimizer", "reward"),
        )

    @pytest.mark.parametrize(
        ("options", "field"),
        [
            (dict(method="maxent"), "method"),
            (dict(method="random"), "method"),
            (dict(method="re3", knn_k=0), "knn_k"),
            (dict(method="rise", rise_alpha=1.0), "rise_alpha"),
            (dict(method="kl", kl_k=0), "kl_k"),
            (dict(method="kl", tau=4, kl_k=4), "kl_k"),  # k < tau
            (dict(method="cmmd", cmmd_lambda=0.0), "cmmd_lambda"),
            (dict(method="icm", icm_beta=1.5), "icm_beta"),
            (dict(method="rnd", rnd_update_fraction=0.0), "rnd_update_fraction"),
            (dict(method="icm", reward_lr=-1.0), "reward_lr"),
        ],
    )
    def test_bad_method_options_name_the_field(self, options, field, tmp_path):
        config = tiny_dqn(**options)
        with pytest.raises(ConfigError) as info:
            train(config, tmp_path / "run")
        assert info.value.field == field
        assert not (tmp_path / "run").exists()
        with pytest.raises(ConfigError, match="method"):
            check(tiny_random(method="icm"))


def test_non_finite_rewards_are_zeroed_counted_and_resumed():
    """The loop's guard: non-finite trained rewards become 0 before any update,
    are counted (and the count is in the stats' checkpointed state), with one
    warning."""
    stats = TrainStats("maze")
    reward = torch.tensor([[1.0], [float("nan")], [float("inf")], [2.0]])
    batch = TensorDict(
        {"next": {"reward": reward.clone(), "intrinsic_reward": reward.clone()}},
        batch_size=[4],
    )
    with pytest.warns(RuntimeWarning, match="non-finite intrinsic rewards"):
        assert stats.zero_nonfinite(batch) == 2
    expected = torch.tensor([[1.0], [0.0], [0.0], [2.0]])
    assert torch.equal(batch["next", "reward"], expected)
    assert torch.equal(batch["next", "intrinsic_reward"], expected)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # warned once only
        batch["next", "reward"][0] = float("nan")
        assert stats.zero_nonfinite(batch) == 1
    again = TrainStats("maze")
    again.load_state_dict(stats.state_dict())
    assert again.nonfinite == stats.nonfinite == 3


@pytest.mark.parametrize("as_truncation", [False, True])
def test_terminal_as_truncation_clears_terminated_only(as_truncation):
    config = tiny_dqn(terminal_as_truncation=as_truncation)
    config.check()
    terminated = torch.tensor([[False], [True], [False]])
    batch = TensorDict(
        {
            "next": {
                "reward": torch.rand(3, 1) + 0.5,
                "intrinsic_reward": torch.rand(3, 1) + 0.5,
                "terminated": terminated.clone(),
                "done": terminated.clone(),
            }
        },
        batch_size=[3],
    )
    prepare_batch(batch, config, TrainStats("mountaincar"))
    assert torch.equal(batch["next", "done"], terminated)
    expected = torch.zeros_like(terminated) if as_truncation else terminated
    assert torch.equal(batch["next", "terminated"], expected)
    with pytest.raises(ConfigError, match="terminal_as_truncation"):
        tiny_dqn(terminal_as_truncation=1).check()


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**31 - 1), st.lists(st.integers(1, 40), min_size=1, max_size=6))
def test_running_reward_std_is_the_std_of_all_rewards_seen(seed, sizes):
    """Each batch's reward is divided by the population std (float64 numpy)
    of every intrinsic reward up to and including it; a state round trip
    continues the same statistics."""
    rng = np.random.default_rng(seed)
    scale, seen = RunningRewardStd(), []
    for size in sizes:
        raw = rng.normal(rng.uniform(-2, 3), rng.uniform(0.1, 4), size=(size, 1))
        seen.append(raw)
        batch = TensorDict(
            {
                "next": {
                    "reward": torch.tensor(raw, dtype=torch.float32),
                    "intrinsic_reward": torch.tensor(raw, dtype=torch.float32),
                }
            },
            batch_size=[size],
        )
        scale(batch)
        std = np.concatenate(seen).std() if sum(map(len, seen)) > 1 else 0.0
        np.testing.assert_allclose(
            batch["next", "reward"].numpy(), raw / (std + 1e-8), rtol=1e-5
        )
        np.testing.assert_allclose(batch["next", "intrinsic_reward"].numpy(), raw)
        copy = RunningRewardStd()
        copy.load_state_dict(scale.state_dict())
        scale = copy
    assert scale.count == sum(sizes)


def test_reward_norm_run_resumes_exactly(tmp_path):
    config = tiny_dqn(reward_norm="std")
    train(config, tmp_path / "a")
    run_killed_and_resumed(config, tmp_path / "b", kill_after=4)
    assert_same_runs(tmp_path / "a", tmp_path / "b", ("policy", "loss", "reward_scale"))
    with pytest.raises(ConfigError, match="reward_norm"):
        tiny_dqn(reward_norm="max").check()


@pytest.mark.parametrize("backend", ["vector", "serial"])
def test_terminate_when_unhealthy_ends_training_episodes_only(backend):
    """With the option the training envs end an episode when Hopper falls
    (uniform random actions fall within 300 steps); without it no step of 300
    is done; the evaluation env never terminates either way."""
    falls = []
    for dies in (False, True):
        config = tiny_ppo(terminate_when_unhealthy=dies, env_backend=backend)
        config.check()
        env = make_train_env(config)
        try:
            data = env.rollout(
                300, train_env.random_policy(env), break_when_any_done=False
            )
        finally:
            env.close()
        terminated = data["next", "terminated"]
        assert torch.equal(data["next", "done"], terminated | data["next", "truncated"])
        falls.append(int(terminated.sum()))
        evaluation_env = train_env.make_eval_env(config, seed=0)
        try:
            steps = evaluation_env.rollout(300, train_env.random_policy(evaluation_env))
        finally:
            evaluation_env.close()
        assert steps.shape[0] == 300 and not steps["next", "done"].any()
    assert falls[0] == 0 and falls[1] >= config.num_envs


def test_terminate_when_unhealthy_needs_a_health_condition():
    for env in ("hopper", "ant"):
        tiny_ppo(env=env, terminate_when_unhealthy=True).check()
    with pytest.raises(ConfigError, match="terminate_when_unhealthy.*halfcheetah"):
        tiny_ppo(env="halfcheetah", terminate_when_unhealthy=True).check()
    with pytest.raises(ConfigError, match="terminate_when_unhealthy"):
        tiny_ppo(terminate_when_unhealthy="yes").check()


class TestExtend:
    """A finished run continued to a larger budget is the run of that budget."""

    def test_dqn_extended_is_the_longer_run(self, dqn_run, tmp_path):
        # 400 frames: checkpoints at 300 and 400 (the end); on from 300
        train(tiny_dqn(frames=400), tmp_path / "short")
        extend(tmp_path / "short", tmp_path / "long", 600, stop_after_batches=1)
        assert not RunFolder(tmp_path / "long").is_finished()
        extend(tmp_path / "short", tmp_path / "long", 600)  # resumes it
        assert_same_runs(dqn_run[0], tmp_path / "long", ("policy", "loss", "optimizer"))
        assert RunFolder(tmp_path / "short").read_metrics()["frames"] == 400

    def test_ppo_extended_is_the_longer_run(self, ppo_run, tmp_path):
        # 200 frames: checkpoints at 160 and 240 (the end: 3 batches of 80)
        train(tiny_ppo(frames=200), tmp_path / "short")
        extend(tmp_path / "short", tmp_path / "long", 240)
        assert_same_runs(ppo_run[0], tmp_path / "long", ("policy", "value"))

    def test_bad_extensions_are_refused(self, ppo_run, tmp_path):
        finished = ppo_run[0]
        with pytest.raises(ConfigError, match="frames.*above the source run's 240"):
            extend(finished, tmp_path / "a", 240)
        with pytest.raises(FileNotFoundError, match="not a finished run"):
            extend(tmp_path / "nothing", tmp_path / "b", 480)
        msee = tiny_ppo(method="msee", mixture_policies=2, density_steps=40)
        train(msee, tmp_path / "msee")
        with pytest.raises(ConfigError, match="msee run cannot be extended"):
            extend(tmp_path / "msee", tmp_path / "c", 480)
        extend(finished, tmp_path / "d", 320, stop_after_batches=0)
        with pytest.raises(FileExistsError, match="another run"):
            extend(finished, tmp_path / "d", 400)
        train(tiny_ppo(frames=80), tmp_path / "one")  # its only checkpoint: the end
        with pytest.raises(FileNotFoundError, match="no checkpoint before its final"):
            extend(tmp_path / "one", tmp_path / "e", 480)
        assert not any(
            p.exists() for p in (tmp_path / "a", tmp_path / "b", tmp_path / "c")
        )
