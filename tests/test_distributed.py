"""Collection on TorchRL's multi-process, Ray and torch.distributed collectors
(``torchrl_maxconddiv.trainers.collectors``, ``docs/distributed.md``).

The remote runs are compared step for step with a local ``Collector`` run of
the same envs and seeds, under a deterministic policy (a fixed Q-network
acting greedily), so that the trajectories, and so the rewards, must be equal
to the bit.
"""

from __future__ import annotations

import importlib.util
import json

import numpy as np
import pytest
import torch
from reference import window_rewards
from torch import nn
from torchrl.collectors import Collector
from torchrl.modules import QValueActor

from torchrl_maxconddiv.cli import main
from torchrl_maxconddiv.trainers import ConfigError, default_config
from torchrl_maxconddiv.trainers import config as config_module
from torchrl_maxconddiv.trainers import loop as loop_module
from torchrl_maxconddiv.trainers.collectors import (
    CollectorWorkerError,
    local_layout,
    make_collector,
    sub_env_seeds,
    worker_env_factories,
)
from torchrl_maxconddiv.trainers.random_baseline import build_random
from torchrl_maxconddiv.trainers.rewards import make_reward
from torchrl_maxconddiv.trainers.run_folder import RunFolder
from torchrl_maxconddiv.trainers.train_env import make_probe_env, make_train_env

HAS_RAY = importlib.util.find_spec("ray") is not None
needs_ray = pytest.mark.skipif(not HAS_RAY, reason="needs the distributed extra")

NUM_ENVS, WORKERS, PER_BATCH, BATCHES = 4, 2, 100, 3  # [4 envs, 25 steps] x 3
#: How far a worker's rewards may be from the local run's (relative). RE3's
#: random encoder is a matmul over the env batch, whose float32 rounding
#: depends on the batch's size (4 sub-envs here, 2 in a worker): its rewards
#: are equal to the bit to those of the workers' shares stepped here.
REWARD_TOL = {"maxconddiv": 0.0, "re3": 1e-5}


def _config(method="maxconddiv", collector="local", **kwargs):
    workers = 1 if collector == "local" else WORKERS
    return default_config(
        "mountaincar",
        method,
        num_envs=NUM_ENVS,
        collector=collector,
        workers=workers,
        frames=PER_BATCH * BATCHES,
        **kwargs,
    )


def _greedy_policy(config) -> QValueActor:
    """A fixed Q-network acting greedily: the same actions for the same
    observations, wherever it runs."""
    probe = make_probe_env(config)
    spec = probe.action_spec
    probe.close()
    net = nn.Linear(2, 3)
    with torch.no_grad():
        net.weight.copy_(torch.tensor([[-40.0, -1.0], [0.0, 0.0], [40.0, 1.0]]))
        net.bias.zero_()
    return QValueActor(net, in_keys=["observation"], spec=spec)


def _collect(config, policy=None):
    env = None
    if config.collector == "local":
        probe = make_probe_env(config)
        env = make_train_env(config, make_reward(config, probe).transform)
        probe.close()
    collector = make_collector(
        config,
        policy,
        frames_per_batch=PER_BATCH,
        total_frames=PER_BATCH * BATCHES,
        env=env,
    )
    try:
        return [batch.clone() for batch in collector]
    finally:
        collector.shutdown()


def _collect_shares_here(config, policy):
    """Each worker's share of the env (:class:`WorkerEnvFactory`) stepped by
    a local ``Collector`` in this process, the batches side by side."""
    runs = []
    for factory in worker_env_factories(config, workers=WORKERS):
        collector = Collector(
            factory(),
            policy,
            frames_per_batch=PER_BATCH // WORKERS,
            total_frames=PER_BATCH * BATCHES // WORKERS,
            auto_register_policy_transforms=False,
        )
        runs.append([batch.clone() for batch in collector])
        collector.shutdown()
    return [torch.cat(batches, 0) for batches in zip(*runs, strict=True)]


def _assert_same_steps(local, remote, window, reward_tol=0.0):
    """Batch for batch, step for step, to the bit (the rewards within
    ``reward_tol``, relative); no window-sized entry."""
    assert len(local) == len(remote) == BATCHES
    for ours, theirs in zip(local, remote, strict=True):
        assert theirs.batch_size == ours.batch_size == (NUM_ENVS, PER_BATCH // 4)
        assert set(theirs.keys(True, True)) == set(ours.keys(True, True))
        for key in [
            "observation",
            ("next", "observation"),
            "action",
            ("next", "done"),
        ]:
            torch.testing.assert_close(theirs[key], ours[key], rtol=0, atol=0)
        for key in [("next", "intrinsic_reward"), ("next", "reward")]:
            torch.testing.assert_close(
                theirs[key], ours[key], rtol=reward_tol, atol=reward_tol / 10
            )
        for key, value in theirs.items(True, True):
            assert value.shape[: theirs.ndim] == theirs.batch_size, key
            per_step = value[0, 0].numel()
            assert per_step < window, f"{key}: {per_step} numbers per step"
    rewards = torch.stack([b["next", "intrinsic_reward"] for b in remote])
    assert rewards.abs().sum() > 0  # not all zero: the windows did fill


# ------------------------------------------------------------- no processes
class TestConfig:
    @pytest.mark.parametrize(
        "options, field",
        [
            ({"workers": 2}, "workers"),  # local has one
            ({"collector": "multi", "workers": 3}, "workers"),  # 3 does not divide 4
            ({"collector": "cluster"}, "collector"),
            ({"collector": "multi", "ray_address": "auto"}, "ray_address"),
            ({"collector": "ray", "ray_address": ""}, "ray_address"),
        ],
    )
    def test_bad_options_name_their_field(self, options, field):
        config = default_config("mountaincar", "maxconddiv", num_envs=4, **options)
        with pytest.raises(ConfigError) as info:
            config.check()
        assert info.value.field == field

    @pytest.mark.parametrize("method", ["icm", "rnd", "kl", "msee"])
    def test_local_only_methods_are_refused_remotely(self, method):
        config = _config(method, "multi")
        with pytest.raises(ConfigError, match="cannot run method") as info:
            config.check()
        assert info.value.field == "collector"

    def test_scaled_reward_observations_are_local_only(self):
        config = default_config(
            "hopper", "maxconddiv", num_envs=2, collector="multi", workers=2
        )
        config.check()
        config.reward_obs = "scaled"
        with pytest.raises(ConfigError, match="reward_obs"):
            config.check()

    def test_the_dqns_scaled_reward_observations_run_remotely(self):
        """The DQN's map of the box is fixed: no statistics to share."""
        config = default_config(
            "mountaincar", "maxconddiv", num_envs=2, collector="multi", workers=2
        )
        config.reward_obs = "scaled"
        config.check()

    def test_cli_without_ray_names_the_option_and_the_extra(
        self, monkeypatch, tmp_path, capsys
    ):
        real = config_module._installed
        monkeypatch.setattr(
            config_module, "_installed", lambda m: m != "ray" and real(m)
        )
        argv = ["train", "--collector", "ray", "--workers", "2"]
        assert main([*argv, "--out", str(tmp_path / "run")]) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1
        assert "--collector" in err and "[distributed]" in err
        assert not (tmp_path / "run").exists()

    def test_cli_workers_must_divide_the_envs(self, tmp_path, capsys):
        argv = ["train", "--collector", "multi", "--workers", "3", "--envs", "4"]
        assert main([*argv, "--out", str(tmp_path / "run")]) == 2
        assert "argument --workers: must divide" in capsys.readouterr().err


class TestWorkerEnvs:
    def test_split_gives_each_sub_env_its_local_seed(self):
        """The workers' sub-envs, side by side, start where the local ones do."""
        config = _config("re3")
        probe = make_probe_env(config)
        env = make_train_env(config, make_reward(config, probe).transform)
        local = env.reset()
        factories = worker_env_factories(config, workers=2)
        assert [f.seed for f in factories] == sub_env_seeds(config.seed, 4)[::2]
        shares = [factory() for factory in factories]
        remote = torch.cat([share.reset() for share in shares], 0)
        torch.testing.assert_close(
            remote["observation"], local["observation"], rtol=0, atol=0
        )
        assert len(set(sub_env_seeds(config.seed, 4))) == NUM_ENVS
        assert remote["observation"].unique(dim=0).shape[0] > 1

    def test_local_layout_puts_workers_side_by_side(self):
        from tensordict import TensorDict

        stacked = TensorDict(
            {"x": torch.arange(12).reshape(2, 2, 3)}, batch_size=[2, 2, 3]
        )
        flat = local_layout(stacked)
        assert flat.batch_size == (4, 3)
        assert flat["x"].tolist() == torch.arange(12).reshape(4, 3).tolist()


# ---------------------------------------------------------- worker processes
@pytest.fixture(scope="module")
def local_ray():
    """One small local Ray for the module (2 CPUs, no dashboard)."""
    ray = pytest.importorskip("ray")
    started = not ray.is_initialized()
    if started:
        ray.init(
            num_cpus=2,
            num_gpus=0,
            object_store_memory=100 * 1024**2,
            include_dashboard=False,
            log_to_driver=False,
        )
    yield ray
    if started:
        ray.shutdown()


@pytest.fixture(scope="module")
def local_runs():
    """The local reference runs, one per method (computed once)."""
    cache = {}

    def get(method):
        if method not in cache:
            config = _config(method)
            cache[method] = _collect(config, _greedy_policy(config))
        return cache[method]

    return get


@pytest.mark.slow
@needs_ray
class TestRay:
    @pytest.mark.parametrize("method", ["maxconddiv", "re3"])
    def test_same_rewards_as_local(self, local_ray, local_runs, method):
        config = _config(method, "ray")
        remote = _collect(config, _greedy_policy(config))
        sigma, tau = config.ccsd()
        _assert_same_steps(
            local_runs(method), remote, 2 * tau, reward_tol=REWARD_TOL[method]
        )
        here = _collect_shares_here(config, _greedy_policy(config))
        _assert_same_steps(here, remote, 2 * tau)  # to the bit
        if method == "maxconddiv":  # and the float64 reference, env by env
            first = remote[0]
            for row in first.unbind(0):
                expected = window_rewards(
                    row["observation"].numpy(),
                    row["action"].numpy(),
                    row["next", "observation"].numpy(),
                    row["next", "done"].numpy(),
                    tau,
                    sigma,
                )
                np.testing.assert_allclose(
                    row["next", "intrinsic_reward"].squeeze(-1).numpy(),
                    expected,
                    rtol=1e-4,
                    atol=1e-5,
                )

    def test_killed_worker_fails_clearly_keeps_checkpoints_and_resumes(
        self, local_ray, tmp_path, monkeypatch
    ):
        """A worker killed after the first checkpoint: the run fails with
        CollectorWorkerError, the checkpoint loads, and the run resumes on new
        workers to the end."""
        made = []

        def spy(*args, **kwargs):
            made.append(loop_module_make(*args, **kwargs))
            return made[-1]

        loop_module_make = loop_module.make_collector
        monkeypatch.setattr(loop_module, "make_collector", spy)

        def kill_after_third(batch, frames):
            if frames == 3 * PER_BATCH:
                local_ray.kill(made[0].collector.remote_collectors[0])

        config = default_config(
            "mountaincar",
            "random",
            num_envs=NUM_ENVS,
            collector="ray",
            workers=WORKERS,
            frames=6 * PER_BATCH,
            frames_per_batch=PER_BATCH,
            checkpoint_every=2 * PER_BATCH,
            checkpoint_eval_steps=0,
            eval_steps=50,
            progress_every=0,
        )
        out = tmp_path / "run"
        with pytest.raises(CollectorWorkerError, match="--resume"):
            loop_module.train_loop(config, out, build_random, on_batch=kill_after_third)
        assert made[0].closed
        checkpoint = RunFolder(out).load_latest_checkpoint()
        assert checkpoint["frames"] == 2 * PER_BATCH
        assert checkpoint["collector"] == {"remote": "ray", "workers": WORKERS}
        assert not (out / "metrics.json").exists()

        metrics = loop_module.train_loop(config, out, build_random, resume=True)
        assert metrics["frames"] == 6 * PER_BATCH
        assert json.loads((out / "metrics.json").read_text())["frames"] == 600


@pytest.mark.slow
def test_distributed_same_rewards_as_local(local_runs):
    """torch.distributed (gloo, the "mp" launcher), 2 workers."""
    config = _config("maxconddiv", "distributed")
    remote = _collect(config, _greedy_policy(config))
    _assert_same_steps(local_runs("maxconddiv"), remote, window=2 * config.ccsd()[1])


@pytest.mark.slow
def test_multi_same_rewards_as_local(local_runs):
    config = _config("re3", "multi")
    remote = _collect(config, _greedy_policy(config))
    window = 2 * config.ccsd()[1]
    _assert_same_steps(local_runs("re3"), remote, window, REWARD_TOL["re3"])
    _assert_same_steps(
        _collect_shares_here(config, _greedy_policy(config)), remote, window
    )
