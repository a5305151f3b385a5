"""The trainers: end-to-end runs, exact resume, checkpoints, the run folder."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from torchrl_maxconddiv.envs import make_env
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
    load_policy,
    train,
)
from torchrl_maxconddiv.trainers.common import (
    EVAL_STATES,
    Progress,
    ResumableEnv,
    checkpoint_due,
    load_checkpoint,
    load_episodes,
    make_train_env,
    read_scalars,
)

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
    assert RunFolder(path).latest_checkpoint() is not None
    saved = json.loads((path / "config.json").read_text())
    assert config_from_dict(saved) == config
    metrics = json.loads((path / "metrics.json").read_text())
    for key in ("visited_cells", "visited_pct", "entropy", "n_cells", "frames"):
        assert key in metrics
    assert metrics["frames"] == config.frames
    assert 0 < metrics["visited_cells"] <= metrics["n_cells"]
    return metrics


class TestEndToEnd:
    def test_dqn(self, tmp_path):
        config = tiny_dqn()
        metrics = train(config, tmp_path / "run")
        assert_finished_run(tmp_path / "run", config)
        assert metrics["algorithm"] == "dqn" and "flag_rate" in metrics
        scalars = read_scalars(RunFolder(tmp_path / "run"))
        steps, values = scalars["train/intrinsic_reward"]
        assert steps.tolist() == list(range(100, 601, 100))
        assert np.isfinite(values).all() and (values > 0).all()
        assert "train/loss" in scalars and "checkpoint/visited_cells" in scalars
        assert "episode/intrinsic_return" not in scalars  # 300 of 500 steps

    def test_ppo(self, tmp_path):
        config = tiny_ppo()
        metrics = train(config, tmp_path / "run")
        assert_finished_run(tmp_path / "run", config)
        assert {"forward", "backward"} <= metrics.keys()
        scalars = read_scalars(RunFolder(tmp_path / "run"))
        for key in ("loss_objective", "loss_critic", "loss_entropy", "kl_approx"):
            assert f"train/{key}" in scalars
        extrinsic = scalars["train/extrinsic_reward"][1]
        intrinsic = scalars["train/intrinsic_reward"][1]
        assert not np.allclose(extrinsic, intrinsic)  # the env's reward, logged

    def test_ppo_normalize_advantage_reaches_the_loss(self, tmp_path, monkeypatch):
        from torchrl_maxconddiv.trainers import ppo

        seen = []
        original = ppo.ClipPPOLoss

        def recording(*args, **kwargs):
            seen.append(kwargs["normalize_advantage"])
            return original(*args, **kwargs)

        monkeypatch.setattr(ppo, "ClipPPOLoss", recording)
        train(tiny_ppo(frames=80, normalize_advantage=True), tmp_path / "on")
        train(tiny_ppo(frames=80), tmp_path / "off")
        assert seen == [True, False]
        with pytest.raises(ConfigError, match="normalize_advantage"):
            train(tiny_ppo(normalize_advantage="yes"), tmp_path / "bad")

    def test_random(self, tmp_path):
        config = tiny_random()
        metrics = train(config, tmp_path / "run")
        assert_finished_run(tmp_path / "run", config)
        assert metrics["method"] == "random" and "coverage" in metrics

    def test_evaluate_run_again(self, tmp_path):
        config = tiny_dqn(frames=200, checkpoint_eval_steps=0)
        first = train(config, tmp_path / "run")
        again, episodes = evaluate_run(tmp_path / "run")
        assert again["visited_cells"] == first["visited_cells"]  # same seed
        greedy, _ = evaluate_run(
            tmp_path / "run", steps=30, exploration="deterministic"
        )
        assert sum(len(e) for e in episodes) >= config.eval_steps
        assert greedy["visited_cells"] >= 1
        _, policy = load_policy(tmp_path / "run")
        assert policy is not None


def run_killed_and_resumed(config, path: Path, kill_after: int) -> None:
    """Runs ``config`` as if killed after ``kill_after`` batches, then resumes it."""
    assert train(config, path, stop_after_batches=kill_after) is None
    folder = RunFolder(path)
    assert not folder.is_finished() and not (path / "metrics.json").exists()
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

    def test_dqn_resume_is_identical(self, tmp_path):
        config = tiny_dqn()
        train(config, tmp_path / "whole")
        # killed after 4 batches (400 frames): the last checkpoint is at 300,
        # so the 400th frame's logged rows are cut and logged again.
        run_killed_and_resumed(config, tmp_path / "resumed", kill_after=4)
        assert_same_runs(
            tmp_path / "whole", tmp_path / "resumed", ("policy", "loss", "optimizer")
        )

    def test_ppo_resume_is_identical(self, tmp_path):
        config = tiny_ppo()
        train(config, tmp_path / "whole")
        run_killed_and_resumed(config, tmp_path / "resumed", kill_after=2)
        assert_same_runs(tmp_path / "whole", tmp_path / "resumed", ("policy", "value"))

    def test_random_resume_is_identical(self, tmp_path):
        config = tiny_random()
        train(config, tmp_path / "whole")
        run_killed_and_resumed(config, tmp_path / "resumed", kill_after=4)
        assert_same_runs(tmp_path / "whole", tmp_path / "resumed", ())

    def test_resume_twice(self, tmp_path):
        config = tiny_dqn(checkpoint_every=200, checkpoint_eval_steps=0)
        train(config, tmp_path / "whole")
        path = tmp_path / "resumed"
        assert train(config, path, stop_after_batches=3) is None  # resumes at 200
        assert train(config, path, resume=True, stop_after_batches=3) is None
        train(config, path, resume=True)
        assert_same_runs(tmp_path / "whole", path, ("policy", "loss", "optimizer"))

    @pytest.mark.slow
    def test_parallel_env_resume_is_identical(self, tmp_path):
        config = tiny_ppo(
            env="ant", env_backend="parallel", frames=320, checkpoint_every=150
        )
        train(config, tmp_path / "whole")
        run_killed_and_resumed(config, tmp_path / "resumed", kill_after=3)
        assert_same_runs(tmp_path / "whole", tmp_path / "resumed", ("policy", "value"))


class TestCheckpoints:
    def test_checkpoint_holds_the_window_state(self, tmp_path):
        config = tiny_dqn(checkpoint_every=300)
        assert train(config, tmp_path / "run", stop_after_batches=4) is None
        state = load_checkpoint(RunFolder(tmp_path / "run").latest_checkpoint())
        env_state = state["collector"]["collector"]["env_state_dict"]
        windows = {k: v for k, v in env_state.items() if k.endswith("._window")}
        lengths = {k: v for k, v in env_state.items() if k.endswith("._window_len")}
        assert len(windows) == 1 and len(lengths) == 1
        (window,) = windows.values()
        (length,) = lengths.values()
        sigma, tau = config.ccsd()
        # [num_envs, d, 2 tau] with d = s (2) + a (3, one-hot) + s' (2)
        assert window.shape == (2, 7, 2 * tau)
        assert length.tolist() == [150, 150]  # 150 steps each, no episode end yet
        # the rest of the state: networks, buffer, RNGs, the carried tensordict
        for key in ("policy", "loss", "optimizer", "buffer", "rng", "logger", "stats"):
            assert key in state
        assert state["frames"] == 300 and state["batches"] == 3
        assert len(state["collector"]["sub_envs"]) == 2
        assert state["collector"]["carrier"]["observation"].shape == (2, 2)

    def test_killed_run_is_not_finished(self, tmp_path):
        config = tiny_dqn()
        path = tmp_path / "run"
        assert train(config, path, stop_after_batches=4) is None
        folder = RunFolder(path)
        assert not folder.is_finished()
        assert not (path / "metrics.json").exists()
        with pytest.raises(FileExistsError, match="unfinished"):
            train(config, path)  # a new run there would overwrite it
        train(config, path, resume=True)
        assert folder.is_finished()
        with pytest.raises(FileExistsError, match="finished"):
            train(config, path, resume=True)

    def test_resume_needs_a_checkpoint(self, tmp_path):
        with pytest.raises(FileNotFoundError):
            train(tiny_dqn(), tmp_path / "nothing", resume=True)
        (tmp_path / "empty").mkdir()
        with pytest.raises(FileNotFoundError, match="no checkpoint"):
            train(tiny_dqn(), tmp_path / "empty", resume=True)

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

    @pytest.mark.parametrize("name", ["maze", "mountaincar", "hopper", "ant"])
    def test_exact_state_round_trip(self, name):
        env = ResumableEnv(name, seed=1, maxconddiv=False)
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
    import torchrl_maxconddiv.trainers.common as common

    seen, evaluate = [], common.evaluate_policy

    def spy(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return evaluate(*args, **kwargs)

    monkeypatch.setattr(common, "evaluate_policy", spy)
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
        assert weight.shape == (4, 400) and weight.abs().sum() > 0
        visited = set(map(tuple, load_episodes(tmp_path / "run" / EVAL_STATES)[0]))
        assert metrics["visited_free_cells"] == len(visited)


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
    import torchrl_maxconddiv.trainers.common as common

    monkeypatch.setattr(common, "_tqdm", None)
    stream = io.StringIO()
    progress = Progress(total=300, initial=0, every=2, stream=stream)
    for frames in (100, 200, 300):
        progress.update(frames, {"train/fps": 512.0, "train/intrinsic_reward": 0.25})
    progress.close()
    lines = stream.getvalue().splitlines()
    assert len(lines) == 2  # every 2 batches, and the last one
    assert "512 frames/s" in lines[0] and "intrinsic reward 0.25" in lines[0]
    assert lines[-1].startswith("frames       300/300")


def test_resume_after_training_only_evaluates(tmp_path):
    """Killed during the final evaluation: resuming redoes only the evaluation."""
    config = tiny_dqn(frames=300, checkpoint_eval_steps=0)
    path = tmp_path / "run"
    first = train(config, path)
    (path / "metrics.json").unlink()  # as if killed before it was written
    rows = (path / "logs/run/scalars/train/intrinsic_reward.csv").read_text()
    again = train(config, path, resume=True)
    timing = {"train_seconds", "eval_seconds", "frames_per_second"}
    assert {k: v for k, v in again.items() if k not in timing} == {
        k: v for k, v in first.items() if k not in timing
    }
    assert (path / "logs/run/scalars/train/intrinsic_reward.csv").read_text() == rows
